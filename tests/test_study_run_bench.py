"""`zenpref bench study-run`: the idle check, the three sides on the same seeds, one process at a
time pinned to one core, the summary and the section it writes into docs/performance.md.

B-Pref is not installed in CI (its own venv, gym 0.21 and hydra 0.11): its side is a child that
writes what a finished train_PEBBLE.py run leaves (eval.csv) and the core it ran on. zenpref's
sides are real `zenpref run --serial` runs of the study's cell at a tiny size.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers import zenpref_cli
from tests.live_run import settings
from zenpref.bench import idle, study_run, study_run_page
from zenpref.runtime.cli.bench import _cell_args

pytestmark = [pytest.mark.slow, pytest.mark.processes, pytest.mark.short_run]

TINY = [
    "schedule.total_env_steps=400",
    "schedule.seed_steps=100",
    "schedule.unsup_steps=100",
    "reward.num_interact=200",
    "schedule.eval_every=400",
    "schedule.eval_episodes=1",
    "learner.reset_updates=5",
    "reward.max_epochs=2",
]


@pytest.fixture
def spinner() -> Iterator[subprocess.Popen]:
    """A process of the test's own that keeps a core busy (a grid's run, to the bench)."""
    code = "print('ready', flush=True)\nwhile True: pass"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline() == "ready\n"  # started, now spinning
    try:
        yield proc
    finally:
        proc.kill()
        proc.wait()


def test_a_busy_process_makes_the_machine_not_idle_and_is_named(spinner):
    found = idle.busy_processes(sample_s=1.0)
    (mine,) = [p for p in found if p.pid == spinner.pid]
    assert mine.command == "python" and os.getpid() not in {p.pid for p in found}  # the asker is not busy
    # On an idle machine the spinner has a whole core (over MAX_PROCESS_SHARE); beside a grid, less.
    load = idle.Load((0.0, 0.0, 0.0), 2, (mine,), 1.0)
    assert f"python (pid {spinner.pid}, " in load.problem(max_share=min(mine.cpu_share, 0.4) / 2)
    loaded = idle.Load((0.0, 0.0, 0.0), 2, (idle.BusyProcess(mine.pid, "python", 0.97),), 1.0)
    with pytest.raises(idle.MachineBusy, match="not idle.*--allow-load"):
        idle.require_idle(loaded, allow_load=False)
    warned: list[str] = []
    assert idle.require_idle(loaded, allow_load=True, say=warned.append) == loaded.problem()
    assert warned and warned[0].startswith("WARNING")


def test_the_load_average_alone_decides_only_where_asked():
    quiet = idle.Load((0.2, 0.3, 0.3), 2, (), 1.0)
    loaded = idle.Load((3.1, 2.0, 1.0), 2, (), 1.0)
    assert quiet.problem() is None and "load average 3.10 on 2 CPUs" in loaded.problem()
    assert loaded.problem(with_load_average=False) is None  # just after a run of one's own


def test_the_cli_refuses_a_loaded_machine_before_anything_is_set_up(spinner, tmp_path):
    code, output = zenpref_cli("bench", "study-run", "--bpref", tmp_path / "nowhere", "--work", tmp_path)
    assert code != 0 and "not idle" in output and "--allow-load" in output
    assert not (tmp_path / "venv").exists()  # refused before B-Pref's venv (minutes) was made


FAKE_BPREF = (
    "import os, pathlib, sys; d = pathlib.Path(sys.argv[1]); seed = int(sys.argv[2]); "
    "d.joinpath('core').write_text(','.join(map(str, sorted(os.sched_getaffinity(0))))); "
    "d.joinpath('eval.csv').write_text('episode,step,episode_reward,true_episode_reward\\n'"
    " f'1,200,1.0,5.0\\n2,400,2.0,{seed % 100}.0\\n')"
)


def test_three_sides_on_the_same_seeds_one_at_a_time_on_one_core(tmp_path):
    seeds, out, page = [12345, 23451], tmp_path / "study-run.json", tmp_path / "performance.md"
    page.write_text("# Performance\n\nThe authors' own text.\n")
    started: list[int] = []

    def bpref(seed: int, run_dir: Path) -> tuple[list[str], dict[str, str]]:
        started.append(seed)
        return [sys.executable, "-c", FAKE_BPREF, str(run_dir), str(seed)], dict(os.environ)

    cell_args = _cell_args("pebble", 40, None) + settings(*TINY)
    pages: list[str] = []

    def on_result(result: dict) -> None:
        study_run_page.write_section(page, study_run_page.section(result, str(out)))
        pages.append(page.read_text())

    header = {"command": "zenpref bench study-run --steps 400 --allow-load", "labels": 40, "steps": 400}
    result = study_run.measure(seeds, cell_args, bpref, tmp_path / "runs", out, header, core=0,
                               allow_load=True, say=lambda _: None, on_result=on_result)  # fmt: skip

    assert [r["name"] for r in result["runs"]] == [
        "bpref-12345", "single-12345", "pack-2", "single-23451", "bpref-23451",
    ]  # fmt: skip
    assert started == seeds
    for seed in seeds:  # pinned: B-Pref's process saw one core, and every command was taskset's
        assert (tmp_path / "runs" / f"bpref-{seed}" / "core").read_text() == "0"
    assert all(run["command"][:3] == ["taskset", "-c", "0"] for run in result["runs"])
    for run in result["runs"]:
        assert (
            run["wall_s"] > 0
            and run["cpu_s"] > 0
            and set(run["final_returns"]) == set(map(str, run["seeds"]))
        )
        assert all(value is not None for value in run["final_returns"].values())
    assert result["runs"][0]["final_returns"] == {"12345": 45.0}

    summary = json.loads(out.read_text())["summary"]
    assert summary["complete"] and summary["sides"]["pack"]["runs"] == 2
    assert summary["sides"]["pack"]["processes"] == 1 and summary["sides"]["single"]["processes"] == 2
    assert summary["sides"]["bpref"]["final_return_mean"] == 48.0  # 45 and 51
    for side, target in study_run.TARGETS.items():
        ratio = summary["ratios"][side]
        assert ratio["target"] == target and ratio["runs_per_core_hour_over_bprefs"] > 0
    assert set(summary["returns_minus_bprefs"]) == {"single", "pack"}
    assert json.loads(out.read_text())["loads"][0]["at"] == "start"

    text = page.read_text()
    assert (
        text.startswith("# Performance\n\nThe authors' own text.\n") and text.count(study_run_page.START) == 1
    )
    under_load = any(entry["problem"] for entry in result["loads"])
    assert ("Under load, not a result" in text) == under_load and ("was idle" in text) != under_load
    assert all(f"`{flag}`" in text for flag in result["machine"]["cpu_flags"])  # the flags it ran on
    assert "zenpref bench study-run --steps 400 --allow-load" in text and len(pages) == 6

    # A second call finds every run done and runs none of them again.
    again = study_run.measure(seeds, cell_args, bpref, tmp_path / "runs", out, header, core=0,
                              allow_load=True, say=lambda _: None)  # fmt: skip
    assert started == seeds and [r["wall_s"] for r in again["runs"]] == [r["wall_s"] for r in result["runs"]]


def test_waiting_for_an_idle_machine_gives_up_with_the_last_reading():
    said: list[str] = []
    load = idle.wait_for_idle(0.0, say=said.append, sample_s=0.1)
    # No time to wait: one reading, idle or not, and no wait announced; the caller decides.
    assert isinstance(load, idle.Load) and load.sample_s == 0.1 and said == []
