"""The trajectory bank: a FIFO of recent finished episodes, the unlabeled data the paper uses."""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass

import numpy as np

from zenpref.common.types import Experience, SegmentRef


@dataclass
class Episode:
    episode_id: str
    sa: np.ndarray  # [T, obs_dim + act_dim] float32, concat(obs, action) per step


class BankError(ValueError):
    """A chunk that does not continue its episode; it is rejected and nothing changes."""


class TrajectoryBank:
    """Assembles episodes from experience chunks and keeps the last `capacity` finished ones.

    Only finished episodes are sampled (as B-Pref does); episodes still running are held
    separately until their last chunk arrives.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, max_open: int = 4096) -> None:
        self.capacity, self.obs_dim, self.act_dim = capacity, obs_dim, act_dim
        self.finished: deque[Episode] = deque(maxlen=capacity)
        self._open: OrderedDict[str, list[np.ndarray]] = OrderedDict()
        self._open_len: dict[str, int] = {}
        self._max_open = max_open
        self.steps_seen = 0

    def add(self, exp: Experience) -> Episode | None:
        """Add a chunk; returns the episode it finished, if any."""
        expected = self._open_len.get(exp.episode_id, 0)
        if exp.step_index != expected:
            raise BankError(f"chunk of {exp.episode_id} starts at step {exp.step_index}, expected {expected}")
        sa = np.concatenate([exp.obs, exp.action], axis=1).astype(np.float32, copy=False)
        self._open.setdefault(exp.episode_id, []).append(sa)
        self._open_len[exp.episode_id] = expected + exp.length
        self.steps_seen += exp.length
        if len(self._open) > self._max_open:  # an actor that vanished mid-episode
            stale, _ = self._open.popitem(last=False)
            self._open_len.pop(stale, None)
        if not exp.ends_episode:
            return None
        parts = self._open.pop(exp.episode_id)
        self._open_len.pop(exp.episode_id)
        episode = Episode(exp.episode_id, np.concatenate(parts, axis=0))
        self.finished.append(episode)
        return episode

    def __len__(self) -> int:
        return len(self.finished)

    def eligible(self, length: int, exclude: frozenset[str] | set[str] = frozenset()) -> list[Episode]:
        return [ep for ep in self.finished if ep.sa.shape[0] >= length and ep.episode_id not in exclude]

    def sample_segments(
        self,
        count: int,
        length: int,
        rng: np.random.Generator,
        exclude: frozenset[str] | set[str] = frozenset(),
    ) -> tuple[list[SegmentRef], np.ndarray]:
        """`count` segments: a uniform finished episode (none of `exclude`), then a uniform
        start inside it."""
        episodes = self.eligible(length, exclude)
        if not episodes:
            raise BankError(f"no finished episode of at least {length} steps in the bank")
        which = rng.integers(len(episodes), size=count)
        refs, out = [], np.empty((count, length, self.obs_dim + self.act_dim), np.float32)
        for row, index in enumerate(which):
            ep = episodes[index]
            start = int(rng.integers(ep.sa.shape[0] - length + 1))
            refs.append(SegmentRef(ep.episode_id, start, length))
            out[row] = ep.sa[start : start + length]
        return refs, out

    def sample_state_pairs(
        self, count: int, recent: int, max_gap: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States i < j of one of the `recent` newest episodes, j - i <= max_gap (eq. 4's D_p).

        i is uniform over the steps that have a successor, then j - i is uniform in
        [1, min(max_gap, T - 1 - i)]. Returns sa_i `[count, D]`, sa_j and the gaps `[count]`.
        """
        episodes = [ep for ep in list(self.finished)[-recent:] if ep.sa.shape[0] >= 2]
        if not episodes:
            raise BankError("no recent finished episode with two or more steps")
        which = rng.integers(len(episodes), size=count)
        dim = self.obs_dim + self.act_dim
        sa_i, sa_j = np.empty((count, dim), np.float32), np.empty((count, dim), np.float32)
        gaps = np.empty(count, np.float32)
        for row, index in enumerate(which):
            sa = episodes[index].sa
            i = int(rng.integers(sa.shape[0] - 1))
            gap = int(rng.integers(1, min(max_gap, sa.shape[0] - 1 - i) + 1))
            sa_i[row], sa_j[row], gaps[row] = sa[i], sa[i + gap], gap
        return sa_i, sa_j, gaps
