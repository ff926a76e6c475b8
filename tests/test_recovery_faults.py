"""Faults on a live run: kill -9 of each role (the launcher restarts it, it resumes from its
checkpoint) and of the whole run (`zenpref run --resume`). Labels acknowledged are never lost."""

import os
import signal
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.live_run import ZENPREF, LiveRun, labels_db, settings, wait_for
from tests.run_phases import (
    Incarnation,
    all_records,
    evaluated_at,
    run_phases,
    stored_label_ids,
    training_labels,
)
from zenpref.actors.driver import final_eval_step
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.settings.presets import resolve
from zenpref.runtime.run.launcher import launch

pytestmark = [pytest.mark.slow, pytest.mark.processes]
EVERY = 1000  # checkpoint interval of the learner in these tests, env steps


def full_rounds_only(labels: int, cfg) -> bool:  # noqa: ANN001
    """As many labels as an undisturbed run: a full round at each point due before the last
    step (the round due at the last step itself may or may not finish before the stop)."""
    first = cfg.schedule.seed_steps + cfg.schedule.unsup_steps
    rounds = len(range(first, cfg.schedule.total_env_steps, cfg.reward.num_interact))
    per_round = cfg.reward.queries_per_round
    return (
        labels % per_round == 0
        and min(rounds * per_round, cfg.reward.max_feedback) <= labels <= cfg.reward.max_feedback
    )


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
            labels = training_labels(tmp_path / "run")
            os.kill(procs[name].pid, signal.SIGKILL)
            killed[name] = {"env_steps": result.env_steps, "labels": labels}

    result = launch(cfg, tmp_path / "run", timeout_s=600, on_tick=kill_next)
    assert list(killed) == [name for name, _ in plan], (killed, result.restarts)
    assert result.finished, (result.restarts, result.gave_up)
    assert result.restarts == {name: 1 for name, _ in plan} and not result.gave_up
    assert all(code == 0 for code in result.exit_codes.values()), result.exit_codes
    # Every label acknowledged before a kill is still there, and the budget was spent.
    final_labels = training_labels(tmp_path / "run")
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


# One small run whose phases each outlast the 2 s between two heartbeats on an idle machine, or
# are seen by an event. Seed steps run at full speed, so an evaluation at 1 000 (each is filed at
# once) shows them. The actors run at most 250 steps ahead of the updates, so the intrinsic phase
# lasts 1 250 updates past the seed steps; round 0 at 3 500; the learner's checkpoints at 4 250
# and at the end (6 000); round 1, the last, at 4 500, then about 1 400 updates to the end; and a
# last evaluation of 400 episodes (seconds), as the learner says it is done with a heartbeat.
PHASED_TOTAL = 6000
PHASED = [
    "schedule.seed_steps=2000", "schedule.unsup_steps=1500", "schedule.eval_every=1000",
    "schedule.final_eval_episodes=400", "learner.max_steps_ahead=250", "reward.max_feedback=40",
    "reliability.checkpoint_every_steps=4250",
]  # fmt: skip


@dataclass(frozen=True)
class Kill:
    phase: str
    labels: set[str]  # the query ids labels.sqlite held after the kill
    resumed_at: int  # the learner's env steps in its first record of the killed incarnation
    learner_steps: int  # and in its last
    learner_checkpoint: bool


def kill_in_phase(run_dir: Path, args: list[str], phase: str, in_phase: Callable, log: Path) -> Kill:
    """`zenpref run ARGS` until its outputs show `phase`, then `kill -9` of its whole process group
    (the launcher and every role at once); the outputs must still show that phase after the kill."""
    run = Incarnation.starting(run_dir)
    live = LiveRun(args, log)

    def there() -> bool:
        run.refresh()
        return live.proc.poll() is not None or in_phase(run)

    try:
        wait_for(there, 600, phase, step=0.1)
    finally:
        live.kill_group()
    run.refresh()
    assert in_phase(run), f"the kill missed the phase {phase!r}: {live.tail()}"
    assert "restarting it" not in live.tail(10**7), f"a role died before the kill {phase!r}: {live.tail()}"
    steps = run.learner_steps()
    return Kill(phase, stored_label_ids(run_dir), steps[0], steps[-1], run.has_checkpoint("learner"))


