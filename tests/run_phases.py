"""Where a live run stands, read from its own outputs (metrics.jsonl, labels.sqlite and which
files checkpoints/ holds) and nothing else: the phases a whole-run kill test stops a run in.

Labels are read with plain SQL row counts and the checkpoints by their names alone, so the
test survives a change of the checkpoint format or of LabelStore's API.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from tests.live_run import labels_db
from zenpref.actors.driver import final_eval_step
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.settings.config import ExperimentConfig


def stored_label_ids(run_dir: Path) -> set[str]:
    """The query ids of every row of labels.sqlite (training and held-out); none before the file."""
    path = run_dir / "labels.sqlite"
    if not path.exists():
        return set()
    return {row[0] for row in labels_db(run_dir, "SELECT query_id FROM labels")}


def training_labels(run_dir: Path) -> int:
    path = run_dir / "labels.sqlite"
    if not path.exists():
        return 0
    return int(labels_db(run_dir, "SELECT COUNT(*) FROM labels WHERE purpose = 'train'")[0][0])


@dataclass
class Incarnation:
    """One `zenpref run` (or `--resume`) of a run directory: the records it added to
    metrics.jsonl (those before `since` are an earlier one's) and the labels it found stored."""

    run_dir: Path
    since: int = 0
    labels_at_start: int = 0
    _records: list[dict] = field(default_factory=list)

    @classmethod
    def starting(cls, run_dir: Path) -> Incarnation:
        return cls(run_dir, len(all_records(run_dir)), training_labels(run_dir))

    def refresh(self) -> None:
        self._records = all_records(self.run_dir)[self.since :]

    @property
    def records(self) -> list[dict]:
        return self._records

    def latest(self, role: str) -> dict:
        return next((r for r in reversed(self._records) if r["role"] == role), {})

    def learner_steps(self) -> list[int]:
        """The learner's env steps in each of its records, oldest first."""
        return [r["env_steps"] for r in self._records if r["role"] == "learner"]

    def learner_phase(self) -> str | None:
        return self.latest("learner").get("learner/phase")

    def learner_done(self) -> bool:
        return bool(self.latest("learner").get("learner/done"))

    def trained_on(self, labels: int) -> bool:
        """A reward version trained on `labels` training labels or more is out (the reward
        service files that record once the model is checkpointed and published)."""
        return any(
            r["role"] == "reward" and r.get("reward/accuracy") is not None and r["labels"] >= labels
            for r in self._records
        )

    def training_labels(self) -> int:
        return training_labels(self.run_dir)

    def has_checkpoint(self, role: str) -> bool:
        """checkpoints/ holds a file (or folder) of `role`'s, whatever its format."""
        return any((self.run_dir / "checkpoints").glob(f"{role}*"))


def all_records(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    return read_metrics(path) if path.exists() else []


def evaluated_at(run_dir: Path, step: int) -> bool:
    return any(r["env_steps"] >= step and r.get("eval/true_return") is not None for r in all_records(run_dir))


Phase = tuple[str, Callable[[Incarnation], bool]]


def run_phases(cfg: ExperimentConfig) -> list[Phase]:
    """Each phase of a run with a learned reward, in order, as a test of its outputs that holds
    while the run is in it. The schedule must leave each phase a few seconds, or an event in it:
    most records come with heartbeats (every 2 s), evaluations and reward versions as they are
    made, and labels and checkpoint files are seen as they land."""
    seed, rounds_from = cfg.schedule.seed_steps, cfg.schedule.seed_steps + cfg.schedule.unsup_steps
    assert cfg.reliability.checkpoint_every_steps > rounds_from, "the learner must checkpoint after round 0"
    assert cfg.reward.max_feedback > cfg.reward.queries_per_round, "the run needs a round after round 0"
    last_eval = final_eval_step(cfg.schedule)
    assert last_eval is not None, "the run needs a last evaluation"

    def seed_steps(run: Incarnation) -> bool:  # steps came in before the learner's first update
        return any(0 < r["env_steps"] < seed for r in run.records)

    def unsupervised_steps(run: Incarnation) -> bool:  # on the intrinsic reward, no label stored
        return run.learner_phase() == "unsupervised" and not run.training_labels()

    def first_labels_no_learner_checkpoint(run: Incarnation) -> bool:
        # Issue 38's repro: the reward service has round 0's model on disk, the learner nothing.
        on_disk = run.has_checkpoint("reward") and not run.has_checkpoint("learner")
        return on_disk and run.training_labels() > 0

    def in_a_round(run: Incarnation) -> bool:  # a later round's labels are stored, its model not out
        stored = run.training_labels()
        return stored > max(run.labels_at_start, cfg.reward.queries_per_round) and not run.trained_on(stored)

    def after_the_last_round(run: Incarnation) -> bool:  # the budget's model is out, steps remain
        # Steps remain by the learner's own word in this incarnation: a resumed reward service
        # files its trained model at once, before the learner's first record says anything.
        learner_going = bool(run.learner_steps()) and not run.learner_done()
        return run.trained_on(cfg.reward.max_feedback) and learner_going

    def in_the_last_evaluation(run: Incarnation) -> bool:  # the learner is done, the last eval not filed
        return run.learner_done() and not evaluated_at(run.run_dir, last_eval)

    return [
        ("seed steps", seed_steps),
        ("unsupervised steps", unsupervised_steps),
        ("first labels, no learner checkpoint", first_labels_no_learner_checkpoint),
        ("in a reward round", in_a_round),
        ("after the last round", after_the_last_round),
        ("in the last evaluation", in_the_last_evaluation),
    ]
