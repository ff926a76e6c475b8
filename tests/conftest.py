"""Whole runs that several tests read, made once a session: the tests that check different
things of the same kind of run share it instead of each starting its own."""

from dataclasses import dataclass
from pathlib import Path

import pytest

from zenpref.common.config import ExperimentConfig
from zenpref.common.presets import resolve
from zenpref.runtime.run.result import RunResult


@dataclass(frozen=True)
class SmokeRun:
    cfg: ExperimentConfig
    result: RunResult
    run_dir: Path


def smoke_config() -> ExperimentConfig:
    """The smoke preset's `ours` as it is, scripted teacher: the whole method on Pendulum."""
    return resolve("smoke", "ours", name="system-test")


@pytest.fixture(scope="session")
def smoke_serial_run(tmp_path_factory) -> SmokeRun:
    from zenpref.runtime.run.serial import run_serial

    cfg, run_dir = smoke_config(), tmp_path_factory.mktemp("smoke-serial") / "run"
    return SmokeRun(cfg, run_serial(cfg, run_dir), run_dir)


@pytest.fixture(scope="session")
def smoke_distributed_run(tmp_path_factory) -> SmokeRun:
    """The same config as one process a role, with two actors."""
    from zenpref.runtime.run.launcher import launch

    cfg, run_dir = smoke_config(), tmp_path_factory.mktemp("smoke-distributed") / "run"
    return SmokeRun(cfg, launch(cfg, run_dir, actors=2, timeout_s=400), run_dir)
