"""QPA: queries from the newest episodes only, the hybrid batch, and the cropped CE term."""

import math

import numpy as np
import pytest
import torch

from tests.helpers import experience
from zenpref.common.config import LearnerConfig, RewardConfig, SACConfig, ScheduleConfig
from zenpref.common.envs import EnvSpec
from zenpref.common.presets import resolve
from zenpref.common.reward_model import RewardEnsemble
from zenpref.common.types import REWARD_VERSION_NONE
from zenpref.common.weights import module_arrays
from zenpref.learner.core import LearnerCore
from zenpref.learner.replay import ReplayBuffer
from zenpref.reward_service import qpa
from zenpref.reward_service.bank import TrajectoryBank
from zenpref.reward_service.core import RewardCore
from zenpref.reward_service.label_store import LabelStore
from zenpref.reward_service.training import RewardTrainer


def bank_of(episodes: int, length: int = 20) -> TrajectoryBank:
    bank = TrajectoryBank(10, 3, 2)
    for e in range(episodes):
        bank.add(experience(f"a/0/{e}", 0, length, end=True, seed=e))
    return bank


def test_the_query_window_is_the_newest_episodes_of_the_bank():
    bank = bank_of(6)
    assert [ep.episode_id for ep in bank.eligible(5, recent=2)] == ["a/0/4", "a/0/5"]
    assert len(bank.eligible(5)) == len(bank.eligible(5, recent=0)) == 6
    # Episodes the oracle cannot label are left out of the window, not replaced by older ones.
    assert [ep.episode_id for ep in bank.eligible(5, {"a/0/5"}, recent=2)] == ["a/0/4"]
    refs, _ = bank.sample_segments(200, 5, np.random.default_rng(0), recent=2)
    assert {ref.episode_id for ref in refs} == {"a/0/4", "a/0/5"}


def test_every_round_of_a_qpa_reward_service_asks_about_the_newest_episodes(tmp_path):
    spec = EnvSpec("t", 3, 2, 20, False)
    cfg = RewardConfig(members=1, hidden=8, depth=2, segment=5, queries_per_round=30, max_feedback=60,
                       heldout_pairs=0, query_scheme="uniform", query_recent_episodes=3)  # fmt: skip
    schedule = ScheduleConfig(seed_steps=0, unsup_steps=100, total_env_steps=10_000)
    core = RewardCore(spec, cfg, schedule, LabelStore(tmp_path / "labels.sqlite"), seed=0)
    for e in range(8):
        core.observe(experience(f"a/0/{e}", 0, 20, end=True, seed=e))
    queries = core.make_queries(core.queries_due(160), 160)
    assert len(queries) == 30
    asked = {ref.episode_id for q in queries for ref in (q.first, q.second)}
    assert asked == {"a/0/5", "a/0/6", "a/0/7"}


def filled(capacity: int, rows: int) -> ReplayBuffer:
    buf = ReplayBuffer(capacity, 3, 2)
    buf.add(experience(length=rows), None, REWARD_VERSION_NONE)
    return buf


def test_the_hybrid_batch_is_half_uniform_half_the_newest_rows_across_the_wrap():
    rng = np.random.default_rng(0)
    buf = filled(10, 14)  # a ring of 10 after 14 rows: the newest are rows 1, 2, 3 (index 4)
    assert buf.index == 4 and buf.full
    idx = buf.sample_hybrid_indices(8, recent=3, share=0.5, rng=rng)
    assert len(idx) == 8 and set(idx[4:]) <= {1, 2, 3}
    assert ((idx[:4] >= 0) & (idx[:4] < 10)).all()
    buf = filled(10, 11)  # index 1: the newest three are rows 8, 9 and 0
    idx = buf.sample_hybrid_indices(400, recent=3, share=0.5, rng=rng)
    assert set(idx[200:]) == {8, 9, 0}
    # Both counts are truncated, as QPA's int() does: 2 + 2 of a batch of 5.
    assert len(buf.sample_hybrid_indices(5, recent=3, share=0.5, rng=rng)) == 4
    # A window longer than the buffer is the whole buffer.
    young = filled(10, 4)
    assert set(young.sample_hybrid_indices(400, recent=30, share=0.5, rng=rng)[200:]) == {0, 1, 2, 3}


