import numpy as np
import pytest

from tests.helpers import episode_chunks, experience
from zenpref.reward_service.bank import BankError, TrajectoryBank


def filled_bank(episodes=5, length=60, capacity=100):
    bank = TrajectoryBank(capacity, obs_dim=3, act_dim=2)
    for e in range(episodes):
        for exp in episode_chunks(f"a/0/{e}", length, 25):
            bank.add(exp)
    return bank


def test_chunks_assemble_into_episodes_and_only_finished_ones_are_kept():
    bank = TrajectoryBank(10, 3, 2)
    chunks = episode_chunks("a/0/0", 60, 25)
    for exp in chunks[:-1]:
        assert bank.add(exp) is None
    assert len(bank) == 0
    episode = bank.add(chunks[-1])
    assert episode is not None and episode.sa.shape == (60, 5)
    assert np.array_equal(episode.sa[:25, :3], chunks[0].obs)
    assert np.array_equal(episode.sa[:25, 3:], chunks[0].action)


def test_a_chunk_out_of_order_is_rejected_and_changes_nothing():
    bank = TrajectoryBank(10, 3, 2)
    bank.add(experience("a/0/0", 0, 10))
    with pytest.raises(BankError, match="expected 10"):
        bank.add(experience("a/0/0", 20, 10))
    bank.add(experience("a/0/0", 10, 10, end=True))
    assert bank.finished[0].sa.shape[0] == 20


def test_bank_is_a_fifo_of_the_last_episodes():
    bank = filled_bank(episodes=7, capacity=4)
    assert [ep.episode_id for ep in bank.finished] == [f"a/0/{e}" for e in range(3, 7)]


def test_segments_are_slices_of_finished_episodes():
    bank = filled_bank()
    rng = np.random.default_rng(0)
    refs, sa = bank.sample_segments(200, 50, rng)
    by_id = {ep.episode_id: ep for ep in bank.finished}
    for ref, seg in zip(refs, sa, strict=True):
        assert 0 <= ref.start <= 10 and ref.length == 50
        assert np.array_equal(by_id[ref.episode_id].sa[ref.start : ref.start + 50], seg)
    assert {r.start for r in refs} == set(range(11))  # every start is reachable


def test_state_pairs_come_from_recent_episodes_with_bounded_gaps():
    bank = filled_bank(episodes=6)
    rng = np.random.default_rng(0)
    sa_i, sa_j, gaps = bank.sample_state_pairs(500, recent=2, max_gap=7, rng=rng)
    assert gaps.min() >= 1 and gaps.max() <= 7
    recent = [ep.sa for ep in list(bank.finished)[-2:]]
    for a, b, g in zip(sa_i[:50], sa_j[:50], gaps[:50], strict=True):
        found = False
        for sa in recent:
            rows = np.where((sa == a).all(axis=1))[0]
            if len(rows) and np.array_equal(sa[rows[0] + int(g)], b):
                found = True
        assert found


def test_sampling_an_empty_bank_says_why():
    with pytest.raises(BankError, match="no finished episode"):
        TrajectoryBank(5, 3, 2).sample_segments(1, 10, np.random.default_rng(0))
