"""Durable labels: every answer is committed to SQLite (WAL, synchronous=FULL) before it counts.

Each row keeps the two segments' data as well as their references, so a restarted reward
service retrains on every label even after the bank has forgotten those episodes; the env
step its round was asked at; and, in `votes`, each person's vote behind it (several people
may answer one query: its label is then their mean, or with `oracle.human_drop_marked` the
mean of the unmarked ones). A person's correction replaces a query's label in place, and the
row it replaced moves to `superseded` with the time, so the file holds both and trains on the
newest. `rounds` records each closed feedback
round, so that a restart in the middle of a round finishes that round instead of skipping it.
"""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zenpref.common.types import Answer, Query, SegmentRef, Vote

_SCHEMA = """
CREATE TABLE IF NOT EXISTS labels (
    query_id     TEXT PRIMARY KEY,
    round        INTEGER NOT NULL,
    first_episode  TEXT NOT NULL,
    first_start    INTEGER NOT NULL,
    second_episode TEXT NOT NULL,
    second_start   INTEGER NOT NULL,
    length       INTEGER NOT NULL,
    label        REAL,              -- NULL: the teacher skipped the query
    teacher      TEXT NOT NULL,
    answered_at  REAL NOT NULL,
    stored_at    REAL NOT NULL,
    purpose      TEXT NOT NULL DEFAULT 'train',  -- 'train' or 'heldout' (never trained on)
    dim          INTEGER NOT NULL,
    first_sa     BLOB NOT NULL,     -- float32 [length, dim]: concat(obs, action)
    second_sa    BLOB NOT NULL,
    asked_at_step INTEGER           -- env step (the learner's count) when the query was asked
);
CREATE TABLE IF NOT EXISTS votes (
    query_id     TEXT NOT NULL,
    labeller     TEXT NOT NULL,
    label        REAL,              -- NULL: this person skipped
    answered_at  REAL NOT NULL,
    marked       INTEGER NOT NULL DEFAULT 0,  -- given below oracle.human_gold_min
    PRIMARY KEY (query_id, labeller)
);
CREATE TABLE IF NOT EXISTS superseded (
    query_id      TEXT NOT NULL,    -- the labels row that replaced this one has the same id
    label         REAL,
    teacher       TEXT NOT NULL,
    answered_at   REAL NOT NULL,
    stored_at     REAL NOT NULL,
    superseded_at REAL NOT NULL,
    votes         TEXT NOT NULL     -- JSON: [[labeller, label, answered_at, marked], ...]
);
"""
_ROUNDS = """
CREATE TABLE rounds (
    round        INTEGER PRIMARY KEY,
    closed_at    REAL NOT NULL,
    answered     INTEGER NOT NULL   -- training queries answered within the round
);
"""


@dataclass
class StoredLabels:
    """Labels as training arrays; skipped queries are counted but carry no pair."""

    sa0: np.ndarray  # [N, H, D]
    sa1: np.ndarray
    label: np.ndarray  # [N] float32
    queries: int  # answered queries, skips included
    skipped: int


