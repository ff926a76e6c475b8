"""`zenpref sweep --slurm` on a one-node SLURM cluster (deploy/slurm/local-cluster.sh): the grid's
units as one job array (a task a pack), finished cells skipped when submitted again, a failed
cell reported with its log, and --slurm-args given to sbatch."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.live_run import settings

pytestmark = [pytest.mark.slow, pytest.mark.processes, pytest.mark.short_run]

ZENPREF = str(Path(sys.executable).parent / "zenpref")
SHORT = ["schedule.total_env_steps=1000", "schedule.eval_every=1000", "schedule.eval_episodes=1"]


def sweep(env: dict[str, str], out: Path, *args: str, sets: list[str] = SHORT) -> subprocess.CompletedProcess:
    cmd = [ZENPREF, "sweep", "--preset", "smoke", "--methods", "sac-gt", "--serial", "--slurm"]
    cmd += ["--out", str(out), *settings(*sets)]
    return subprocess.run([*cmd, *args], env=env, capture_output=True, text=True, timeout=400)


def test_a_slurm_sweep_runs_a_pack_per_array_task_and_a_second_submission_skips_the_done_cells(
    slurm_cluster, tmp_path
):
    grid = tmp_path / "grid"
    first = sweep(slurm_cluster, grid, "--seeds", "3", "--pack", "2", "--slurm-args", "--time 10")
    assert first.returncode == 0, first.stdout + first.stderr
    assert first.stdout.count("submitted job array") == 1, first.stdout
    cells = sorted(p for p in grid.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert len(cells) == 3 and "FAILED" not in first.stdout, first.stdout
    # Two array tasks: seeds 1 and 2 as one pack, seed 3 alone.
    (submission,) = grid.glob(".slurm-*")
    units = json.loads((submission / "units.json").read_text())["units"]
    assert [len(unit) for unit in units] == [2, 1]
    packed = {Path(row["run_dir"]).name for row in units[0]}
    for cell in cells:
        result = json.loads((cell / "result.json").read_text())
        assert result["pack"] == (2 if cell.name in packed else 1)
        assert any('"eval/true_return"' in line for line in (cell / "metrics.jsonl").open())

    for cell in cells:
        (cell / "kept").touch()  # a cell run again would be cleared first
    again = sweep(slurm_cluster, grid, "--seeds", "3", "--pack", "2")
    assert again.returncode == 0, again.stderr
    assert "nothing to submit" in again.stdout and "submitted" not in again.stdout, again.stdout
    assert all((cell / "kept").exists() for cell in cells)


def test_a_failed_cell_is_reported_with_its_log_and_sbatch_options_reach_sbatch(slurm_cluster, tmp_path):
    broken = sweep(slurm_cluster, tmp_path / "broken", "--seeds", "1", sets=["env.task=gym:NoSuchTask-v0"])
    assert broken.returncode == 0, broken.stderr
    assert "FAILED" in broken.stdout and "cannot make 'NoSuchTask-v0'" in broken.stdout, broken.stdout
    assert not list((tmp_path / "broken").glob("*/result.json"))

    refused = sweep(slurm_cluster, tmp_path / "x", "--seeds", "1", "--slurm-args", "--partition no-such")
    assert refused.returncode != 0
    assert "sbatch refused the array" in refused.stderr and "partition" in refused.stderr, refused.stderr


def test_a_requeued_array_task_resumes_its_cell_from_its_checkpoints(slurm_cluster, tmp_path):
    grid, steps = tmp_path / "grid", 3000
    sets = [f"schedule.total_env_steps={steps}", "reliability.checkpoint_every_steps=1000"]
    cmd = [ZENPREF, "sweep", "--preset", "smoke", "--methods", "pebble", "--seeds", "1", "--slurm"]
    cmd += ["--out", str(grid), *settings(*sets)]
    submitter = subprocess.Popen(cmd, env=slurm_cluster, stdout=subprocess.PIPE, text=True)
    assert submitter.stdout is not None
    array = next(line for line in submitter.stdout if "submitted job array" in line).split()[3].rstrip(":")

    def learner_past(mark: int) -> dict | None:
        cells = [p for p in grid.iterdir() if p.is_dir() and not p.name.startswith(".")]
        if not cells or not (cells[0] / "checkpoints" / "learner.state").exists():
            return None
        metrics = cells[0] / "metrics.jsonl"
        rows = [json.loads(line) for line in metrics.read_text().splitlines()]
        rows = [r for r in rows if r.get("role") == "learner"]
        return rows[-1] if rows and rows[-1]["env_steps"] >= mark else None

    deadline = time.monotonic() + 300
    while (at := learner_past(1200)) is None:
        assert time.monotonic() < deadline and submitter.poll() is None, "the cell never got past 1 200 steps"
        time.sleep(1)
    assert not at.get("learner/done")
    # As a preemption with PreemptMode=REQUEUE would: the task is killed and runs again.
    subprocess.run(["scontrol", "requeue", f"{array}_0"], env=slurm_cluster, check=True)
    rest = submitter.communicate(timeout=500)[0]
    assert submitter.returncode == 0 and "1 of 1 cell(s) done" in rest, rest
    (cell,) = [p for p in grid.iterdir() if p.is_dir() and not p.name.startswith(".")]
    assert "resuming" in (cell.parent / f"{cell.name}.log").read_text()
    learner = [r for r in map(json.loads, (cell / "metrics.jsonl").read_text().splitlines())
               if r.get("role") == "learner"]  # fmt: skip
    after = [r["env_steps"] for r in learner if r["time"] > at["time"] + 5]
    # Went on from the checkpoint it had at the requeue (every 1 000 steps), not from nothing.
    assert min(after) >= at["env_steps"] - 1000, (at["env_steps"], after[:5])
    assert learner[-1]["learner/done"] and max(r["env_steps"] for r in learner) <= steps
