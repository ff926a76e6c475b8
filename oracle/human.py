"""A person as the oracle backend: training queries wait in a queue until someone labels them.

The web page (oracle/web.py) shows the queue's next query as two clips and hands the vote back
here. Held-out queries measure reward recovery, so they are answered at once by the rational
scripted teacher and never shown to anyone (nor counted as feedback, as always); the truth the
oracle keeps also serves the recovery metrics and the clips' physics states.
"""

from __future__ import annotations

import threading
from collections import Counter, deque

import numpy as np

from zenpref.common.config import OracleConfig
from zenpref.common.reward_model import RewardEnsemble
from zenpref.common.types import Answer, Query, TrajectoryChunk
from zenpref.oracle.core import OracleCore
from zenpref.oracle.journal import VoteJournal
from zenpref.oracle.label_queue import LabelQueue, Vote, combine


class HumanBackend:
    def __init__(self, cfg: OracleConfig, episode_length: int, seed: int, journal: VoteJournal) -> None:
        self.name = "human"
        self.refused: dict[str, str] = {}
        # Truth (with physics), held-out answers and recovery metrics: the scripted core's.
        self.scripted = OracleCore(OracleConfig(teacher="oracle", truth_episodes=cfg.truth_episodes),
                                   episode_length, seed)  # fmt: skip
        self.queue = LabelQueue(cfg.human_labels_per_query, cfg.human_lease_s)
        self.journal = journal
        self.lock = threading.RLock()  # the web server's threads and the service loop
        self.done: dict[str, Answer] = {}
        self.partial: dict[str, list[Vote]] = {}  # votes of queries still short of enough people
        self.by_labeller: Counter[str] = Counter()
        self.curve: deque[tuple[int, float]] = deque(maxlen=1000)  # (env steps, eval return)
        self.reward_version = 0
        for query_id, votes in journal.load().items():
            self.by_labeller.update(v.labeller for v in votes)
            if len(votes) >= cfg.human_labels_per_query:
                self.done[query_id] = combine(query_id, votes)
            else:
                self.partial[query_id] = votes

    def heard_reward(self, version: int) -> None:
        """The reward version the run is at, for the page."""
        self.reward_version = version

    def heard_eval(self, env_steps: int, true_return: float) -> None:
        """One point of the page's learning curve."""
        self.curve.append((env_steps, true_return))

    # --- the OracleBackend protocol --------------------------------------------------------------
    def observe(self, chunk: TrajectoryChunk) -> None:
        with self.lock:
            self.scripted.observe(chunk)

    def answer(self, queries: list[Query]) -> tuple[list[Answer], list[Query]]:
        """Answers people have given; unknown segments are missing; the rest wait in the queue."""
        with self.lock:
            heldout = [q for q in queries if q.purpose == "heldout"]
            answers, missing = self.scripted.answer(heldout)
            for query in queries:
                if query.purpose == "heldout":
                    continue
                if query.query_id in self.done:
                    answers.append(self.done[query.query_id])
                elif not self.showable(query):
                    self.queue.remove(query.query_id)  # nothing to show (e.g. evicted truth)
                    missing.append(query)
                else:
                    self.queue.add(query, self.partial.pop(query.query_id, []))
            return answers, missing

    def pending(self) -> list[str]:
        with self.lock:
            return list(self.queue.waiting)

    def recovery(self, model: RewardEnsemble, segment: int) -> dict[str, float]:
        with self.lock:
            return self.scripted.recovery(model, segment)

    def state_dict(self) -> dict:
        # The queue is not kept: the reward service asks about every open query again.
        with self.lock:
            return {"scripted": self.scripted.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        with self.lock:
            self.scripted.load_state_dict(state["scripted"])

    # --- what the page asks -----------------------------------------------------------------------
    def physics(self, query: Query) -> tuple[np.ndarray, np.ndarray] | None:
        """The judged window's physics states of both segments, or None if not (or no longer) known."""
        lo, hi = query.judged_window()
        first = self.scripted.truth.segment_physics(query.first)
        second = self.scripted.truth.segment_physics(query.second)
        if first is None or second is None:
            return None
        return first[lo:hi], second[lo:hi]

    def unseen(self, query: Query) -> list[str]:
        with self.lock:
            truth = self.scripted.truth
            return [ref.episode_id for ref in (query.first, query.second) if not truth.has_physics(ref)]

    def showable(self, query: Query) -> bool:
        truth = self.scripted.truth
        return truth.has_physics(query.first) and truth.has_physics(query.second)

    def next_for(self, labeller: str) -> Query | None:
        with self.lock:
            return self.queue.next_for(labeller, usable=self.showable)

    def queued(self, query_id: str) -> Query | None:
        """The query if it is waiting in the queue (for someone's label)."""
        with self.lock:
            item = self.queue.waiting.get(query_id)
            return None if item is None else item.query

    def upcoming(self, count: int) -> list[Query]:
        with self.lock:
            return [item.query for item in list(self.queue.waiting.values())[:count]]

    def give(self, query_id: str, labeller: str, choice: str) -> Vote:
        """Take a vote, durably (the journal commits before this returns); QueueError if it cannot."""
        with self.lock:
            vote, answer = self.queue.give(
                query_id, labeller, choice, commit=lambda v: self.journal.add(query_id, v)
            )
            self.by_labeller[labeller] += 1
            if answer is not None:
                self.done[query_id] = answer
            return vote

    def progress(self, budget: int) -> dict:
        with self.lock:
            answered = len(self.done)
            return {
                "answered": answered,
                "votes": sum(self.by_labeller.values()),
                # Answered here but refused on the way to training: kept, asked about again.
                "refused": dict(self.refused),
                "labelled": sum(a.label is not None for a in self.done.values()),
                "budget": budget,
                "budget_left": max(0, budget - answered),
                "labellers": dict(self.by_labeller),
                "queue": self.queue.view(),
                "curve": list(self.curve),
                "reward_version": self.reward_version,
            }
