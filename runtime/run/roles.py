"""Entry point of a role process: configure logging, rebuild the config, run the role."""

from __future__ import annotations

import faulthandler
import logging
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from zenpref.common.bus_settings import BusSettings
from zenpref.common.config import ExperimentConfig
from zenpref.runtime.run.topology import RoleSpec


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


def _learner(spec: RoleSpec, cfg: ExperimentConfig, settings: BusSettings, run_dir: str | None) -> None:
    from zenpref.learner.service import run_learner

    run_learner(cfg, settings, threads=spec.threads, run_dir=run_dir)


def _reward(spec: RoleSpec, cfg: ExperimentConfig, settings: BusSettings, run_dir: str | None) -> None:
    from zenpref.reward_service.service import run_reward

    run_reward(cfg, settings, threads=spec.threads, run_dir=run_dir or ".")


def _oracle(spec: RoleSpec, cfg: ExperimentConfig, settings: BusSettings, run_dir: str | None) -> None:
    from zenpref.oracle.service import run_oracle

    run_oracle(cfg, settings, run_dir=run_dir, web=spec.http)


def _actor(spec: RoleSpec, cfg: ExperimentConfig, settings: BusSettings, run_dir: str | None) -> None:
    from zenpref.actors.service import run_actor

    run_actor(cfg, settings, spec.instance, evaluator=spec.evaluator, threads=spec.threads, run_dir=run_dir)


# Each role's entry point; its module is imported only in the process that runs that role.
ROLE_MAINS: dict[str, Callable[[RoleSpec, ExperimentConfig, BusSettings, str | None], None]] = {
    "learner": _learner,
    "reward": _reward,
    "oracle": _oracle,
    "actor": _actor,
}


def run_role(spec: RoleSpec, cfg: ExperimentConfig, settings: BusSettings, run_dir: str | None) -> None:
    main = ROLE_MAINS.get(spec.role)
    if main is None:
        raise ValueError(f"unknown role {spec.role!r}; roles: {', '.join(ROLE_MAINS)}")
    main(spec, cfg, settings, run_dir)


def role_process_main(spec: RoleSpec, config_json: str, settings: BusSettings, run_dir: str) -> None:
    """What a spawned role process runs (multiprocessing, `spawn` start method)."""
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
