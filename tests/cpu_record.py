"""Where the suite's time goes: each test's wall seconds and CPU seconds to a JSON-lines file.

Opt-in, for finding what to shorten (issue 38: CI in 15 minutes):

    ZENPREF_TEST_CPU=cpu.jsonl .venv/bin/python -m pytest -p tests.cpu_record

CPU is this process's and its reaped children's (`RUSAGE_CHILDREN`): the roles a test launches,
Chromium, `zenpref` subprocesses; and the roles that a launch inside the test process forks from
its forkserver (runtime/run/role_processes.py), which are the forkserver's children: its own CPU
and its reaped children's, from /proc. SLURM jobs run under slurmd, not as children, and are not
counted. Unlike wall time, a test's CPU seconds barely move when the machine is loaded, so they
rank tests on a busy machine too. Setup (a shared run made by its first reader) counts to the
test that triggered it. Each xdist worker appends its own lines.
"""

from __future__ import annotations

import json
import os
import resource
import time
from collections.abc import Iterator

import pytest

from tests.busy_cpu import TICK, proc_stat

ENV = "ZENPREF_TEST_CPU"


def cpu_seconds() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime + forkserver_seconds()


def forkserver_seconds() -> float:
    """The CPU of this process's multiprocessing forkserver and of the children it has reaped:
    utime, stime, cutime and cstime of /proc/PID/stat (0 with no forkserver running)."""
    from multiprocessing import forkserver

    pid = getattr(forkserver._forkserver, "_forkserver_pid", None)
    stat = proc_stat(pid) if pid else None  # None too once it has exited
    return sum(int(f) for f in stat[1][11:15]) / TICK if stat else 0.0


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    path = os.environ.get(ENV)
    wall, cpu = time.monotonic(), cpu_seconds()
    yield
    if not path:
        return
    record = {
        "test": item.nodeid,
        "wall_s": round(time.monotonic() - wall, 2),
        "cpu_s": round(cpu_seconds() - cpu, 2),
        "worker": os.environ.get("PYTEST_XDIST_WORKER", "main"),
    }
    with open(path, "a") as out:
        out.write(json.dumps(record) + "\n")
