"""A run whose roles something else started (a SLURM job, commands by hand), watched from its
router: the launcher's watch without the processes. It records every metric into the run
directory, stops the run once it is over and says how it ended."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from zenpref.common import wire
from zenpref.common.bus import Bus, Inbox
from zenpref.common.bus_settings import BusSettings
from zenpref.common.config import ExperimentConfig
from zenpref.common.transport import Every
from zenpref.runtime.run.launcher import follow_liveliness
from zenpref.runtime.run.recorder import Recorder
from zenpref.runtime.run.result import RunResult
from zenpref.runtime.run.run_state import run_is_over, status_line, update_result

LEAVE_GRACE_S = 30.0
"""How long the router stays up after the stop for the roles to take it and leave: they reach
it, and each other, only through this router."""


def live(result: RunResult) -> set[str]:
    """The role instances whose liveliness token is up now (a restarted one joins again)."""
    return {name for name in result.joined if result.joined.count(name) > result.left.count(name)}


def watch_run(
    cfg: ExperimentConfig, settings: BusSettings, run_dir: Path, say: Callable[[str], None] = print
) -> RunResult:
    """Watch `cfg`'s run on a router session opened with `settings` until it is over (the learner
    is done and the final evaluation is in, or no evaluator is left), then stop it. A router
    restarted on the same directory keeps the evaluations already recorded."""
    run_dir.mkdir(parents=True, exist_ok=True)
    resume = (run_dir / "metrics.jsonl").exists()
    result = RunResult(run_dir, endpoint=", ".join(settings.listen), resumed=resume)
    recorder = Recorder(run_dir, resume=resume)
    started = time.monotonic()
    with Bus(settings, cfg.name, "launcher", "launcher") as bus:
        metrics = bus.inbox(bus.keys.metrics_all, wire.decode_metrics)
        alive = bus.session.liveliness().declare_subscriber(
            bus.keys.alive_all, zenoh.handlers.FifoChannel(1024), history=True
        )
        bus.ready()
        say(f"watching run {cfg.name}; metrics to {run_dir / 'metrics.jsonl'}")
        tick = Every(2.0)
        try:
            while not result.finished:
                _take(metrics, alive, recorder, result, say)
                result.finished = run_is_over(cfg, result, recorder, live(result))
                if tick():
                    say(status_line(cfg, result, recorder))
                metrics.wait(0.2)
        except KeyboardInterrupt:
            say("interrupted: stopping the run")
        bus.send_stop("run finished" if result.finished else "run aborted")
        deadline = time.monotonic() + LEAVE_GRACE_S
        while live(result) and time.monotonic() < deadline:
            _take(metrics, alive, recorder, result, say)
            metrics.wait(0.2)
        if live(result):
            say(f"still up {LEAVE_GRACE_S:.0f}s after the stop: {', '.join(sorted(live(result)))}")
        _take(metrics, alive, recorder, result, say)
        alive.undeclare()
        result.rejected = bus.rejections.fields()
    recorder.close()
    update_result(result, recorder)
    result.wall_s = time.monotonic() - started
    return result


def _take(
    metrics: Inbox, alive: zenoh.Subscriber, recorder: Recorder, result: RunResult, say: Callable[[str], None]
) -> None:
    for rec in metrics.drain():
        recorder.add(rec)
    follow_liveliness(alive, result, say)
    update_result(result, recorder)
