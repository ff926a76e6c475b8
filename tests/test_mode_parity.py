"""A serial run and a distributed one write the same records, role by role: every key a
distributed role files, its serial run files too, so that the tools that read metrics (plots,
reports, study pages, wandb) need not know which mode wrote them.

Exempt are what only a transport or a wall clock makes: the wire's counters, the process's
memory, the instance name, sequence gaps, chunks sent, per-actor step counts, and rates and
ages measured in wall time."""

import fnmatch

import pytest

from zenpref.common.metrics import read_metrics
from zenpref.common.presets import resolve
from zenpref.runtime.run.launcher import launch
from zenpref.runtime.run.serial import run_serial

pytestmark = pytest.mark.slow

SETS = ["schedule.total_env_steps=1500", "schedule.eval_every=750", "reward.max_feedback=12"]
TRANSPORT_ONLY = (
    "wire/*", "proc/*", "instance", "*/seq_gaps", "actor/chunks_sent", "learner/steps_from/*",
    "learner/actors", "*_per_s", "*/policy_age_s", "actor/waiting_s", "*/checkpoint_s",
)  # fmt: skip


def keys_by_role(run_dir) -> dict[str, set[str]]:
    keys: dict[str, set[str]] = {}
    for rec in read_metrics(run_dir / "metrics.jsonl"):
        keys.setdefault(rec["role"], set()).update(
            k for k in rec if not any(fnmatch.fnmatch(k, pattern) for pattern in TRANSPORT_ONLY)
        )
    return keys


def test_serial_and_distributed_runs_write_the_same_records_per_role(tmp_path):
    cfg = resolve("smoke", "ours", SETS, name="parity-test")
    distributed = launch(cfg, tmp_path / "distributed", timeout_s=300)
    serial = run_serial(cfg, tmp_path / "serial")
    assert distributed.finished and serial.finished
    want, got = keys_by_role(tmp_path / "distributed"), keys_by_role(tmp_path / "serial")
    assert set(want) == {"actor", "learner", "reward", "oracle"} == set(got)
    for role, keys in want.items():
        assert keys <= got[role], f"{role}: the serial run lacks {sorted(keys - got[role])}"
    # And the same run: every label, every evaluation.
    assert serial.labels == distributed.labels == 12
    marks = [[e["env_steps"] for e in run.evals] for run in (serial, distributed)]
    assert marks == [[750, 1500], [750, 1500]]
