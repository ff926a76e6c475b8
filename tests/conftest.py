"""Whole runs that several tests read, made once a session: the tests that check different
things of the same kind of run share it instead of each starting its own.

The suite runs in two xdist workers (`-n 2 --dist loadgroup`, pyproject.toml). The tests that
start role processes (marker `processes`) and those that read the shared runs go to one worker,
one after another, so that two long multi-process runs never contend for the two cores and each
shared run is made once; the other worker takes the unit tests meanwhile. Those whose runs are
short (marker `short_run` beside `processes`: a few thousand steps, a SLURM job, a bench) form a
group of their own, so they may run beside a long one: the long ones leave about a quarter of
the two cores idle (waits, a person's pace, polling), and their timeouts are minutes.
"""

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from zenpref.common.config import ExperimentConfig
from zenpref.common.presets import resolve
from zenpref.runtime.run.result import RunResult

PROCESSES_GROUP = "processes"
SHORT_RUNS_GROUP = "short-runs"
SHARED_RUNS = {"smoke_serial_run", "smoke_distributed_run"}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        shared = SHARED_RUNS & set(getattr(item, "fixturenames", ()))
        if item.get_closest_marker("processes") and item.get_closest_marker("short_run") and not shared:
            item.add_marker(pytest.mark.xdist_group(SHORT_RUNS_GROUP))
        elif item.get_closest_marker("processes") or shared:
            item.add_marker(pytest.mark.xdist_group(PROCESSES_GROUP))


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


LOCAL_CLUSTER = Path(__file__).resolve().parents[1] / "deploy" / "slurm" / "local-cluster.sh"


@pytest.fixture(scope="session")
def slurm_cluster() -> Iterator[dict[str, str]]:
    """A one-node SLURM cluster on this machine (deploy/slurm/local-cluster.sh, which installs its
    Debian packages when they are missing), started once a session; the environment its clients
    need. One already running (the script is idempotent) is used and left running."""
    import os
    import shutil
    import subprocess

    if shutil.which("sbatch") is None and shutil.which("apt-get") is None:
        pytest.skip("no SLURM and no apt-get to install it (slurmctld, slurmd, slurm-client, munge)")
    directory = Path(os.environ.get("ZENPREF_SLURM_DIR", "/tmp/zenpref-slurm"))
    pid = directory / "slurmctld.pid"
    running = pid.exists() and Path(f"/proc/{pid.read_text().strip()}").exists()
    started = subprocess.run([str(LOCAL_CLUSTER), "start", str(directory)], capture_output=True, text=True)
    assert started.returncode == 0, started.stdout + started.stderr
    yield os.environ | {"SLURM_CONF": str(directory / "slurm.conf")}
    if not running:
        subprocess.run([str(LOCAL_CLUSTER), "stop", str(directory)], check=True)