class LabelStore:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        self._migrate()

    def _migrate(self) -> None:
        """Files written before the step column and the rounds table: add them. Every round
        such a file holds answers of had been closed (a restart then skipped the rest)."""
        columns = {row[1] for row in self._db.execute("PRAGMA table_info(labels)")}
        if "asked_at_step" not in columns:
            self._db.execute("ALTER TABLE labels ADD COLUMN asked_at_step INTEGER")
        if "marked" not in {row[1] for row in self._db.execute("PRAGMA table_info(votes)")}:
            self._db.execute("ALTER TABLE votes ADD COLUMN marked INTEGER NOT NULL DEFAULT 0")
        if self._db.execute("SELECT 1 FROM sqlite_master WHERE name = 'rounds'").fetchone() is None:
            self._db.executescript(_ROUNDS)
            self._db.execute(
                "INSERT INTO rounds SELECT round, MAX(stored_at), COUNT(*) FROM labels "
                "WHERE purpose = 'train' GROUP BY round"
            )

    def add(
        self,
        query: Query,
        answer: Answer,
        first_sa: np.ndarray,
        second_sa: np.ndarray,
        purpose: str = "train",
        asked_at_step: int | None = None,
    ) -> bool:
        """Commit one answer and its votes in one transaction; False if this query was stored
        already (a duplicate answer)."""
        first_sa = np.ascontiguousarray(first_sa, dtype=np.float32)
        second_sa = np.ascontiguousarray(second_sa, dtype=np.float32)
        if first_sa.shape != second_sa.shape or first_sa.ndim != 2:
            raise ValueError(f"segment shapes {first_sa.shape} and {second_sa.shape} do not pair")
        with self._db:  # one transaction: the label and every vote behind it, or nothing
            self._db.execute("BEGIN")
            cursor = self._db.execute(
                "INSERT OR IGNORE INTO labels VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (
                    query.query_id,
                    query.round,
                    query.first.episode_id,
                    query.first.start,
                    query.second.episode_id,
                    query.second.start,
                    first_sa.shape[0],
                    answer.label,
                    answer.teacher,
                    answer.answered_at,
                    time.time(),
                    purpose,
                    first_sa.shape[1],
                    first_sa.tobytes(),
                    second_sa.tobytes(),
                    asked_at_step,
                ),
            )
            if cursor.rowcount != 1:
                return False
            self._insert_votes(query.query_id, answer)
        return True

    def _insert_votes(self, query_id: str, answer: Answer) -> None:
        self._db.executemany(
            "INSERT INTO votes VALUES (?,?,?,?,?)",
            [(query_id, v.labeller, v.label, v.at, int(v.marked)) for v in answer.votes],
        )

    def supersede(self, answer: Answer) -> bool:
        """Replace a stored training label by `answer` (a correction), keeping the old row in
        `superseded`; False if the query is not stored or already holds exactly this answer."""
        with self._db:
            self._db.execute("BEGIN")
            row = self._db.execute(
                "SELECT label, teacher, answered_at, stored_at FROM labels "
                "WHERE query_id = ? AND purpose = 'train'",
                (answer.query_id,),
            ).fetchone()
            if row is None:
                return False
            old = self.votes(answer.query_id)
            same = (row[0], row[1], row[2]) == (answer.label, answer.teacher, answer.answered_at)
            if same and old == sorted(answer.votes, key=lambda v: v.labeller):
                return False
            votes = json.dumps([[v.labeller, v.label, v.at, v.marked] for v in old])
            self._db.execute(
                "INSERT INTO superseded VALUES (?,?,?,?,?,?,?)", (answer.query_id, *row, time.time(), votes)
            )
            self._db.execute(
                "UPDATE labels SET label = ?, teacher = ?, answered_at = ?, stored_at = ? WHERE query_id = ?",
                (answer.label, answer.teacher, answer.answered_at, time.time(), answer.query_id),
            )
            self._db.execute("DELETE FROM votes WHERE query_id = ?", (answer.query_id,))
            self._insert_votes(answer.query_id, answer)
        return True

    def queried_refs(self, purpose: str = "train") -> list[SegmentRef]:
        """Both segments of every stored query of `purpose`."""
        rows = self._db.execute(
            "SELECT first_episode, first_start, second_episode, second_start, length FROM labels "
            "WHERE purpose = ?",
            (purpose,),
        ).fetchall()
        return [SegmentRef(e, s, n) for e0, s0, e1, s1, n in rows for e, s in ((e0, s0), (e1, s1))]

    def votes(self, query_id: str) -> list[Vote]:
        rows = self._db.execute(
            "SELECT labeller, label, answered_at, marked FROM votes WHERE query_id = ? ORDER BY labeller",
            (query_id,),
        ).fetchall()
        return [Vote(who, label, at, bool(marked)) for who, label, at, marked in rows]

    def close_round(self, round_: int, answered: int) -> None:
        """Commit that training round `round_` is over (answered within it: `answered`)."""
        self._db.execute("INSERT OR REPLACE INTO rounds VALUES (?,?,?)", (round_, time.time(), answered))

    def closed_rounds(self) -> int:
        """Rounds closed so far; a round with answers beyond them was open at a restart."""
        return int(self._db.execute("SELECT COUNT(*) FROM rounds").fetchone()[0])

    def answered_in(self, round_: int) -> int:
        """Training queries answered in round `round_` (skips included)."""
        row = self._db.execute(
            "SELECT COUNT(*) FROM labels WHERE purpose = 'train' AND round = ?", (round_,)
        ).fetchone()
        return int(row[0])

    def count(self, purpose: str = "train") -> tuple[int, int]:
        """(answered queries, of which skipped) for `purpose`."""
        row = self._db.execute(
            "SELECT COUNT(*), SUM(label IS NULL) FROM labels WHERE purpose = ?", (purpose,)
        ).fetchone()
        return int(row[0]), int(row[1] or 0)

    def has(self, query_id: str) -> bool:
        return self._db.execute("SELECT 1 FROM labels WHERE query_id = ?", (query_id,)).fetchone() is not None

    def load(self, purpose: str = "train") -> StoredLabels:
        rows = self._db.execute(
            "SELECT length, dim, label, first_sa, second_sa FROM labels WHERE purpose = ? ORDER BY rowid",
            (purpose,),
        ).fetchall()
        kept = [r for r in rows if r[2] is not None]
        if kept:
            length, dim = kept[0][0], kept[0][1]
            sa0 = np.stack([np.frombuffer(r[3], np.float32).reshape(length, dim) for r in kept])
            sa1 = np.stack([np.frombuffer(r[4], np.float32).reshape(length, dim) for r in kept])
            label = np.asarray([r[2] for r in kept], np.float32)
        else:
            sa0 = sa1 = np.zeros((0, 0, 0), np.float32)
            label = np.zeros(0, np.float32)
        return StoredLabels(sa0, sa1, label, queries=len(rows), skipped=len(rows) - len(kept))

    def close(self) -> None:
        self._db.close()
