"""`zenpref run --wandb`: every metrics record also in a wandb run, here always offline.

The runs are real and short (smoke preset on Pendulum, 800 env steps: one feedback round at 400,
one evaluation at 800); wandb never leaves the test's directory (WANDB_DIR, its config, cache and
data folders under tmp) and never the machine (offline mode). The logged rows are read back from
the run's .wandb file with wandb's own reader and compared with metrics.jsonl.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tests.helpers import SHORT_RUN
from tests.live_run import settings
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.settings.presets import resolve
from zenpref.runtime.cli.app import app
from zenpref.runtime.run.launcher import launch
from zenpref.runtime.run.wandb_sink import ID_FILE, WandbSettings, row

ZENPREF = str(Path(sys.executable).parent / "zenpref")
SHORT = SHORT_RUN


def wandb_env(tmp_path: Path) -> dict[str, str]:
    """wandb's folders under tmp_path; offline whatever else is set."""
    folders = {name: str(tmp_path / "wandb-home" / name) for name in ("config", "cache", "data")}
    return {
        "WANDB_MODE": "offline",
        "WANDB_CONFIG_DIR": folders["config"],
        "WANDB_CACHE_DIR": folders["cache"],
        "WANDB_DATA_DIR": folders["data"],
        "WANDB_DIR": str(tmp_path / "wandb-dir"),
    }


def read_offline_run(wandb_dir: Path) -> tuple[dict, list[dict]]:
    """The run record (id, project, name, config) and the history rows of the one offline run in
    `wandb_dir`, from its .wandb file (wandb's own log reader and protobuf records)."""
    from wandb.proto import wandb_internal_pb2
    from wandb.sdk.internal.datastore import DataStore

    files = list(wandb_dir.glob("offline-run-*/run-*.wandb"))
    assert len(files) == 1, files
    store = DataStore()
    store.open_for_scan(str(files[0]))
    run: dict = {}
    history: list[dict] = []
    while (data := store.scan_data()) is not None:
        record = wandb_internal_pb2.Record()
        record.ParseFromString(data)
        kind = record.WhichOneof("record_type")
        if kind == "run":
            config = {item.key: json.loads(item.value_json) for item in record.run.config.update}
            run = {
                "id": record.run.run_id,
                "project": record.run.project,
                "name": record.run.display_name,
                "config": config,
            }
        elif kind == "history":
            items = record.history.item
            values = {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in items}
            history.append({k: v for k, v in values.items() if not k.startswith("_")})  # less wandb's own
    return run, history


def assert_rows_are_the_records(history: list[dict], run_dir: Path) -> list[dict]:
    records = read_metrics(run_dir / "metrics.jsonl")
    assert len(records) >= 2
    assert history == [row(rec) for rec in records]  # every record, in order, every number
    return records


def test_a_serial_run_logs_every_record_to_an_offline_wandb_run_in_its_directory(tmp_path):
    run_dir = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")} | wandb_env(tmp_path)
    # Neither WANDB_DIR (the files go to the run directory) nor WANDB_MODE (disabled here: only
    # --wandb-mode offline makes a run, so the option is what is tested).
    env.pop("WANDB_DIR")
    env["WANDB_MODE"] = "disabled"
    command = [ZENPREF, "run", "--preset", "smoke", "--serial", "--run-dir", str(run_dir)]
    command += settings(*SHORT)
    command += ["--wandb", "--wandb-mode", "offline", "--wandb-project", "zp-test"]
    proc = subprocess.run(command, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "wandb: offline run in" in proc.stdout and "wandb sync" in proc.stdout

    run, history = read_offline_run(run_dir / "wandb")
    assert run["project"] == "zp-test" and run["name"] == "run"
    assert run["config"]["name"] == "smoke-ours" and run["config"]["schedule"]["total_env_steps"] == 800
    assert (run_dir / ID_FILE).read_text().strip() == run["id"]
    records = assert_rows_are_the_records(history, run_dir)
    assert {r["role"] for r in records} == {"learner", "reward", "oracle", "actor"}  # as distributed
    evals = [h for h in history if "eval/true_return" in h]
    assert evals[-1]["env_steps"] == 800
    assert any(h.get("reward/version") == 1 and h["labels"] == 20 for h in history)  # the round at 400


@pytest.mark.processes
@pytest.mark.short_run
def test_a_distributed_run_logs_every_record_the_launcher_records(tmp_path, monkeypatch):
    for name, value in wandb_env(tmp_path).items():
        monkeypatch.setenv(name, value)  # offline from WANDB_MODE: WandbSettings.mode is None
    cfg = resolve("smoke", "ours", SHORT, name="wandb-test")
    result = launch(cfg, tmp_path / "run", timeout_s=180, wandb_settings=WandbSettings(project="zp-dist"))
    assert result.finished, result.exit_codes

    run, history = read_offline_run(tmp_path / "wandb-dir" / "wandb")
    assert run["project"] == "zp-dist" and run["config"]["name"] == "wandb-test"
    assert not (tmp_path / "run" / "wandb").exists()  # WANDB_DIR said where
    records = assert_rows_are_the_records(history, tmp_path / "run")
    assert {"learner", "reward", "oracle", "actor"} <= {r["role"] for r in records}
    evals = [h for h in history if "eval/true_return" in h]
    assert evals and evals[-1]["env_steps"] == 800 == result.evals[-1]["env_steps"]
    assert evals[-1]["eval/true_return"] == result.final_return
    assert max(h["env_steps"] for h in history) >= 800
    assert any(h.get("reward/version") == 1 for h in history)  # the feedback round at 400


def test_without_the_flag_nothing_imports_wandb():
    code = (
        "import sys, zenpref.runtime.cli.app, zenpref.runtime.run.launcher, zenpref.runtime.run.serial, "
        "zenpref.runtime.run.recorder; assert 'wandb' not in sys.modules, 'wandb imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_a_record_becomes_its_numbers():
    rec = {"time": 1.0, "role": "actor", "instance": "actor-0", "env_steps": 5, "eval/true_return": -3.5}
    rec |= {"learner/done": True, "reward/accuracy": None, "note": "text"}
    assert row(rec) == {"env_steps": 5, "eval/true_return": -3.5, "learner/done": 1}


@pytest.mark.parametrize("mode", ["sometimes", "dryrun"])
def test_an_unknown_mode_is_refused_before_the_run_starts(tmp_path, mode):
    result = CliRunner().invoke(app, ["run", "--wandb-mode", mode, "--run-dir", str(tmp_path / "r")])
    assert result.exit_code == 2 and "--wandb-mode" in result.output
    assert not (tmp_path / "r").exists()