def test_the_learner_mixes_only_on_the_learned_reward_and_until_the_budget_is_spent(monkeypatch):
    spec = EnvSpec("test", 3, 2, 7, False)
    cfg = LearnerConfig(sac=SACConfig(hidden=16, depth=2, batch_size=8), replay_capacity=200,
                        reset_updates=3, hybrid_share=0.5, hybrid_episodes=2)  # fmt: skip
    reward = RewardConfig(members=1, hidden=8, depth=2)
    schedule = ScheduleConfig(total_env_steps=1000, seed_steps=5, unsup_steps=5)
    core = LearnerCore(spec, cfg, schedule, reward, seed=0)
    assert core.hybrid_rows == 14  # two episodes of the task's 7 steps
    calls = []
    real = core.buffer.sample_hybrid_indices
    monkeypatch.setattr(core.buffer, "sample_hybrid_indices", lambda *a: calls.append(a) or real(*a))
    core.observe(experience(length=30))
    core.update()  # pre-training: uniform
    torch.manual_seed(0)
    core.set_reward_weights(module_arrays(RewardEnsemble.from_config(3, 2, reward)), 1)
    assert calls == []  # the reset updates are uniform too (QPA's update_after_reset)
    core.update()
    assert calls == [(8, 14, 0.5, core.rng)]
    core.end_of_feedback()
    core.update()
    assert len(calls) == 1


def test_crops_keep_one_length_per_copy_in_qpa_range_at_independent_starts():
    rng = np.random.default_rng(0)
    m0, m1 = qpa.crop_masks((3, 20, 64), 50, 5, 15, rng)
    assert m0.shape == m1.shape == (3, 20, 64, 50)
    lengths0, lengths1 = m0.sum(-1), m1.sum(-1)
    assert torch.equal(lengths0, lengths1)
    assert lengths0.min() == 35 and lengths0.max() == 45  # 50 - U{5..15}
    for mask in (m0, m1):  # one contiguous window each
        edges = (mask[..., 1:] != mask[..., :-1]).sum(-1) + mask[..., 0] + mask[..., -1]
        assert (edges == 2).all()
    starts0, starts1 = m0.argmax(-1), m1.argmax(-1)
    assert (starts0 != starts1).float().mean() > 0.5


def test_the_cropped_ce_term_on_hand_computed_rewards():
    # Segments of 4 steps cropped to 2: a segment of ones sums to 2 wherever the crop falls.
    cfg = RewardConfig(members=1, hidden=8, depth=2, segment=4, crop_copies=3, crop_shorter_min=2,
                       crop_shorter_max=2)  # fmt: skip
    trainer = RewardTrainer(RewardEnsemble.from_config(3, 2, cfg), cfg, np.random.default_rng(0))
    r0, r1 = torch.ones(1, 5, 4), torch.zeros(1, 5, 4)
    # Label 1 (second preferred) against sums 2 vs 0: -log sigmoid(0 - 2) = log(1 + e^2).
    assert float(trainer._preference(r0, r1, torch.ones(1, 5))) == pytest.approx(math.log1p(math.e**2))
    # The uncropped term sums all four steps: log(1 + e^4).
    plain = RewardTrainer(RewardEnsemble.from_config(3, 2, RewardConfig(members=1, hidden=8, depth=2)),
                          RewardConfig(), np.random.default_rng(0))  # fmt: skip
    assert float(plain._preference(r0, r1, torch.ones(1, 5))) == pytest.approx(math.log1p(math.e**4))


def test_the_qpa_method_and_its_meta_world_values():
    qpa_cfg = resolve("quadruped-walk", "qpa")
    reward, learner = qpa_cfg.reward, qpa_cfg.learner
    assert (reward.members, reward.query_scheme, reward.query_recent_episodes) == (1, "uniform", 10)
    assert (reward.crop_copies, learner.hybrid_share, learner.hybrid_episodes) == (20, 0.5, 10)
    assert (reward.triplet_weight, reward.ad_weight) == (0.0, 0.0)
    sweep = resolve("sweep-into", "qpa")
    assert (sweep.reward.crop_copies, sweep.reward.query_recent_episodes) == (0, 30)
    assert sweep.learner.hybrid_episodes == 30
    pebble = resolve("quadruped-walk", "pebble")
    assert (pebble.reward.query_recent_episodes, pebble.reward.crop_copies) == (0, 0)
    assert pebble.learner.hybrid_share == 0.0
