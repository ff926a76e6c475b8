"""Runs per core-hour of one cell, as packs of N seeds against N separate serial runs.

Every run is a whole `zenpref run --serial` in a fresh process pinned to one core with one torch
thread, start-up included: N seeds as one pack (`--seeds`), and one seed alone, whose wall time
N separate runs would take N times over on that core. A pack's speed-up is
`N * wall(one seed alone) / wall(pack of N)`. The single runs are timed before and after the
packs and averaged, so that a drift of the machine during the bench shows.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from zenpref.bench.common import machine

CLI = "from zenpref.runtime.cli.app import main; main()"


def _run(args: list[str], core: int | None) -> float:
    """Wall seconds of one `zenpref ...` process, pinned to `core` where the OS allows it."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def pin() -> None:
        if core is not None and hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {core})

    started = time.monotonic()
    done = subprocess.run([sys.executable, "-c", CLI, *args], env=env, preexec_fn=pin,
                          capture_output=True, text=True)  # fmt: skip
    wall = time.monotonic() - started
    if done.returncode != 0:
        raise RuntimeError(f"zenpref {' '.join(args)} failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    return wall


def _final_returns(run_dir: Path) -> list[float]:
    """The final evaluation return of every seed directory under `run_dir` (or of the run itself)."""
    dirs = sorted(run_dir.glob("seed-*")) or [run_dir]
    out = []
    for d in dirs:
        evals = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        evals = [r for r in evals if r.get("eval/true_return") is not None]
        out.append(float(max(evals, key=lambda r: r["env_steps"])["eval/true_return"]))
    return out


def _learner_precision(run_dir: Path) -> str:
    """What the learner computed in, as its heartbeats say ("auto" resolves per run)."""
    first = sorted(run_dir.glob("seed-*"))[:1] or [run_dir]
    for line in (first[0] / "metrics.jsonl").read_text().splitlines():
        if (bf16 := json.loads(line).get("learner/precision_bf16")) is not None:
            return "bf16" if bf16 else "fp32"
    return "unknown"


def measure(
    base_args: list[str],
    sizes: tuple[int, ...],
    first_seed: int = 1,
    core: int | None = 0,
    say: Callable[[str], None] = print,
) -> dict:
    """`base_args`: the `zenpref run` arguments of the cell (preset, method, overrides)."""
    common = [*base_args, "--serial", "--set", "threads=1"]
    rows, singles, single_precision = [], [], set()
    with tempfile.TemporaryDirectory(prefix="zenpref-pack-bench-") as tmp:

        def single(tag: str) -> float:
            run_dir = Path(tmp) / f"single-{tag}"
            wall = _run(["run", *common, "--seed", str(first_seed), "--run-dir", str(run_dir)], core)
            single_precision.add(_learner_precision(run_dir))
            say(f"one seed alone ({tag}): {wall:.1f} s")
            return wall

        singles.append(single("before"))
        for n in sizes:
            seeds = ",".join(str(first_seed + i) for i in range(n))
            run_dir = Path(tmp) / f"pack-{n}"
            wall = _run(["run", *common, "--seeds", seeds, "--run-dir", str(run_dir)], core)
            rows.append({
                "seeds": n, "wall_s": round(wall, 1), "final_returns": _final_returns(run_dir),
                "learner_precision": _learner_precision(run_dir),
            })  # fmt: skip
            say(f"pack of {n}: {wall:.1f} s")
        singles.append(single("after"))
    alone = statistics.mean(singles)
    for row in rows:
        row["runs_per_core_hour"] = round(row["seeds"] * 3600 / row["wall_s"], 2)
        row["speedup_vs_separate"] = round(row["seeds"] * alone / row["wall_s"], 2)
    return {
        "machine": machine() | {"pinned_core": core},
        "args": common,
        "single_run_s": [round(s, 1) for s in singles],
        "single_learner_precision": sorted(single_precision),
        "single_runs_per_core_hour": round(3600 / alone, 2),
        "packs": rows,
    }


def _bootstrap_diff(
    a: list[float], b: list[float], draws: int = 10_000, seed: int = 0
) -> tuple[float, float, float]:
    """mean(a) - mean(b) and its 95 % percentile bootstrap interval (each side resampled)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    xa, xb = np.asarray(a), np.asarray(b)
    diffs = rng.choice(xa, (draws, xa.size)).mean(1) - rng.choice(xb, (draws, xb.size)).mean(1)
    low, high = np.percentile(diffs, [2.5, 97.5])
    return float(xa.mean() - xb.mean()), float(low), float(high)


def equivalence(
    base_args: list[str],
    seeds: list[int],
    cores: tuple[int, int] = (0, 1),
    say: Callable[[str], None] = print,
) -> dict:
    """The same seeds as one pack (on `cores[0]`) and each alone, one after another (on
    `cores[1]`), at the same time (one after the other if the cores are the same): their final
    returns and the difference in means."""
    import concurrent.futures

    common = [*base_args, "--serial", "--set", "threads=1"]
    with tempfile.TemporaryDirectory(prefix="zenpref-pack-eq-") as tmp:
        root = Path(tmp)

        def packed() -> float:
            seeds_arg = ",".join(map(str, seeds))
            wall = _run(["run", *common, "--seeds", seeds_arg, "--run-dir", str(root / "pack")], cores[0])
            say(f"the pack of {len(seeds)}: {wall:.0f} s")
            return wall

        def alone() -> list[float]:
            walls = []
            for seed in seeds:
                walls.append(
                    _run(["run", *common, "--seed", str(seed), "--run-dir", str(root / f"s{seed}")], cores[1])
                )
                say(f"seed {seed} alone: {walls[-1]:.0f} s")
            return walls

        with concurrent.futures.ThreadPoolExecutor(2 if cores[0] != cores[1] else 1) as pool:
            pack_job, alone_job = pool.submit(packed), pool.submit(alone)
            pack_wall, alone_walls = pack_job.result(), alone_job.result()
        packed_returns = _final_returns(root / "pack")
        alone_returns = [_final_returns(root / f"s{seed}")[0] for seed in seeds]
    diff, low, high = _bootstrap_diff(packed_returns, alone_returns)
    return {
        "machine": machine() | {"cores": list(cores)},
        "args": common,
        "seeds": seeds,
        "packed": {"final_returns": packed_returns, "wall_s": round(pack_wall, 1)},
        "alone": {"final_returns": alone_returns, "wall_s": [round(w, 1) for w in alone_walls]},
        "packed_minus_alone": {"mean": round(diff, 1), "ci95": [round(low, 1), round(high, 1)]},
    }
