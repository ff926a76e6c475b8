"""When feedback rounds are due, and how big each is (B-Pref's schedule)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class FeedbackSchedule:
    """Round k is due at env step first_at + k * every, until the query budget is spent.

    The first round comes right after the unsupervised phase; the last one is truncated to
    what is left of the budget. `used` counts answered queries, skips included, as B-Pref's
    total_feedback does. `carried` is what the current round had answered before a restart
    (labels.sqlite keeps it): the reopened round asks only the rest, so it ends whole.
    """

    first_at: int
    every: int
    per_round: int
    budget: int
    used: int = 0
    rounds: int = 0
    carried: int = 0

    @property
    def next_at(self) -> int:
        return self.first_at + self.rounds * self.every

    def due(self, env_steps: int) -> int:
        """Queries to ask now: 0 when no round is due or the budget is spent."""
        if self.used >= self.budget or env_steps < self.next_at:
            return 0
        return max(0, min(self.per_round - self.carried, self.budget - self.used))

    def round_done(self, answered: int) -> None:
        self.rounds += 1
        self.used += answered
        self.carried = 0

    @property
    def exhausted(self) -> bool:
        return self.used >= self.budget
