"""`zenpref run`: every role of a run as its own process on one Zenoh bus, watched to the end.

The launcher listens on a loopback endpoint (or `--listen`), starts the topology's roles
connected to it (forked from one forkserver, runtime/run/role_processes.py), records every
metric into the run directory, prints progress, notices roles joining and leaving (liveliness),
and stops the run once the learner is done and the final evaluation is in.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import time
from collections.abc import Callable
from pathlib import Path

from zenpref.common.service.bus import Bus, Every
from zenpref.common.service.security import Secure, SecurityError, check_actors
from zenpref.common.service.zenoh_config import BusSettings, free_port
from zenpref.common.settings.config import ExperimentConfig
from zenpref.oracle.web_settings import WebSettings
from zenpref.runtime.run.feed import RunFeed
from zenpref.runtime.run.recorder import Recorder
from zenpref.runtime.run.restarts import restart_delay
from zenpref.runtime.run.result import RunResult
from zenpref.runtime.run.role_processes import RoleStart, role_context
from zenpref.runtime.run.roles import role_process_main
from zenpref.runtime.run.run_state import prepare_run_dir
from zenpref.runtime.run.topology import RoleSpec, topology
from zenpref.runtime.run.wandb_sink import WandbSettings, open_sink

log = logging.getLogger("zenpref.launcher")


class Supervisor:
    """Restarts role processes that die, with exponential back-off, up to a limit per role.

    A restarted role resumes from its own checkpoint in the run directory; the others keep
    going meanwhile (actors act on their last policy, the learner waits for data, the reward
    service waits for the oracle). After `max_restarts` a role is given up on: the run goes on
    without a dead actor, and stops if the learner, reward service or oracle is lost.
    """

    def __init__(
        self,
        spawn: Callable[[RoleSpec], mp.Process],
        specs: list[RoleSpec],
        result: RunResult,
        max_restarts: int,
        backoff_s: float,
        say: Callable[[str], None],
    ) -> None:
        self.spawn, self.result, self.say = spawn, result, say
        self.max_restarts, self.backoff_s = max_restarts, backoff_s
        self.specs = {spec.instance: spec for spec in specs}
        self.procs = {name: spawn(spec) for name, spec in self.specs.items()}
        self._due: dict[str, float] = {}

    def check(self) -> list[str]:
        """Restart what died and is due; returns essential roles given up on (the run must end)."""
        now = time.monotonic()
        lost = []
        for name, proc in self.procs.items():
            if proc.exitcode is None or name in self.result.gave_up:
                continue
            if name not in self._due:
                count = self.result.restarts.get(name, 0)
                delay = restart_delay(count, self.max_restarts, self.backoff_s)
                if delay is None:
                    self.result.gave_up.append(name)
                    self.say(f"{name} died (exit code {proc.exitcode}) {count + 1} times: giving up on it")
                    log.error("giving up on %s after %d restarts (exit code %s)", name, count, proc.exitcode)
                    if self.specs[name].role != "actor":
                        lost.append(name)
                    continue
                self._due[name] = now + delay
                self.say(f"{name} died (exit code {proc.exitcode}); restarting it in {delay:.0f}s")
            elif now >= self._due[name]:
                del self._due[name]
                self.result.restarts[name] = self.result.restarts.get(name, 0) + 1
                log.warning("restarting %s (restart %d)", name, self.result.restarts[name])
                self.procs[name] = self.spawn(self.specs[name])
        return lost


def launch(
    cfg: ExperimentConfig,
    run_dir: str | Path,
    actors: int = 1,
    listen: str | None = None,
    progress: Callable[[str], None] | None = None,
    timeout_s: float | None = None,
    on_tick: Callable[[RunResult, dict[str, mp.Process]], None] | None = None,
    resume: bool = False,
    secure_dir: str | Path | None = None,
    http: WebSettings | None = None,
    status_lines: bool = True,
    wandb_settings: WandbSettings | None = None,
) -> RunResult:
    """Run `cfg` in `run_dir` (new and empty; or, with `resume`, a killed run's directory,
    whose roles go on from their checkpoints). `status_lines`: say where the run stands every
    2 s (off when a progress bar shows it through `on_tick`). `wandb_settings`: also log every
    metrics record to a wandb run."""
    run_dir = Path(run_dir)
    specs = topology(cfg, actors, http)
    # Before anything is written, so that the same run directory can be retried.
    secure = checked_profile(secure_dir, specs, listen)
    prepare_run_dir(cfg, run_dir, resume)
    say = progress or (lambda _m: None)
    endpoint = listen or f"{'tls' if secure is not None else 'tcp'}/127.0.0.1:{free_port()}"
    result = RunResult(run_dir, endpoint=endpoint, resumed=resume)
    started = time.monotonic()
    recorder = Recorder(run_dir, open_sink(wandb_settings, cfg, run_dir, resume, say), resume=resume)
    # The launcher is a router, so that roles on other hosts reach every local role through it.
    router = BusSettings(mode="router", listen=(endpoint,), secure=secure)
    with Bus(router, cfg.name, "launcher", "launcher") as bus:
        feed = RunFeed(bus, result, recorder, say)
        bus.ready()
        settings = role_settings(endpoint, secure)
        supervisor = _supervisor(cfg, specs, settings, run_dir, result, say)
        how = f"{'resumed' if resume else 'started'}: {len(supervisor.procs)} role processes on {endpoint}"
        say(f"run {cfg.name} {how}; run directory {run_dir}")
        feed.watch(cfg, Launched(feed, supervisor, on_tick, timeout_s), Every(2.0) if status_lines else None)
        _join(supervisor.procs, result)
        feed.records()
        return feed.close(started)


def checked_profile(
    secure_dir: str | Path | None, specs: list[RoleSpec], listen: str | None
) -> Secure | None:
    """The secure profile, checked (SecurityError, a ValueError, says what is wrong): the router's
    identity, each local actor's own, and a TLS endpoint to listen on."""
    if secure_dir is None:
        return None
    secure = Secure(str(secure_dir), "router")
    secure.check(router=True)
    check_actors(secure.directory, [spec.instance for spec in specs if spec.role == "actor"])
    if listen is not None and not listen.startswith("tls/"):
        raise SecurityError(f"--secure needs a tls/ endpoint to listen on, got {listen}")
    return secure