def test_a_run_killed_whole_in_each_phase_resumes_and_finishes_with_every_label(tmp_path):
    """`kill -9` of the whole run in each phase of one run, `zenpref run --resume` after each: each
    resume reaches the next phase, the last one the end; every label stored before a kill is kept,
    and no role counts env steps past the budget."""
    run_dir, total = tmp_path / "run", PHASED_TOTAL
    cfg = resolve("smoke", "pebble", [f"schedule.total_env_steps={total}", *PHASED], name="kill-phases")
    first = ["--preset", "smoke", "--method", "pebble", "--steps", str(total), "--run-dir", str(run_dir)]
    first += [*settings(*PHASED), "--name", "kill-phases"]
    kills: list[Kill] = []
    for number, (phase, in_phase) in enumerate(run_phases(cfg)):
        args = first if number == 0 else ["--resume", str(run_dir)]
        kills.append(kill_in_phase(run_dir, args, phase, in_phase, tmp_path / f"run-{number}.log"))
        assert not number or kills[-2].labels <= kills[-1].labels, f"labels lost: killed {phase!r}"

    last = Incarnation.starting(run_dir)
    resumed = subprocess.run(
        [ZENPREF, "run", "--resume", str(run_dir)], capture_output=True, text=True, timeout=600
    )
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    assert "restarting it" not in resumed.stdout, resumed.stdout[-3000:]
    last.refresh()
    labels_after = stored_label_ids(run_dir)
    records = all_records(run_dir)
    # The learner went on from its checkpoint once it had one: at most an interval (and the steps
    # the actors may run ahead) redone.
    starts = [k.resumed_at for k in kills[1:]] + [last.learner_steps()[0]]
    every = cfg.reliability.checkpoint_every_steps
    redone = [
        (k.learner_steps, start) for k, start in zip(kills, starts, strict=True) if k.learner_checkpoint
    ]
    assert redone and all(start >= at - every - cfg.learner.max_steps_ahead for at, start in redone), redone
    # One env-step count for the run: no role counts the steps the actors took again twice.
    most: dict[str, int] = {}
    for r in records:
        most[r["role"]] = max(most.get(r["role"], 0), r["env_steps"])
    asked = rounds_asked(run_dir)
    print(
        "\nFIGURES kill-phases: "
        + "; ".join(
            f"{k.phase}: learner {k.resumed_at}->{k.learner_steps}, {len(k.labels)} labels" for k in kills
        )
        + f"; end: {len(labels_after)} labels, max_env_steps_per_role={most}, "
        f"rounds_asked_at={ {r: s for r, (s, _n) in asked.items()} }"
    )
    assert all(n <= total for n in most.values()), f"env steps counted past the run's: {most}"
    assert most["learner"] == total and evaluated_at(run_dir, final_eval_step(cfg.schedule))
    # Every label stored before a kill is kept; each round was asked at its step (the barrier holds
    # the actors there; a chunk per actor may be in flight) and is whole.
    assert all(k.labels <= labels_after for k in kills)
    late = late_rounds(asked, cfg)
    assert not late, f"rounds not asked at their step (asked, scheduled): {late}"
    assert all(n == cfg.reward.queries_per_round for _s, n in asked.values()), asked
    assert full_rounds_only(training_labels(run_dir), cfg), training_labels(run_dir)


def late_rounds(asked: dict[int, tuple[int, int]], cfg) -> dict[int, tuple[int, int]]:  # noqa: ANN001
    """Rounds not asked at their scheduled step (the barrier holds the actors there; a chunk
    per actor may be in flight): round -> (asked at, scheduled at)."""
    first, every = cfg.schedule.seed_steps + cfg.schedule.unsup_steps, cfg.reward.num_interact
    due = {r: first + r * every for r in asked}
    return {
        r: (step, due[r])
        for r, (step, _n) in asked.items()
        if not due[r] <= step < due[r] + cfg.actor.chunk_steps
    }


def rounds_asked(run_dir: Path) -> dict[int, tuple[int, int]]:
    """Round -> (the env step its training queries were asked at, the latest if a restart
    asked the rest of the round later, and how many were answered)."""
    sql = "SELECT round, MAX(asked_at_step), COUNT(*) FROM labels WHERE purpose = 'train' GROUP BY round"
    rows = labels_db(run_dir, sql)
    return {r: (step, n) for r, step, n in rows}
