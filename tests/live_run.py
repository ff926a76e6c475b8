"""A whole `zenpref run` as a subprocess for system tests: start it, wait on it, stop it."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from zenpref.common.measures.metrics import read_metrics

ZENPREF = str(Path(sys.executable).parent / "zenpref")

# A live labelling run trains SAC while a person labels, but its tests check the labelling: the
# page, the votes, the reward versions. A fifth of the updates and one-episode evaluations leave
# the two cores to the clips, the page and the reward training they wait on (the browser test,
# idle: 137 CPU-s and 79 s with the preset's, 110 CPU-s and 62 s with these).
LABELLING_RUN = ("learner.updates_per_step=0.2", "schedule.eval_episodes=1")


def settings(*overrides: str) -> list[str]:
    """`--set` arguments of `zenpref run` for `section.field=value` overrides."""
    return [arg for override in overrides for arg in ("--set", override)]


def labelling_run_settings(keep_env: str) -> list[str]:
    """LABELLING_RUN's settings, with small clips of every 4th frame unless the environment names
    `keep_env` (a screenshot kept for the docs, which wants full-size clips of every 2nd frame):
    the people here judge by the test's answers, not by the pictures, and rendering competes with
    the run for the cores."""
    if os.environ.get(keep_env):
        return settings(*LABELLING_RUN, "oracle.clip_stride=2")
    return settings(*LABELLING_RUN, "oracle.clip_stride=4", "oracle.clip_width=160", "oracle.clip_height=120")


def wait_for(predicate, timeout: float, what: str, step: float = 0.5):
    """The first truthy value of `predicate()` within `timeout` seconds, else an AssertionError."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


def http_json(url: str, data: dict | None = None, headers: dict | None = None) -> dict | None:
    """GET (or POST `data` as JSON to) a URL on the labelling page; None if it does not answer."""
    body = None if data is None else json.dumps(data).encode()
    if data is not None:
        headers = {"Content-Type": "application/json", "X-Zenpref": "1"} | (headers or {})
    request = urllib.request.Request(url, data=body, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=60) as response:
            return json.loads(response.read())
    except OSError:
        return None


def trained_record(run_dir: Path, labels: int) -> dict | None:
    """The reward service's latest record of a version trained on at least `labels` labels."""
    records = read_metrics(run_dir / "metrics.jsonl") if (run_dir / "metrics.jsonl").exists() else []
    trained = [
        r for r in records
        if r["role"] == "reward" and r.get("reward/accuracy") is not None and r["labels"] >= labels
    ]  # fmt: skip
    return trained[-1] if trained else None


def labels_db(run_dir: Path, sql: str, args: tuple = ()) -> list:
    """Rows of `sql` on the run's labels.sqlite, opened read-only (the reward service writes it)."""
    with sqlite3.connect(f"file:{run_dir / 'labels.sqlite'}?mode=ro", uri=True) as db:
        return db.execute(sql, args).fetchall()


def progress(port: int) -> dict | None:
    return http_json(f"http://127.0.0.1:{port}/api/progress")


def _as_a_background_job() -> None:
    """SIGINT ignored, as a shell script's `zenpref run ... &` starts: `stop` must work all the same."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class LiveRun:
    """`zenpref run ARGS` in its own process group, its output in `log_path`."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [ZENPREF, "run", *args], stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True,
            preexec_fn=_as_a_background_job,
        )  # fmt: skip

    def stop(self, timeout: float = 60) -> int:
        """Ctrl-C (the launcher stops its roles), SIGKILL of the group if that takes too long."""
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def kill_group(self) -> None:
        """SIGKILL every process of the run at once (a machine losing power)."""
        with contextlib.suppress(ProcessLookupError):  # the run had ended, every process of it gone
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        self._log.close()

    def tail(self, chars: int = 3000) -> str:
        return self.log_path.read_text()[-chars:]
