"""The oracle's cores: the backend protocol, and the scripted teacher that answers from truth."""

from __future__ import annotations

import time
from typing import Protocol

import numpy as np

from zenpref.common.config import OracleConfig
from zenpref.common.types import Answer, Query, TrajectoryChunk
from zenpref.oracle.teacher import TeacherParams, label_pairs, teacher_params, thresholds
from zenpref.oracle.truth import TruthStore


class OracleBackend(Protocol):
    """Who answers preference queries: the scripted teacher, or (later) a person.

    `answer` returns the answers it has now and the queries it cannot answer because it has
    not seen their segments; a slow backend also lists `pending` queries it has accepted.
    """

    name: str

    def observe(self, chunk: TrajectoryChunk) -> None: ...

    def answer(self, queries: list[Query]) -> tuple[list[Answer], list[Query]]: ...

    def pending(self) -> list[str]: ...


class OracleCore:
    """The scripted teacher as an oracle backend: labels at once from the true rewards."""

    def __init__(self, cfg: OracleConfig, episode_length: int, seed: int) -> None:
        self.params: TeacherParams = teacher_params(cfg)
        self.name = f"scripted:{cfg.teacher}"
        self.truth = TruthStore(cfg.truth_episodes)
        self.episode_length = episode_length
        self.rng = np.random.default_rng(seed)
        self.answered = 0
        self.unknown = 0

    def observe(self, chunk: TrajectoryChunk) -> None:
        self.truth.add(chunk)

    def pending(self) -> list[str]:
        return []  # a script never keeps anyone waiting

    def answer(self, queries: list[Query]) -> tuple[list[Answer], list[Query]]:
        """Answers for the queries whose segments the oracle knows, and the ones it does not."""
        known, missing, r0, r1 = [], [], [], []
        for query in queries:
            a = self.truth.segment_rewards(query.first)
            b = self.truth.segment_rewards(query.second)
            if a is None or b is None:
                missing.append(query)
                continue
            lo, hi = query.judged_window()
            known.append(query)
            r0.append(a[lo:hi])
            r1.append(b[lo:hi])
        if not known:
            self.unknown += len(missing)
            return [], missing
        judged = hi - lo
        mean_return = self.truth.mean_recent_return() or 0.0
        skip, equal = thresholds(self.params, mean_return, judged, self.episode_length)
        labels = label_pairs(np.stack(r0), np.stack(r1), self.params, skip, equal, self.rng)
        now = time.time()
        answers = [
            Answer(q.query_id, None if np.isnan(y) else float(y), self.name, now)
            for q, y in zip(known, labels, strict=True)
        ]
        self.answered += len(answers)
        self.unknown += len(missing)
        return answers, missing
