"""The whole machine's busy CPU-seconds while a command runs, and the top process names by CPU:

    CI=true python3 tests/busy_cpu.py bash .ci/run     # or any command

Busy time comes from /proc/stat (every process, kernel threads too), so it counts what rusage
cannot: role processes forked from a forkserver that nothing in the test tree reaps, and SLURM
jobs run under slurmd. It is a measure for an otherwise idle machine (docs/performance.md, The
test suite's time). The per-name figures are each process's CPU time over the command, as last seen
by a poll every 0.5 s, so a process that lived less than that may be missed.
"""

from __future__ import annotations

import collections
import os
import subprocess
import sys
import time
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")


def busy_seconds() -> float:
    fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:9]]
    return (sum(fields) - fields[3] - fields[4]) / TICK  # less idle and iowait


def proc_stat(pid: int | str) -> tuple[str, list[str]] | None:
    """A process's name and the fields of /proc/PID/stat after it (the 3rd field on: fields[11]
    is utime, [12] stime, [13] cutime, [14] cstime, in clock ticks); None once it has ended."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat[stat.index("(") + 1 : stat.rindex(")")], stat[stat.rindex(")") + 2 :].split()


def processes() -> dict[str, tuple[str, float]]:
    """pid -> (name, user + system CPU-seconds) of every process now alive."""
    seen = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        if (stat := proc_stat(pid)) is not None:
            name, fields = stat
            seen[pid] = (name, (int(fields[11]) + int(fields[12])) / TICK)
    return seen


def main(argv: list[str]) -> int:
    before, started = busy_seconds(), time.monotonic()
    already = {pid: cpu for pid, (_name, cpu) in processes().items()}  # counted from now on
    proc = subprocess.Popen(argv)
    last: dict[str, tuple[str, float]] = {}
    while proc.poll() is None:
        last.update(processes())
        time.sleep(0.5)
    by_name: collections.Counter[str] = collections.Counter()
    for pid, (name, cpu) in last.items():
        by_name[name] += cpu - already.get(pid, 0.0)
    wall = time.monotonic() - started
    print(f"busy {busy_seconds() - before:.1f} CPU-s, wall {wall:.1f} s, rc {proc.returncode}")
    for name, cpu in by_name.most_common(12):
        print(f"{cpu:9.1f}  {name}")
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
