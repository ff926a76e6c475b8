"""The whole system as separate processes on loopback Zenoh, on the smoke preset."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import SMALL_NETS
from zenpref.common.measures.baselines import random_policy_return
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.settings.presets import resolve
from zenpref.reward_service.label_store import LabelStore
from zenpref.runtime.run.launcher import launch

pytestmark = [pytest.mark.slow, pytest.mark.processes]
ZENPREF = str(Path(sys.executable).parent / "zenpref")


def test_distributed_run_learns_with_every_role_and_actor_taking_part(smoke_distributed_run):
    run = smoke_distributed_run
    cfg, result, run_dir = run.cfg, run.result, run.run_dir
    assert result.finished, result.exit_codes
    assert all(code == 0 for code in result.exit_codes.values()), result.exit_codes

    records = read_metrics(run_dir / "metrics.jsonl")
    roles = {r["role"] for r in records}
    assert {"learner", "reward", "oracle", "actor"} <= roles
    reward = [r for r in records if r["role"] == "reward" and r.get("reward/accuracy") is not None]
    assert len(reward) >= 2 and reward[-1]["reward_version"] >= 2  # >= 2 feedback rounds
    learner = [r for r in records if r["role"] == "learner"]
    assert learner[-1]["policy_version"] >= 2 and learner[-1]["learner/done"]
    # Trajectories from every actor reached the learner.
    assert learner[-1]["learner/steps_from/actor-0"] > 0 and learner[-1]["learner/steps_from/actor-1"] > 0
    assert learner[-1]["env_steps"] >= cfg.schedule.total_env_steps
    # Every record names its versions and counters; one eval per schedule point.
    for rec in records:
        assert {"time", "role", "env_steps", "labels"} <= set(rec)
    evals = sorted(r["env_steps"] for r in records if r.get("eval/true_return") is not None)
    every = cfg.schedule.eval_every
    assert evals == list(range(every, cfg.schedule.total_env_steps + 1, every))

    store = LabelStore(run_dir / "labels.sqlite")
    assert store.count() == (cfg.reward.max_feedback, 0)
    store.close()
    # Comparable learning: the same bar as serial mode's learning test.
    baseline = random_policy_return(cfg.env.task, episodes=20, seed=99)
    assert result.evals[-1]["eval/true_return"] > baseline + 500


def test_an_actor_killed_mid_run_is_noticed_restarted_and_the_run_finishes(tmp_path):
    cfg = resolve("smoke", "pebble", ["schedule.total_env_steps=4000", *SMALL_NETS], name="kill-test")
    killed, status = {}, {}

    def kill_actor_1(result, procs):
        if not status and result.env_steps >= 500:
            # `zenpref status` from outside, against the live run, while both actors are up.
            cmd = [
                ZENPREF,
                "status",
                "--connect",
                result.endpoint,
                "--run",
                "kill-test",
                "--seconds",
                "2",
            ]
            status["proc"] = subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
            )
        status_done = status and status["proc"].poll() is not None
        if not killed and status_done and result.env_steps >= 1500 and procs["actor-1"].is_alive():
            os.kill(procs["actor-1"].pid, signal.SIGKILL)
            killed["at"] = result.env_steps

    result = launch(cfg, tmp_path / "run", actors=2, timeout_s=300, on_tick=kill_actor_1)
    out, _ = status["proc"].communicate(timeout=60)
    assert status["proc"].returncode == 0, out
    for instance in ("learner", "reward", "oracle", "actor-0", "actor-1"):
        assert instance in out
    assert killed, "the run ended before actor-1 could be killed"
    assert "actor-1" in result.left and result.joined.count("actor-1") == 2  # left, came back
    assert result.restarts == {"actor-1": 1}
    assert result.finished and result.env_steps >= cfg.schedule.total_env_steps
    assert all(code == 0 for code in result.exit_codes.values()), result.exit_codes


@pytest.mark.short_run
@pytest.mark.parametrize("method", ["rune", "qpa", "rime"])
def test_the_field_methods_finish_as_distributed_runs(tmp_path, method):
    cfg = resolve("smoke", method, ["schedule.total_env_steps=3000", *SMALL_NETS], name=f"{method}-test")
    result = launch(cfg, tmp_path / "run", timeout_s=300)
    assert result.finished and result.env_steps >= 3000, result.exit_codes
    assert all(code == 0 for code in result.exit_codes.values()), result.exit_codes
    records = read_metrics(tmp_path / "run" / "metrics.jsonl")
    rounds = [r for r in records if r["role"] == "reward" and r.get("reward/accuracy") is not None]
    assert [r["reward_version"] for r in rounds] == [1, 2]  # rounds at env steps 1000 and 2000
    if method == "rime":  # every pre-training update came before the first round: 5 x (500 - 1)
        assert rounds[0]["reward/warm_start_updates"] == 2495 and rounds[0]["reward/rime_trusted"] > 0
    store = LabelStore(tmp_path / "run" / "labels.sqlite")
    assert store.count() == (40, 0)
    store.close()
    assert [r["env_steps"] for r in records if r.get("eval/true_return") is not None] == [2000]  # eval_every
