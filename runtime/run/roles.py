"""The roles of a run: the one table from a role to its shell, and the one way a process serves
a role (its bus opened, the shell served until the run stops, closed however it ends)."""

from __future__ import annotations

import faulthandler
import logging
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from zenpref.common.service.bus_settings import BusSettings
from zenpref.common.settings.config import ExperimentConfig
from zenpref.runtime.run.role_processes import RoleStart, name_process
from zenpref.runtime.run.topology import ROLES, RoleSpec

if TYPE_CHECKING:  # the CLI imports this module: torch and the shells only where a role runs
    from zenpref.common.models.compute import Compute
    from zenpref.common.service.shell import RoleShell
    from zenpref.common.service.transport import Transport


def setup_logging(log_file: Path | None, level: int = logging.INFO) -> None:
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if log_file is not None:
        log_file.parent.mkdir(parents=True, exist_ok=True)
        handlers = [logging.FileHandler(log_file)]
    logging.basicConfig(
        level=level,
        handlers=handlers,
        force=True,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )


def open_role(
    cfg: ExperimentConfig,
    spec: RoleSpec,
    bus: Transport,
    run_dir: str | Path | None,
    compute: Compute | None = None,
) -> RoleShell:
    """One role instance of the topology as a shell on `bus`, for a role's process and serial mode
    alike. Each role's module is imported only here, where that role runs; `compute`: where the
    learner's heavy steps run (a pack's seat, or alone)."""
    if spec.role == "actor":
        from zenpref.actors.service import open_actor

        return open_actor(cfg, bus, spec.instance, spec.evaluator, run_dir)
    if spec.role == "learner":
        from zenpref.learner.service import open_learner

        return open_learner(cfg, bus, run_dir, compute)
    if spec.role == "reward":
        from zenpref.reward_service.service import open_reward

        return open_reward(cfg, bus, run_dir or ".")  # labels.sqlite: here without a run directory
    if spec.role == "oracle":
        from zenpref.oracle.service import open_oracle

        return open_oracle(cfg, bus, run_dir, spec.http)
    raise ValueError(f"unknown role {spec.role!r}; roles: {', '.join(ROLES)}")


def run_role(spec: RoleSpec, cfg: ExperimentConfig, settings: BusSettings, run_dir: str | None) -> None:
    """Serve one role on a Zenoh bus until the run stops or the role ends itself, then close it:
    what a role's process runs (started by the launcher, or `zenpref learner|reward|oracle|actor`)."""
    import torch

    from zenpref.common.service.bus import Bus  # Zenoh: only in a process that serves on it

    if spec.role not in ROLES:
        raise ValueError(f"unknown role {spec.role!r}; roles: {', '.join(ROLES)}")
    if spec.role == "oracle" and cfg.oracle.backend == "human":
        from zenpref.common.environments.render import choose_gl_backend

        choose_gl_backend()  # the labelling page's clips: before anything imports MuJoCo
    torch.set_num_threads(spec.threads)
    with Bus(settings, cfg.name, spec.role, spec.instance) as bus:
        shell = open_role(cfg, spec, bus, run_dir)
        try:
            ended = shell.serve()
            logging.getLogger(f"zenpref.{spec.role}").info(
                "%s stopping: %s", spec.instance, bus.stop_reason or ended
            )
        finally:
            shell.close()


def role_process_main(
    spec: RoleSpec, config_json: str, settings: BusSettings, run_dir: str, start: RoleStart | None = None
) -> None:
    """What a launcher's role process runs (forked by its forkserver, runtime/run/role_processes.py),
    in the launcher's environment and working directory (`start`)."""
    name_process(f"zp-{spec.instance}")
    if start is not None:
        start.apply()
    log_file = Path(run_dir) / "logs" / f"{spec.instance}.log"
    setup_logging(log_file)
    # A role that has to be terminated leaves its threads' stacks in its log: why it hung.
    faulthandler.register(signal.SIGTERM, file=open(log_file, "a"), all_threads=True, chain=True)  # noqa: SIM115
    cfg = ExperimentConfig.from_json(config_json)
    try:
        run_role(spec, cfg, settings, run_dir)
    except Exception:
        logging.getLogger("zenpref").exception("%s failed", spec.instance)
        raise
