"""Durable labels: every answer is committed to SQLite (WAL, synchronous=FULL) before it counts.

Each row keeps the two segments' data as well as their references, so a restarted reward
service retrains on every label even after the bank has forgotten those episodes.
"""

from __future__ import annotations

import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zenpref.common.types import Answer, Query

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
    second_sa    BLOB NOT NULL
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

    def add(
        self,
        query: Query,
        answer: Answer,
        first_sa: np.ndarray,
        second_sa: np.ndarray,
        purpose: str = "train",
    ) -> bool:
        """Commit one answer; False if this query was stored already (a duplicate answer)."""
        first_sa = np.ascontiguousarray(first_sa, dtype=np.float32)
        second_sa = np.ascontiguousarray(second_sa, dtype=np.float32)
        if first_sa.shape != second_sa.shape or first_sa.ndim != 2:
            raise ValueError(f"segment shapes {first_sa.shape} and {second_sa.shape} do not pair")
        cursor = self._db.execute(
            "INSERT OR IGNORE INTO labels VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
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
            ),
        )
        return cursor.rowcount == 1

    def count(self, purpose: str = "train") -> tuple[int, int]:
        """(answered queries, of which skipped) for `purpose`."""
        row = self._db.execute(
            "SELECT COUNT(*), SUM(label IS NULL) FROM labels WHERE purpose = ?", (purpose,)
        ).fetchone()
        return int(row[0]), int(row[1] or 0)

    def rounds(self, purpose: str = "train") -> int:
        """Rounds that stored answers: the highest round number plus one."""
        row = self._db.execute("SELECT MAX(round) FROM labels WHERE purpose = ?", (purpose,)).fetchone()
        return 0 if row[0] is None else int(row[0]) + 1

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
