"""The default job (`zenpref run` with nothing else but a seed) timed end to end, and against an
older commit of this repository in the same run (`zenpref bench default-job --ref REV`).

Each seed runs the checked-out code and the revision back to back, alternating which goes
first, so that a drift of the machine hits both alike. The revision runs from a detached git
worktree whose folders are mapped under the `zenpref` import name as its own pyproject's
`package-dir` says (put first on PYTHONPATH), on this environment's interpreter and packages:
only the project's code differs between the two.

Where the time goes is read off each run's metrics.jsonl: start-up (launch to the first record),
the learner's updates and their rate, the actor's time blocked on the learner's flow control,
and the reward service's rounds.
"""

from __future__ import annotations

import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from zenpref.bench.common import machine

CLI = "from zenpref.runtime.cli.app import main; main()"


@contextmanager
def revision(repo: Path, ref: str) -> Iterator[tuple[Path, Path]]:
    """(worktree, PYTHONPATH entry) of `ref`, removed afterwards."""
    with tempfile.TemporaryDirectory(prefix="zenpref-ref-") as tmp:
        tree = Path(tmp) / "tree"
        # Its "HEAD is now at" line would land in `--json`'s stdout: git's chatter is dropped.
        subprocess.run(
            ["git", "-C", str(repo), "worktree", "add", "--detach", str(tree), ref],
            check=True, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            yield tree, package_dir(tree, Path(tmp) / "pkg")
        finally:
            subprocess.run(
                ["git", "-C", str(repo), "worktree", "remove", "--force", str(tree)],
                check=False, stdout=subprocess.DEVNULL,
            )  # fmt: skip


def package_dir(tree: Path, into: Path) -> Path:
    """A folder holding `zenpref/` with the tree's folders linked in as its pyproject maps them."""
    mapping = package_dir_table((tree / "pyproject.toml").read_text())
    root = into / "zenpref"
    root.mkdir(parents=True)
    for name, folder in mapping.items():
        if name == "zenpref":  # the top-level package's own files
            for path in (tree / folder).iterdir():
                (root / path.name).symlink_to(path)
        else:
            (root / name.removeprefix("zenpref.")).symlink_to(tree / folder)
    (root / "__init__.py").touch(exist_ok=True)  # older trees had no top-level package files
    return into


def package_dir_table(pyproject: str) -> dict[str, str]:
    """pyproject's `[tool.setuptools.package-dir]` ("name" = "folder" lines; tomllib is 3.11+)."""
    section = pyproject.split("[tool.setuptools.package-dir]", 1)[1].split("\n[", 1)[0]
    return dict(re.findall(r'^"([^"]+)"\s*=\s*"([^"]+)"', section, flags=re.M))


def run_job(cwd: Path, pythonpath: Path | None, seed: int, run_dir: Path, sets: tuple[str, ...]) -> dict:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    args = [sys.executable, "-c", CLI, "run", "--seed", str(seed), "--run-dir", str(run_dir)]
    args += [a for s in sets for a in ("--set", s)]
    started = time.time()
    done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.time() - started
    if done.returncode != 0:
        raise RuntimeError(f"`zenpref run --seed {seed}` failed ({done.returncode}): {done.stderr[-2000:]}")
    return {"seed": seed, "wall_s": round(wall, 1)} | breakdown(run_dir / "metrics.jsonl", started)


def breakdown(metrics: Path, started: float) -> dict:
    records = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    evals = [r for r in records if r.get("eval/true_return") is not None]
    learner = [r for r in records if r.get("role") == "learner" and "learner/updates" in r]
    actor = [r for r in records if r.get("role") == "actor" and "actor/waiting_s" in r]
    rounds = [r for r in records if r.get("role") == "reward" and "reward/round" in r]
    rates = [r["learner/updates_per_s"] for r in learner if r.get("learner/updates_per_s")]
    return {
        "final_return": round(evals[-1]["eval/true_return"], 1) if evals else None,
        "env_steps": evals[-1]["env_steps"] if evals else None,
        "labels": max((r.get("labels", 0) for r in records), default=0),
        "start_up_s": round(min(r["time"] for r in records) - started, 1) if records else None,
        "learner_updates": max((r["learner/updates"] for r in learner), default=0),
        "learner_updates_per_s_median": round(statistics.median(rates), 1) if rates else None,
        "actor_waiting_s": round(max((r["actor/waiting_s"] for r in actor), default=0.0), 1),
        "reward_rounds": len({r["reward/round"] for r in rounds}),
    }


def measure(repo: Path, seeds: tuple[int, ...], ref: str | None = None, sets: tuple[str, ...] = ()) -> dict:
    """`seeds` runs of the checked-out code, and of `ref` when given, alternating which goes first."""
    names = ["current"] + ([ref] if ref else [])
    runs: dict[str, list[dict]] = {name: [] for name in names}
    with (
        tempfile.TemporaryDirectory(prefix="zenpref-default-job-") as tmp,
        revision(repo, ref) if ref else _none() as old,
    ):
        where = {"current": (repo, None)} | ({ref: old} if ref else {})
        for i, seed in enumerate(seeds):
            for name in names if i % 2 == 0 else reversed(names):
                cwd, pythonpath = where[name]
                run_dir = Path(tmp) / f"{'current' if name == 'current' else 'ref'}-{seed}"
                runs[name].append(run_job(cwd, pythonpath, seed, run_dir, sets))
    summary: dict = {name: summarise(rows) for name, rows in runs.items()}
    if ref:
        summary["wall_ratio_current_over_ref"] = round(
            summary["current"]["wall_s_median"] / summary[ref]["wall_s_median"], 3
        )
    return {
        "bench": "default-job", "ref": ref, "seeds": list(seeds), "sets": list(sets),
        "machine": machine(), "runs": runs, "summary": summary,
    }  # fmt: skip


def summarise(rows: list[dict]) -> dict:
    returns = [r["final_return"] for r in rows if r["final_return"] is not None]
    return {
        "wall_s_median": statistics.median(r["wall_s"] for r in rows),
        "final_return_mean": round(statistics.mean(returns), 1) if returns else None,
        "final_return_sd": round(statistics.stdev(returns), 1) if len(returns) > 1 else None,
        "finished": sum(r["env_steps"] is not None for r in rows),
    }


@contextmanager
def _none() -> Iterator[None]:
    yield None
