"""A whole serial run needs no Zenoh: with `zenoh` unimportable (a stand-in package that raises
ImportError, first on PYTHONPATH) `zenpref run --serial` finishes with every label, a slow
teacher's queries deferred and answered late on the simulated clock."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import SMALL_NETS
from tests.live_run import settings
from zenpref.common.measures.metrics import read_metrics

pytestmark = pytest.mark.slow
ZENPREF = str(Path(sys.executable).parent / "zenpref")


def test_a_serial_run_with_a_slow_teacher_finishes_without_zenoh(tmp_path):
    stand_in = tmp_path / "no-zenoh" / "zenoh"
    stand_in.mkdir(parents=True)
    (stand_in / "__init__.py").write_text('raise ImportError("zenoh is absent: a stand-in for the test")\n')
    env = os.environ | {"PYTHONPATH": str(stand_in.parent)}
    probe = subprocess.run([sys.executable, "-c", "import zenoh"], env=env, capture_output=True, text=True)
    assert probe.returncode != 0 and "stand-in" in probe.stderr  # the stand-in is what Python finds
    run_dir = tmp_path / "run"
    cmd = [
        ZENPREF, "run", "--preset", "smoke", "--serial", "--steps", "4000", "--run-dir", str(run_dir),
        "--set", "reward.max_feedback=60", "--set", "oracle.answer_delay_s=2",
        *settings(*SMALL_NETS),
    ]  # fmt: skip
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "done in" in out.stdout and "60 labels" in out.stdout, out.stdout[-2000:]
    records = read_metrics(run_dir / "metrics.jsonl")
    assert max(r.get("reward/deferred_queries", 0) for r in records) > 0  # answered late, not at once
    assert max(r.get("oracle/pending", 0) for r in records) > 0
    assert {r["role"] for r in records} == {"actor", "learner", "reward", "oracle"}
