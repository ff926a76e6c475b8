"""runtime/study/sweep.py: which finished cells a resumed grid keeps."""

from __future__ import annotations

from pathlib import Path

from zenpref.common.presets import resolve
from zenpref.runtime.study.sweep import Cell, Job, finished_as_planned


def finished(run_dir: Path, job: Job, name: str = "smoke-pebble-s7-120000") -> None:
    """A run directory as `zenpref run` leaves it (its config, under a per-invocation name) and
    the sweep marks it (result.json)."""
    run_dir.mkdir(parents=True)
    cfg = resolve(job.cell.preset, job.cell.method, list(job.overrides), seed=job.cell.seed, name=name)
    (run_dir / "config.json").write_text(cfg.to_json())
    (run_dir / "result.json").write_text("{}")


def test_a_resumed_grid_keeps_a_run_made_with_its_cells_config_and_reruns_one_made_with_another(tmp_path):
    said: list[str] = []
    job = Job(Cell("smoke", "pebble", 7), tmp_path / "a", ("reward.max_epochs=200",))
    finished(job.run_dir, job)
    assert finished_as_planned(job, said.append) and said == []

    # The cell has since changed (a new override): the old run is not part of this grid.
    changed = Job(job.cell, job.run_dir, ("reward.max_epochs=200", "reward.bpref_entropy_moments=true"))
    assert not finished_as_planned(changed, said.append)
    assert said == ["  rerun a: it ran with another config: reward.bpref_entropy_moments: False -> True"]

    unfinished = Job(job.cell, tmp_path / "b")
    assert not finished_as_planned(unfinished, said.append) and len(said) == 1
