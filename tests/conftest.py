"""Whole runs that several tests read, made once a session: the tests that check different
things of the same kind of run share it instead of each starting its own.

The suite runs in two xdist workers (`-n 2 --dist loadgroup --no-loadscope-reorder`,
pyproject.toml), which take the tests in the order this file leaves them, longest first, so that
neither waits at the end on a long run the other could have shared. The multi-process runs are
spread over both workers: one after another on one worker (as they were) left the other idle
once it had finished every unit test, and each long run leaves part of its cores idle anyway
(waits, a person's pace, polling); their timeouts are minutes, not seconds.

Only tests that share a fixture wider than a test are held on one worker, so that it is made once:
those reading the shared runs below, those reading the SLURM cluster, and each module's tests that
read a module fixture.
"""

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from zenpref.common.settings.config import ExperimentConfig
from zenpref.common.settings.presets import resolve
from zenpref.runtime.run.result import RunResult

SHARED_RUNS = {"smoke_serial_run", "smoke_distributed_run"}
# Each session fixture of this folder, by the group of the tests that read it: one worker makes it
# once. slurm_cluster's worker would stop the cluster at its end under the other's jobs.
SESSION_GROUPS = {"smoke_serial_run": "shared-runs", "smoke_distributed_run": "shared-runs",
                  "slurm_cluster": "slurm-cluster"}  # fmt: skip


def shared_group(item: pytest.Item) -> str | None:
    """The xdist group of tests that must share one worker: the readers of a session fixture of
    this folder, or of one of their module's; None for a test that may go anywhere."""
    names = set(getattr(item, "fixturenames", ()))
    definitions = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    ours = {name: defs[-1].scope for name, defs in definitions.items()
            if name in names and defs and defs[-1].func.__module__.split(".")[0] == "tests"}  # fmt: skip
    for name, scope in sorted(ours.items()):
        if scope == "session":
            if name not in SESSION_GROUPS:
                raise pytest.UsageError(f"session fixture {name!r} has no entry in SESSION_GROUPS")
            return SESSION_GROUPS[name]
    if "module" in ours.values():
        return f"module:{item.module.__name__}"
    return None


def cost_rank(item: pytest.Item) -> int:
    """0 for a test that starts a long multi-process run, 1 for a short one, 2 for the rest."""
    if item.get_closest_marker("processes") or SHARED_RUNS & set(getattr(item, "fixturenames", ())):
        return 1 if item.get_closest_marker("short_run") else 0
    return 2


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # The shared runs first (the longest unit of work), then the other long runs, the short ones,
    # and the rest. A group ranks as its most costly test; within a rank the files' order holds,
    # so a module's readers of its fixture stay together (made once without xdist too).
    groups = {item.nodeid: shared_group(item) for item in items}
    group_rank: dict[str, int] = {"shared-runs": -1}
    for item in items:
        if group := groups[item.nodeid]:
            item.add_marker(pytest.mark.xdist_group(group))
            group_rank[group] = min(group_rank.get(group, 2), cost_rank(item))
    items.sort(key=lambda item: group_rank[g] if (g := groups[item.nodeid]) else cost_rank(item))


@dataclass(frozen=True)
class SmokeRun:
    cfg: ExperimentConfig
    result: RunResult
    run_dir: Path


def smoke_config() -> ExperimentConfig:
    """The smoke preset's `ours` as it is, scripted teacher: the whole method on Pendulum."""
    return resolve("smoke", "ours", name="system-test")


def made_in_its_group(request: pytest.FixtureRequest) -> None:
    """A shared run made for a test outside its xdist group (one that asked for it with
    `request.getfixturevalue`, which the grouping cannot see) would be made again on the other
    worker, minutes of both cores: refuse that, and say how to ask."""
    item = getattr(request, "_pyfuncitem", None)
    if item is not None and shared_group(item) != SESSION_GROUPS[request.fixturename]:
        raise pytest.UsageError(
            f"{item.nodeid} reads {request.fixturename} without naming it as an argument: name it, "
            "so that the test joins the worker that makes the run once"
        )


@pytest.fixture(scope="session")
def smoke_serial_run(tmp_path_factory, request) -> SmokeRun:
    from zenpref.runtime.run.serial import run_serial

    made_in_its_group(request)

    cfg, run_dir = smoke_config(), tmp_path_factory.mktemp("smoke-serial") / "run"
    return SmokeRun(cfg, run_serial(cfg, run_dir), run_dir)


@pytest.fixture(scope="session")
def smoke_distributed_run(tmp_path_factory, request) -> SmokeRun:
    """The same config as one process a role, with two actors."""
    from zenpref.runtime.run.launcher import launch

    made_in_its_group(request)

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
