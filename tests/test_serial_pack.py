"""Packs of seeds (`run --serial --seeds`): each seed a whole serial run in its own directory,
its numbers its own whichever seeds share the pack, every method."""

import json

import pytest

from tests.helpers import SMALL_NETS
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.settings.config import METHODS
from zenpref.common.settings.presets import resolve
from zenpref.runtime.run.serial_pack import parse_seeds, run_pack, seed_dir

SHORT = ["schedule.total_env_steps=1600", "schedule.eval_every=800", "schedule.eval_episodes=2", *SMALL_NETS]


def timeless(run_dir):
    """A run's records without what the wall clock or the process measures."""

    def kept(key: str) -> bool:
        return key != "time" and not key.startswith("proc/") and not key.endswith("/checkpoint_s")

    return [{k: v for k, v in r.items() if kept(k)} for r in read_metrics(run_dir / "metrics.jsonl")]


def test_a_seeds_records_are_the_same_whichever_seed_shares_its_pack(tmp_path):
    cfg = resolve("smoke", "ours", SHORT)
    one = run_pack(cfg, [1, 2], tmp_path / "a")
    other = run_pack(cfg, [1, 3], tmp_path / "b")
    assert all(r.finished for r in [*one, *other])
    assert timeless(seed_dir(tmp_path / "a", 1)) == timeless(seed_dir(tmp_path / "b", 1))
    assert one[0].labels == cfg.reward.max_feedback or one[0].labels > 0
    # ...and the seeds of one pack are runs of their own, not copies of each other.
    assert [e["eval/true_return"] for e in one[1].evals] != [e["eval/true_return"] for e in other[1].evals]


def test_each_seed_writes_a_run_directory_of_its_own_and_the_pack_a_summary(tmp_path):
    cfg = resolve("smoke", "pebble", SHORT)
    results = run_pack(cfg, [4, 5], tmp_path / "pack")
    for seed, result in zip((4, 5), results, strict=True):
        directory = seed_dir(tmp_path / "pack", seed)
        assert json.loads((directory / "config.json").read_text())["seed"] == seed
        assert (directory / "labels.sqlite").exists() and (directory / "checkpoints").is_dir()
        assert [e["env_steps"] for e in result.evals] == [800, 1600]
        assert result.run_dir == directory
    summary = json.loads((tmp_path / "pack" / "pack.json").read_text())
    assert [(row["seed"], row["finished"]) for row in summary["seeds"]] == [(4, True), (5, True)]


@pytest.mark.parametrize("method", sorted(set(METHODS)))
def test_every_method_packs(tmp_path, method):
    cfg = resolve("smoke", method, ["schedule.total_env_steps=1200", "schedule.eval_every=1200",
                                    "schedule.eval_episodes=1", *SMALL_NETS])  # fmt: skip
    results = run_pack(cfg, [1, 2], tmp_path / "pack")
    assert all(r.finished and r.env_steps >= 1200 for r in results), [r.exit_codes for r in results]
    if cfg.uses_reward_model:
        assert all(r.labels > 0 for r in results)


def test_seeds_are_parsed_or_refused_with_the_reason():
    assert parse_seeds("3, 1,2") == [3, 1, 2]
    for bad, reason in (("1,x", "integers"), ("", "at least one"), ("2,2", "twice")):
        with pytest.raises(ValueError, match=reason):
            parse_seeds(bad)
