"""`zenpref reproduce cpu|gpu`: one command from nothing to a committed results page.

cpu: all six methods x N seeds on the `smoke` preset (Pendulum), the figures, the report with
the paper's ordering, and the offline recovery benchmark -> docs/results/cpu.md.
gpu: pebble and ours on quadruped-walk at paper network sizes, reduced steps, several seeds
in parallel on one GPU, sized for ten minutes of an H100 -> docs/results/gpu.md.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path

from zenpref.bench.common import machine
from zenpref.common.config import METHODS
from zenpref.common.presets import resolve
from zenpref.runtime.analysis import load_runs
from zenpref.runtime.plots import plot
from zenpref.runtime.report import report
from zenpref.runtime.sweep import sweep

WHY_CPU = """\
**Why this task.** The paper's tasks need a million environment steps per run — a day of CPU
each at paper sizes (docs/performance.md) — so they cannot be run six methods × several
seeds on two cores. The `smoke` preset is Pendulum-v1 with small networks: SAC on the true
reward solves it in about 10 000 steps, its reward is dense, and one distributed run takes
about a minute, so every method visibly learns within the 12 000-step budget and the whole
grid fits the two-hour limit. It is the preset the test suite uses, left exactly as it was
defined before this grid was run (it was not tuned to make any ordering appear). It uses
200 labels: 10 rounds of 20 at steps 1000, 2000, …, 10 000."""

GPU_OVERRIDES = (
    "schedule.total_env_steps=40000",
    "schedule.unsup_steps=4000",
    "schedule.eval_every=5000",
    "schedule.eval_episodes=5",
    "reward.num_interact=5000",
    "reward.max_feedback=400",
    "learner.publish_every=10",
    "learner.device=cuda",
    "reward.device=cuda",
    "learner.precision=bf16",
    "reward.precision=bf16",
)


def recovery_table(result: dict) -> str:
    lines = [
        "| variant | labels | held-out accuracy | Pearson | Spearman |",
        "|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        cells = [_mean_std(row, key) for key in ("accuracy", "pearson", "spearman")]
        lines.append(f"| {row['variant']} | {row['labels']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _mean_std(row: dict, key: str) -> str:
    mean, std = row[f"{key}_mean"], row[f"{key}_std"]
    return "—" if mean is None else f"{mean:.3f} ± {std or 0:.3f}"


def cpu(out: Path, grid_dir: Path, seeds: int, parallel: int, recovery_seeds: int, say=print) -> Path:  # noqa: ANN001
    from zenpref.bench import recovery

    started = time.time()
    command = "zenpref " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    dirs = sweep("smoke", list(METHODS), seeds, grid_dir, parallel, say=say)
    grid_s = time.time() - started
    runs = load_runs(dirs)
    figures_dir = out.parent / (out.stem + "-figures")
    figures = plot(runs, figures_dir)
    table = report(runs, command)
    say("recovery benchmark ...")
    rec = recovery.measure(seeds=recovery_seeds, say=say)
    (figures_dir / "recovery.json").write_text(json.dumps(rec, indent=1))
    total_s = time.time() - started
    m = machine()
    lines = [
        "# zenpref on two CPU cores: all six methods on the smoke preset",
        "",
        f"Made by `{command}` in {total_s / 60:.0f} minutes ({grid_s / 60:.0f} for the grid) on {m['cpu']}, "
        f"{m['cpus']} cores, torch {m['torch']}. Every run is a full distributed run (one process per role "
        "over loopback Zenoh); the grid's run directories are in the sweep's output directory.",
        "",
        WHY_CPU,
        "",
        *[f"![{p.stem}]({figures_dir.name}/{p.name})" for p in figures],
        "",
        table.replace("# Results:", "## Results:", 1),
        "## Reward recovery offline (`zenpref bench recovery`)",
        "",
        recovery.__doc__.split("\n\n", 1)[1].strip(),
        "",
        "Bank episode returns by action-noise scale (None = uniform random): "
        f"{rec['bank_episode_return_by_noise']}. Mean ± std over {recovery_seeds} seeds; "
        "500 held-out pairs and 500 held-out segments from a second bank.",
        "",
        recovery_table(rec),
        "",
    ]
    out.write_text("\n".join(lines))
    return out


def gpu_preset_overrides() -> list[str]:
    return list(GPU_OVERRIDES)


def gpu(out: Path, grid_dir: Path, seeds: int, parallel: int, say=print) -> Path:  # noqa: ANN001
    started = time.time()
    command = "zenpref " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    resolve("quadruped-walk", "ours", list(GPU_OVERRIDES))  # fail early on a bad override
    dirs = sweep(
        "quadruped-walk", ["pebble", "ours"], seeds, grid_dir, parallel, list(GPU_OVERRIDES), say=say
    )
    runs = load_runs(dirs)
    figures_dir = out.parent / (out.stem + "-figures")
    figures = plot(runs, figures_dir)
    m = machine()
    lines = [
        "# zenpref on one GPU: pebble and ours on quadruped-walk, paper sizes, reduced steps",
        "",
        f"Made by `{command}` in {(time.time() - started) / 60:.0f} min on {m['cuda']}, {m['cpus']} cores.",
        "Overrides of the quadruped-walk preset: " + ", ".join(f"`{o}`" for o in GPU_OVERRIDES) + ".",
        "",
        *[f"![{p.stem}]({figures_dir.name}/{p.name})" for p in figures],
        "",
        report(runs, command).replace("# Results:", "## Results:", 1),
    ]
    out.write_text("\n".join(lines))
    return out
