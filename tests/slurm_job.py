"""deploy/slurm/zenpref.sbatch submitted for real on the local cluster (deploy/slurm/local-cluster.sh),
for the tests that run it: a job in a directory of its own, its steps, its state and its records."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from tests.live_run import labels_db
from zenpref.common.service.zenoh_config import free_port

ROOT = Path(__file__).resolve().parents[1]
SBATCH = ROOT / "deploy" / "slurm" / "zenpref.sbatch"
ZENPREF = str(Path(sys.executable).parent / "zenpref")
NODE = socket.gethostname().split(".")[0]  # the local cluster's node name, as `hostname -s`
ENDED = {"COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "NODE_FAIL", "OUT_OF_MEMORY", "PREEMPTED"}


class Batch:
    """One `sbatch --wait --overcommit --ntasks=N zenpref.sbatch CONFIG` run from `tmp_path`, with
    `args` (--time, --dependency, ...) for sbatch. A second Batch in the same `tmp_path` is the same
    run submitted again: same certificates, config and RUN_DIR. With `wait=False` no `--wait`: the
    job's state is asked of the controller every second instead (`sbatch --wait` polls ever more
    slowly and came back 20 s after a job had ended). `head` is the node the job's router runs on,
    which the certificates must name (the one node of the one-node cluster by default)."""

    def __init__(
        self,
        env: dict[str, str],
        tmp_path: Path,
        config: str,
        tasks: int,
        wait: bool = True,
        args: Sequence[str] = (),
        head: str = NODE,
    ) -> None:
        certs, self.run_dir = tmp_path / "certs", tmp_path / "run"
        if not certs.exists():
            # The script connects to the head node by name: its certificate must carry that name.
            made = subprocess.run(
                [ZENPREF, "certs", str(certs), "--actors", str(tasks - 4), "--host", head],
                capture_output=True,
            )
            assert made.returncode == 0, made.stderr
        config_file = tmp_path / "config.json"
        config_file.write_text(config)
        env = env | {"RUN_DIR": str(self.run_dir), "CERTS": str(certs), "ZENPREF": ZENPREF}
        env.setdefault("ZENPREF_PORT", str(free_port()))
        cmd = ["sbatch", "--parsable", *(["--wait"] if wait else []), "--overcommit", f"--ntasks={tasks}"]
        # A requeued job writes on after its first run's lines.
        cmd += [f"--output={tmp_path / 'job-%j.out'}", "--open-mode=append", *args]
        self.env = env
        self.proc = subprocess.Popen(
            [*cmd, str(SBATCH), str(config_file)], env=env, cwd=tmp_path, stdout=subprocess.PIPE, text=True
        )
        assert self.proc.stdout is not None
        self.job = self.proc.stdout.readline().strip()
        assert self.job.isdigit(), self.job
        self.output = tmp_path / f"job-{self.job}.out"

    def steps(self) -> dict[str, str]:
        """The job's running steps: name -> step id (JOB.STEP)."""
        listing = ["squeue", "-h", "-s", "-j", self.job, "-o", "%i %j"]
        out = subprocess.run(listing, env=self.env, capture_output=True, text=True).stdout
        return {name: step for step, name in (line.split() for line in out.splitlines() if line.strip())}

    def wait(self, timeout_s: float = 400) -> int:
        """The job's exit status."""
        if self.proc.wait(timeout=timeout_s) != 0 or "--wait" in self.proc.args:
            return self.proc.returncode
        return int(until(self.ended, timeout_s).split(":")[0])

    def fields(self) -> dict[str, str]:
        shown = subprocess.run(
            ["scontrol", "-o", "show", "job", self.job], env=self.env, capture_output=True, text=True
        )
        return dict(word.split("=", 1) for word in shown.stdout.split() if "=" in word)

    def run_s(self) -> int:
        """How long the job has run, in seconds (its RunTime, [D-]HH:MM:SS)."""
        days, _, clock = self.fields()["RunTime"].rpartition("-")
        h, m, s = (int(part) for part in clock.split(":"))
        return int(days or 0) * 86400 + h * 3600 + m * 60 + s

    def ended(self) -> str | None:
        """The job's ExitCode (`status:signal`) once it has ended, else None."""
        fields = self.fields()
        return fields["ExitCode"] if fields.get("JobState") in ENDED else None

    def log(self) -> str:
        return self.output.read_text() if self.output.exists() else ""

    def tail(self, lines: int = 40) -> str:
        return "\n".join(self.log().splitlines()[-lines:])


def records(run_dir: Path, role: str | None = None) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    every = map(json.loads, path.read_text().splitlines())
    return [rec for rec in every if role is None or rec.get("role") == role]


def learner_records(run_dir: Path) -> list[dict]:
    return records(run_dir, "learner")


def labels(run_dir: Path) -> set[tuple[str, float]]:
    """The answered queries in labels.sqlite: (query id, label)."""
    if not (run_dir / "labels.sqlite").exists():
        return set()
    return set(labels_db(run_dir, "SELECT query_id, label FROM labels WHERE label IS NOT NULL"))


def most_env_steps(run_dir: Path) -> dict[str, int]:
    """The most env steps each role counted: the run's count in its records, and for each actor
    its own (`actor/env_steps`)."""
    most: dict[str, int] = {}
    for rec in records(run_dir):
        most[rec["role"]] = max(most.get(rec["role"], 0), rec["env_steps"])
        if "actor/env_steps" in rec:
            own = f"{rec.get('instance', 'actor')} (its own)"
            most[own] = max(most.get(own, 0), rec["actor/env_steps"])
    return most


def until(what: Callable[[], object], timeout_s: float) -> object:
    deadline = time.monotonic() + timeout_s
    while not (got := what()):
        assert time.monotonic() < deadline, "timed out waiting"
        time.sleep(0.5)
    return got
