"""Malformed config files and CLI values: one clear line and exit code 2, never a traceback."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ZENPREF = str(Path(sys.executable).parent / "zenpref")


def zenpref(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([ZENPREF, *args], capture_output=True, text=True, timeout=60, cwd=cwd)


def bad_files(tmp: Path) -> dict[str, Path]:
    files = {
        "not json": "{ this is not json",
        "not a map": "[1, 2, 3]",
        "unknown key": json.dumps({"learner": {"no_such_field": 1}}),
        "wrong type": json.dumps({"seed": "twelve"}),
        "bad value": json.dumps({"reward": {"segment": -5}}),
    }
    out = {}
    for i, (what, text) in enumerate(files.items()):
        path = tmp / f"bad{i}.json"
        path.write_text(text)
        out[what] = path
    return out


@pytest.mark.parametrize(
    "args",
    [
        ["run", "--preset", "no-such-preset"],
        ["run", "--method", "no-such-method"],
        ["run", "--set", "learner.no_such_field=1"],
        ["run", "--set", "learner.replay_capacity=lots"],
        ["run", "--set", "nonsense"],
        ["run", "--steps", "-5"],
        ["run", "--resume", "no/such/dir"],
        ["actor", "--id", "bad id with spaces", "--config", "CONFIG"],
        ["sweep", "--preset", "smoke", "--methods", "ours,nope"],
        ["sweep", "--preset", "smoke", "--slurm-args", "--time 10"],  # sbatch options but no --slurm
        ["router", "--listen", "tcp/127.0.0.1:9", "--config", "CONFIG"],  # a watcher with nowhere to record
        # The labelling page: a person's oracle needs a MuJoCo task, and stays on loopback
        # unless told otherwise, with a token.
        ["run", "--oracle", "human"],  # the default preset is Gym's Pendulum: nothing to render
        ["run", "--oracle", "nobody"],
        ["run", "--serial", "--oracle", "human", "--set", "env.task=dmc:cartpole-swingup"],
        ["run", "--http", "0.0.0.0:8080"],
        ["run", "--http", "0.0.0.0:8080", "--http-public"],
        ["run", "--http", "0.0.0.0:8080", "--http-public", "--http-token", "short"],
        ["run", "--http", "no-port"],
        ["oracle", "--backend", "human", "--config", "SCRIPTED"],
        ["oracle", "--backend", "crowd", "--config", "SCRIPTED"],
        ["bench", "pack", "--precision", "fp16"],
        ["bench", "sac-stack", "--precisions", "fp32,fp16"],
    ],
)
def test_a_bad_cli_value_is_one_clear_error(args, tmp_path):
    scripted = tmp_path / "scripted.json"
    scripted.write_text(json.dumps({"env": {"task": "dmc:cartpole-swingup"}}))
    swap = {"CONFIG": str(bad_files(tmp_path)["unknown key"]), "SCRIPTED": str(scripted)}
    args = [swap.get(a, a) for a in args]
    result = zenpref(*args, cwd=tmp_path)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    assert result.stderr.strip(), "no message says what was wrong"


def test_every_kind_of_malformed_config_file_is_one_clear_error(tmp_path):
    for what, path in bad_files(tmp_path).items():
        for role in ("learner", "oracle", "reward"):
            result = zenpref(role, "--config", str(path), cwd=tmp_path)
            assert result.returncode == 2, (what, role, result.stdout, result.stderr)
            assert "Traceback" not in result.stderr, (what, role, result.stderr)
            assert str(path.name) in result.stderr or "config" in result.stderr.lower(), (what, result.stderr)


def test_a_run_directory_with_a_broken_config_cannot_be_resumed_and_says_why(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text('{"learner": {"sac": {"hidden": "wide"}}}')
    result = zenpref("run", "--resume", str(tmp_path / "run"), cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "config.json" in result.stderr
