import json

import pytest

from zenpref.common.config import ConfigError, ExperimentConfig, from_dict
from zenpref.common.presets import PRESETS, load_config, resolve


def test_presets_carry_the_reference_values():
    quad = resolve("quadruped-walk", "ours")
    assert quad.env.task == "dmc:quadruped-walk"
    assert (quad.learner.sac.hidden, quad.learner.sac.depth, quad.learner.sac.batch_size) == (
        1024,
        2,
        1024,
    )
    assert (quad.reward.num_interact, quad.reward.queries_per_round, quad.reward.max_feedback) == (
        30000,
        100,
        1000,
    )
    assert (quad.reward.ce_weight, quad.reward.triplet_weight, quad.reward.ad_weight) == (
        1.0,
        0.5,
        3.0,
    )
    sweep = resolve("sweep-into", "ours")
    assert sweep.env.task == "metaworld:sweep-into" and sweep.env.metaworld_mode == "bpref"
    assert (sweep.learner.sac.hidden, sweep.learner.sac.depth, sweep.learner.sac.batch_size) == (
        256,
        3,
        512,
    )
    assert (
        sweep.reward.num_interact,
        sweep.reward.queries_per_round,
        sweep.reward.max_feedback,
    ) == (5000, 50, 10000)
    assert sweep.reward.max_epochs == 10


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_methods_differ_only_in_what_they_claim(preset):
    pebble, ours = resolve(preset, "pebble"), resolve(preset, "ours")
    assert (pebble.reward.triplet_weight, pebble.reward.ad_weight) == (0.0, 0.0)
    assert resolve(preset, "triplet").reward.ad_weight == 0.0
    assert resolve(preset, "ad").reward.triplet_weight == 0.0
    surf = resolve(preset, "surf")
    assert surf.reward.surf and surf.reward.triplet_weight == 0.0
    gt = resolve(preset, "sac-gt")
    assert gt.learner.reward_source == "env" and gt.schedule.unsup_steps == 0
    assert pebble.learner == ours.learner and pebble.env == ours.env


def test_overrides_are_typed_and_unknown_keys_refused():
    cfg = resolve(
        "smoke", "ours", ["reward.max_feedback=40", "learner.sac.actor_lr=1e-3", "reward.surf=true"]
    )
    assert cfg.reward.max_feedback == 40 and cfg.learner.sac.actor_lr == 1e-3 and cfg.reward.surf
    with pytest.raises(ConfigError, match="must be an integer"):
        resolve("smoke", "ours", ["reward.max_feedback=lots"])
    with pytest.raises(ConfigError, match="unknown key"):
        resolve("smoke", "ours", ["reward.max_feedbak=4"])
    with pytest.raises(ConfigError, match="SECTION.FIELD=VALUE"):
        resolve("smoke", "ours", ["reward.max_feedback"])
    with pytest.raises(ConfigError, match="must be positive"):
        resolve("smoke", "ours", ["reward.segment=0"])
    with pytest.raises(ConfigError, match="unknown preset"):
        resolve("nope", "ours")
    with pytest.raises(ConfigError, match="sac-gt baseline only"):
        resolve("smoke", "ours", ["learner.reward_source=env"])


def test_config_round_trips_through_json(tmp_path):
    cfg = resolve("sweep-into", "surf", ["oracle.teacher=mistake", "oracle.beta=2"])
    path = tmp_path / "config.json"
    path.write_text(cfg.to_json())
    assert load_config(str(path)) == cfg
    assert from_dict(ExperimentConfig, json.loads(cfg.to_json())) == cfg


def test_malformed_config_files_give_clear_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(str(bad))
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(str(tmp_path / "missing.json"))
    bad.write_text(json.dumps({"reward": {"segment": "long"}}))
    with pytest.raises(ConfigError, match="reward.segment must be an integer"):
        load_config(str(bad))
