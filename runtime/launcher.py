"""`zenpref run`: every role of a run as its own process on one Zenoh bus, watched to the end.

The launcher listens on a loopback endpoint (or `--listen`), spawns the topology's roles
connected to it, records every metric into the run directory, prints progress, notices
roles joining and leaving (liveliness), and stops the run once the learner is done and the
final evaluation is in.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from zenpref.common import wire
from zenpref.common.bus import Bus, Every
from zenpref.common.config import ExperimentConfig
from zenpref.common.zenoh_config import BusSettings, free_port
from zenpref.runtime.recorder import Recorder
from zenpref.runtime.roles import role_process_main
from zenpref.runtime.topology import RoleSpec, topology

log = logging.getLogger("zenpref.launcher")


@dataclass
class LaunchResult:
    run_dir: Path
    evals: list[dict] = field(default_factory=list)
    env_steps: int = 0
    labels: int = 0
    updates: int = 0
    policy_version: int = 0
    reward_version: int = 0
    joined: list[str] = field(default_factory=list)
    left: list[str] = field(default_factory=list)
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    finished: bool = False
    wall_s: float = 0.0
    endpoint: str = ""


def final_eval_step(cfg: ExperimentConfig) -> int | None:
    every, total = cfg.schedule.eval_every, cfg.schedule.total_env_steps
    return (total // every) * every if total >= every else None


def launch(
    cfg: ExperimentConfig,
    run_dir: str | Path,
    actors: int = 1,
    listen: str | None = None,
    progress: Callable[[str], None] | None = None,
    timeout_s: float | None = None,
    on_tick: Callable[[LaunchResult, dict[str, mp.Process]], None] | None = None,
) -> LaunchResult:
    run_dir = Path(run_dir)
    if run_dir.exists() and any(run_dir.iterdir()):
        raise FileExistsError(f"run directory {run_dir} is not empty; choose a new one")
    run_dir.mkdir(parents=True, exist_ok=True)
    config_json = cfg.to_json()
    (run_dir / "config.json").write_text(config_json)
    say = progress or (lambda _m: None)
    endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
    child_settings = BusSettings(connect=(endpoint.replace("0.0.0.0", "127.0.0.1"),))
    result = LaunchResult(run_dir, endpoint=endpoint)
    started = time.monotonic()
    ctx = mp.get_context("spawn")  # Zenoh sessions do not survive fork()
    recorder = Recorder(run_dir)
    procs: dict[str, mp.Process] = {}
    # The launcher is a router, so that roles on other hosts reach every local role through it.
    with Bus(BusSettings(mode="router", listen=(endpoint,)), cfg.name, "launcher", "launcher") as bus:
        metrics = bus.inbox(bus.keys.metrics_all, wire.decode_metrics)
        alive = bus.session.liveliness().declare_subscriber(
            bus.keys.alive_all, zenoh.handlers.FifoChannel(1024), history=True
        )
        bus.ready()
        for spec in topology(cfg, actors):
            procs[spec.instance] = _spawn(ctx, spec, config_json, child_settings, run_dir)
        say(f"run {cfg.name}: {len(procs)} role processes on {endpoint}; run directory {run_dir}")
        final_step = final_eval_step(cfg)
        tick = Every(2.0)
        try:
            while True:
                for rec in metrics.drain():
                    recorder.add(rec)
                _liveliness(alive, result, say)
                _update(result, recorder)
                if on_tick is not None:
                    on_tick(result, procs)
                evaluator_alive = procs["actor-0"].is_alive() if "actor-0" in procs else False
                final_in = final_step is None or any(e["env_steps"] >= final_step for e in recorder.evals)
                if recorder.value("learner", "learner/done") and (final_in or not evaluator_alive):
                    result.finished = True
                    break
                crashed = [
                    n
                    for n, p in procs.items()
                    if p.exitcode not in (None, 0) and n in ("learner", "reward", "oracle")
                ]
                if crashed:
                    say(f"role(s) {', '.join(crashed)} exited with an error; see {run_dir / 'logs'}")
                    break
                if timeout_s is not None and time.monotonic() - started > timeout_s:
                    say(f"timed out after {timeout_s:.0f}s")
                    break
                if tick():
                    say(_status_line(cfg, result, recorder))
                metrics.wait(0.2)
        except KeyboardInterrupt:
            say("interrupted: stopping the run")
        bus.send_stop("run finished" if result.finished else "run aborted")
        _join(procs, result)
        for rec in metrics.drain():
            recorder.add(rec)
        alive.undeclare()
    recorder.close()
    _update(result, recorder)
    result.evals = sorted(recorder.evals, key=lambda r: r["env_steps"])
    result.wall_s = time.monotonic() - started
    return result


def _spawn(
    ctx: mp.context.BaseContext,
    spec: RoleSpec,
    config_json: str,
    settings: BusSettings,
    run_dir: Path,
) -> mp.Process:
    proc = ctx.Process(
        target=role_process_main,
        args=(spec, config_json, settings, str(run_dir)),
        name=spec.instance,
        daemon=False,
    )
    proc.start()
    return proc


def _liveliness(alive: zenoh.Subscriber, result: LaunchResult, say: Callable[[str], None]) -> None:
    sample = alive.try_recv()
    while sample is not None:
        parsed = wire.parse_alive_key(str(sample.key_expr))
        if parsed is not None and parsed[0] != "launcher":
            name = parsed[1]
            if sample.kind == zenoh.SampleKind.PUT:
                result.joined.append(name)
            else:
                result.left.append(name)
                say(f"{parsed[0]} {name} left the run")
        sample = alive.try_recv()


def _update(result: LaunchResult, recorder: Recorder) -> None:
    result.env_steps = int(recorder.value("learner", "env_steps", 0))
    result.updates = int(recorder.value("learner", "learner/updates", 0))
    result.policy_version = int(recorder.value("learner", "policy_version", 0))
    result.reward_version = int(recorder.value("reward", "reward_version", 0) or 0)
    result.labels = int(recorder.value("reward", "labels", 0) or 0)


def _status_line(cfg: ExperimentConfig, result: LaunchResult, recorder: Recorder) -> str:
    last_eval = f"{recorder.evals[-1]['eval/true_return']:.1f}" if recorder.evals else "-"
    labels = (
        f" | labels {result.labels}/{cfg.reward.max_feedback} | reward v{result.reward_version}"
        if cfg.uses_reward_model
        else ""
    )
    return (
        f"env steps {result.env_steps:,}/{cfg.schedule.total_env_steps:,}{labels} "
        f"| policy v{result.policy_version} | updates {result.updates:,} | eval return {last_eval}"
    )


def _join(procs: dict[str, mp.Process], result: LaunchResult, grace_s: float = 20.0) -> None:
    deadline = time.monotonic() + grace_s
    for proc in procs.values():
        proc.join(timeout=max(0.1, deadline - time.monotonic()))
    for name, proc in procs.items():
        if proc.is_alive():
            log.warning("%s did not stop in time; terminating it", name)
            proc.terminate()
            proc.join(timeout=5)
        result.exit_codes[name] = proc.exitcode