def _supervisor(
    cfg: ExperimentConfig,
    specs: list[RoleSpec],
    settings: BusSettings,
    run_dir: Path,
    result: RunResult,
    say: Callable[[str], None],
) -> Supervisor:
    ctx = role_context()
    return Supervisor(
        lambda spec: _start_role(ctx, spec, cfg.to_json(), settings, run_dir),
        specs,
        result,
        cfg.reliability.max_restarts,
        cfg.reliability.restart_backoff_s,
        say,
    )


def role_settings(endpoint: str, secure: Secure | None) -> BusSettings:
    # Under the secure profile every role is a client of this router, so that all traffic
    # passes the router's access control (peers would also link to each other directly).
    return BusSettings(
        mode="client" if secure is not None else "peer",
        connect=(endpoint.replace("0.0.0.0", "127.0.0.1"),),
        secure=secure,
    )


class Launched:
    """The launcher's run as `run_state.watch` sees it: what the router hears, and role processes
    that the supervisor keeps up (the run stops short when it cannot, or at `timeout_s`)."""

    def __init__(
        self,
        feed: RunFeed,
        supervisor: Supervisor,
        on_tick: Callable[[RunResult, dict[str, mp.Process]], None] | None,
        timeout_s: float | None,
    ) -> None:
        self.feed, self.supervisor, self.on_tick, self.timeout_s = feed, supervisor, on_tick, timeout_s
        self.started = time.monotonic()

    def take(self) -> bool:
        self.feed.take()
        if self.on_tick is not None:
            self.on_tick(self.feed.result, self.supervisor.procs)
        return True

    def live(self) -> dict[str, mp.Process]:
        return self.supervisor.procs

    def stop_short(self) -> str | None:
        """Restart what died and is due; why the run must end, if it must."""
        if lost := self.supervisor.check():
            return f"role(s) {', '.join(lost)} could not be kept up; see {self.feed.result.run_dir / 'logs'}"
        if self.timeout_s is not None and time.monotonic() - self.started > self.timeout_s:
            return f"timed out after {self.timeout_s:.0f}s"
        return None

    def wait(self) -> None:
        self.feed.wait()


def _start_role(
    ctx: mp.context.BaseContext,
    spec: RoleSpec,
    config_json: str,
    settings: BusSettings,
    run_dir: Path,
) -> mp.Process:
    if settings.secure is not None:  # each role, and each actor, speaks as its own identity
        settings = dataclasses.replace(settings, secure=Secure(settings.secure.directory, identity(spec)))
    proc = ctx.Process(
        target=role_process_main,
        args=(spec, config_json, settings, str(run_dir), RoleStart()),
        name=spec.instance,
        daemon=False,
    )
    proc.start()
    return proc


def identity(spec: RoleSpec) -> str:
    """Whose certificate a role instance uses: its role's, or for an actor its own (actor-i)."""
    return spec.instance if spec.role == "actor" else spec.role


def _join(procs: dict[str, mp.Process], result: RunResult, grace_s: float = 90.0) -> None:
    # A stopping role writes its last checkpoint and closes its session; one still starting up
    # (a resumed run found finished at once) first loads torch and its state. 20 s was too short on
    # a loaded machine (the reward service took about 30 s to start at a load of 20 on 2 cores) and
    # killed roles that were stopping cleanly. The grace only costs time when a role hangs: join
    # returns as soon as each exits.
    deadline = time.monotonic() + grace_s
    for proc in procs.values():
        proc.join(timeout=max(0.1, deadline - time.monotonic()))
    for name, proc in procs.items():
        if proc.is_alive():
            log.warning("%s did not stop in time; terminating it", name)
            proc.terminate()
            proc.join(timeout=5)
        result.exit_codes[name] = proc.exitcode
