"""Faults on a live run: kill -9 of each role (the launcher restarts it, it resumes from its
checkpoint) and of the whole run (`zenpref run --resume`). Labels acknowledged are never lost."""

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from zenpref.common.metrics import read_metrics
from zenpref.common.presets import resolve
from zenpref.reward_service.label_store import LabelStore
from zenpref.runtime.run.launcher import launch

pytestmark = [pytest.mark.slow, pytest.mark.processes]
ZENPREF = str(Path(sys.executable).parent / "zenpref")
EVERY = 1000  # checkpoint interval of the learner in these tests, env steps
WHOLE_EVERY = 1300


def labels_in(run_dir: Path) -> int:
    store = LabelStore(run_dir / "labels.sqlite")
    try:
        return store.count()[0]
    finally:
        store.close()


def full_rounds_only(labels: int, cfg) -> bool:  # noqa: ANN001
    """As many labels as an undisturbed run: a full round at each point due before the last
    step (the round due at the last step itself may or may not finish before the stop)."""
    first = cfg.schedule.seed_steps + cfg.schedule.unsup_steps
    rounds = len(range(first, cfg.schedule.total_env_steps, cfg.reward.num_interact))
    per_round = cfg.reward.queries_per_round
    return labels % per_round == 0 and rounds * per_round <= labels <= cfg.reward.max_feedback


def learner_steps(records: list[dict]) -> list[int]:
    return [r["env_steps"] for r in records if r["role"] == "learner" and "learner/updates" in r]


def test_each_role_killed_mid_run_is_restarted_and_the_run_finishes_with_every_label(tmp_path):
    sets = ["schedule.total_env_steps=7000", f"reliability.checkpoint_every_steps={EVERY}"]
    sets += ["reliability.restart_backoff_s=0.5"]
    cfg = resolve("smoke", "ours", sets, name="kill-each")
    plan = [("oracle", 1500), ("reward", 2600), ("learner", 3600), ("actor-0", 4600)]
    killed: dict[str, dict] = {}

    def kill_next(result, procs):
        if len(killed) == len(plan):
            return
        name, at = plan[len(killed)]
        previous = plan[len(killed) - 1][0] if killed else None
        back = previous is None or result.restarts.get(previous, 0) == 1 and procs[previous].is_alive()
        if back and result.env_steps >= at and procs[name].is_alive():
            labels = labels_in(tmp_path / "run")
            os.kill(procs[name].pid, signal.SIGKILL)
            killed[name] = {"env_steps": result.env_steps, "labels": labels}

    result = launch(cfg, tmp_path / "run", timeout_s=600, on_tick=kill_next)
    assert list(killed) == [name for name, _ in plan], (killed, result.restarts)
    assert result.finished, (result.restarts, result.gave_up)
    assert result.restarts == {name: 1 for name, _ in plan} and not result.gave_up
    assert all(code == 0 for code in result.exit_codes.values()), result.exit_codes
    # Every label acknowledged before a kill is still there, and the budget was spent.
    final_labels = labels_in(tmp_path / "run")
    assert all(final_labels >= k["labels"] for k in killed.values())
    assert full_rounds_only(final_labels, cfg), final_labels
    records = read_metrics(tmp_path / "run" / "metrics.jsonl")
    steps = learner_steps(records)
    # The learner came back at its checkpoint: at most one interval (plus chunks in flight) redone.
    drops = [a - b for a, b in zip(steps, steps[1:], strict=False) if b < a]
    assert len(drops) <= 1 and all(d <= EVERY + cfg.learner.max_steps_ahead for d in drops), drops
    assert steps[-1] >= cfg.schedule.total_env_steps
    print(f"\nFIGURES kill-each: killed={killed} restarts={result.restarts} labels_final={final_labels} "
          f"learner_steps_redone={drops} wall_s={result.wall_s:.0f}")  # fmt: skip
    evals = sorted({r["env_steps"] for r in records if r.get("eval/true_return") is not None})
    assert evals[-1] == cfg.schedule.total_env_steps - cfg.schedule.total_env_steps % cfg.schedule.eval_every


