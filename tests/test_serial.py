"""Serial mode: the role shells over the in-memory bus, deterministic for a seed, and it learns
on the smoke preset."""

import json

import pytest

from tests.helpers import SMALL_NETS
from zenpref.common.measures.baselines import random_policy_return
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.settings.presets import resolve
from zenpref.runtime.run.serial import run_serial


def test_same_seed_gives_the_same_run(tmp_path):
    cfg = resolve("smoke", "ours", ["schedule.total_env_steps=2200", "schedule.eval_every=1100", *SMALL_NETS])
    a = run_serial(cfg, tmp_path / "a")
    b = run_serial(cfg, tmp_path / "b")
    assert [e["eval/true_return"] for e in a.evals] == [e["eval/true_return"] for e in b.evals]
    assert a.labels == b.labels > 0 and a.reward_version == b.reward_version >= 2

    def timeless(run_dir):
        # What the wall clock or the process measures: when a record was made, peak memory and
        # how long a checkpoint write took. Everything else is a function of the seed.
        def kept(key: str) -> bool:
            return key != "time" and not key.startswith("proc/") and not key.endswith("/checkpoint_s")

        return [{k: v for k, v in r.items() if kept(k)} for r in read_metrics(run_dir / "metrics.jsonl")]

    assert timeless(a.run_dir) == timeless(b.run_dir)


def test_policies_go_out_by_the_learners_own_rule_on_the_simulated_clock(tmp_path):
    """No count rule of its own: with the time bound the learner's driver publishes less often
    than once an update, without it once an update, as a distributed learner does."""
    sets = ["schedule.total_env_steps=1200", "schedule.eval_every=1200"]
    paced = run_serial(resolve("smoke", "sac-gt", sets), tmp_path / "paced")
    every = run_serial(resolve("smoke", "sac-gt", [*sets, "learner.publish_every_s=0"]), tmp_path / "every")
    assert every.policy_version >= every.updates > 0  # (and the policy before any update)
    assert 0 < paced.policy_version < paced.updates // 5


def test_refuses_to_write_into_a_used_run_directory(tmp_path):
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "metrics.jsonl").write_text("{}\n")
    with pytest.raises(FileExistsError):
        run_serial(resolve("smoke", "ours"), tmp_path / "used")


@pytest.mark.slow
def test_smoke_preset_learns_from_scripted_preferences(smoke_serial_run):
    """`ours` with the oracle teacher on Pendulum ends well above a random policy.

    Pendulum returns lie in about [-1600, 0]; a uniform random policy scores about -1200.
    A policy that swings up and balances scores above -400. The margin asked for, 500 above
    random, is far outside seed-to-seed noise of a random policy (+-100 over 5 episodes) and
    well inside what the run reaches (about -160 in 12k steps, measured on this preset).
    """
    run = smoke_serial_run
    cfg, result, run_dir = run.cfg, run.result, run.run_dir
    baseline = random_policy_return(cfg.env.task, episodes=20, seed=99)
    final = result.final_return
    assert result.labels == cfg.reward.max_feedback
    assert result.reward_version == cfg.reward.max_feedback // cfg.reward.queries_per_round
    assert final > baseline + 500, (final, baseline)
    config = json.loads((run_dir / "config.json").read_text())
    assert config["method"] == "ours" and config["preset"] == "smoke"
    records = read_metrics(run_dir / "metrics.jsonl")
    reward_records = [r for r in records if r["role"] == "reward" and "reward/accuracy" in r]  # trained
    assert {"reward/ce_loss", "reward/triplet_loss", "reward/ad_loss", "reward/accuracy"} <= set(
        reward_records[-1]
    )
