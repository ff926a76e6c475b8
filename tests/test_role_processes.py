"""Where a launcher's roles come from (runtime/run/role_processes.py): one forkserver forks each,
and a role forked after the launcher's environment or working directory changed still takes
the launcher's as they are then, as a spawned role did."""

import json
import os
from pathlib import Path

from zenpref.runtime.run.role_processes import RoleStart, name_process, role_context

VARIABLE = "ZENPREF_ROLE_START_TEST"


def report(start: RoleStart, out: str) -> None:
    """What a role process sees once started: the variable, its working directory, its name."""
    name_process("zp-report")
    start.apply()
    seen = [os.environ.get(VARIABLE), os.getcwd(), Path("/proc/self/comm").read_text().strip()]
    Path(out).write_text(json.dumps(seen))


def forked(out: Path) -> list:
    proc = role_context().Process(target=report, args=(RoleStart(), str(out)))
    proc.start()
    proc.join(timeout=120)
    assert proc.exitcode == 0
    return json.loads(out.read_text())


def test_a_role_forked_later_takes_the_launchers_environment_and_directory_then(tmp_path, monkeypatch):
    monkeypatch.delenv(VARIABLE, raising=False)
    first = forked(tmp_path / "first.json")  # the forkserver starts here, with the variable unset
    assert first[0] is None and first[2] == "zp-report"
    monkeypatch.setenv(VARIABLE, "set later")
    monkeypatch.chdir(tmp_path)
    assert forked(tmp_path / "second.json") == ["set later", str(tmp_path), "zp-report"]