def test_a_run_killed_whole_resumes_from_its_checkpoints(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [
        ZENPREF,
        "run",
        "--preset",
        "smoke",
        "--method",
        "pebble",
        "--steps",
        "6000",
        "--run-dir",
        str(run_dir),
    ]
    # The learner's checkpoints (every 1300 steps) fall between the reward service's (after
    # each round, every 1000): a resumed learner redoes steps the reward service had counted.
    cmd += ["--set", f"reliability.checkpoint_every_steps={WHOLE_EVERY}", "--name", "kill-all"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 300
    steps: list[int] = []
    while time.monotonic() < deadline and (not steps or steps[-1] < 3500):
        time.sleep(1)
        if (run_dir / "metrics.jsonl").exists():
            steps = learner_steps(read_metrics(run_dir / "metrics.jsonl"))
    os.killpg(proc.pid, signal.SIGKILL)  # the launcher and every role process at once
    proc.wait(timeout=30)
    assert steps and steps[-1] >= 3500, "the run did not get far enough to be killed"
    labels_before = labels_in(run_dir)
    assert labels_before > 0

    resumed = subprocess.run(
        [ZENPREF, "run", "--resume", str(run_dir)], capture_output=True, text=True, timeout=400
    )
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    records = read_metrics(run_dir / "metrics.jsonl")
    after = learner_steps(records)[len(steps) :]
    # Counters go on from the checkpoint: no restart from zero, at most one interval redone.
    assert after[0] >= steps[-1] - WHOLE_EVERY - 1000, (steps[-1], after[:3])
    assert after[-1] >= 6000
    cfg = resolve("smoke", "pebble", ["schedule.total_env_steps=6000"])
    labels_after = labels_in(run_dir)
    # One env-step count for the run: no role counts the steps the actors took again twice.
    most: dict[str, int] = {}
    for r in records:
        most[r["role"]] = max(most.get(r["role"], 0), r["env_steps"])
    assert all(n <= 6000 for n in most.values()), f"env steps counted past the run's: {most}"
    # Each round was asked at its scheduled step (the barrier holds the actors there; a chunk
    # per actor may be in flight), and is whole.
    asked = rounds_asked(run_dir)
    first, every = cfg.schedule.seed_steps + cfg.schedule.unsup_steps, cfg.reward.num_interact
    late = {r: (step, first + r * every) for r, (step, _n) in asked.items()
            if not first + r * every <= step < first + r * every + cfg.actor.chunk_steps}  # fmt: skip
    print(
        f"\nFIGURES kill-all: killed_at_learner_steps={steps[-1]} resumed_at={after[0]} "
        f"labels_before={labels_before} labels_after={labels_after} final_steps={after[-1]} "
        f"max_env_steps_per_role={most} rounds_asked_at={ {r: s for r, (s, _n) in asked.items()} }"
    )
    assert not late, f"rounds not asked at their step (asked, scheduled): {late}"
    # Every label acknowledged before the kill is kept, and every round is whole.
    assert labels_before <= labels_after <= cfg.reward.max_feedback
    assert all(n == cfg.reward.queries_per_round for _s, n in asked.values()), asked
    assert full_rounds_only(labels_after, cfg), labels_after


def rounds_asked(run_dir: Path) -> dict[int, tuple[int, int]]:
    """Round -> (the env step its training queries were asked at, the latest if a restart
    asked the rest of the round later, and how many were answered)."""
    with sqlite3.connect(f"file:{run_dir / 'labels.sqlite'}?mode=ro", uri=True) as db:
        rows = db.execute(
            "SELECT round, MAX(asked_at_step), COUNT(*) FROM labels WHERE purpose = 'train' GROUP BY round"
        ).fetchall()
    return {r: (step, n) for r, step, n in rows}
