"""Every person's vote, committed to SQLite before the page is told it was saved.

The reward service stores the answers in labels.sqlite when it next asks (within a second);
this journal is what makes a vote acknowledged to a person survive an oracle that dies before
then: a restarted oracle reads it back and answers those queries as it would have.
"""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

from zenpref.common.types import Vote

_SCHEMA = """
CREATE TABLE IF NOT EXISTS votes (
    query_id    TEXT NOT NULL,
    labeller    TEXT NOT NULL,
    label       REAL,            -- NULL: skipped
    answered_at REAL NOT NULL,
    PRIMARY KEY (query_id, labeller)
);
"""


class VoteJournal:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()  # web threads and the service loop share it
        self._db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)

    def add(self, query_id: str, vote: Vote) -> bool:
        """Commit one vote (durable on return); False if this person voted on it already."""
        with self._lock:
            cursor = self._db.execute(
                "INSERT OR IGNORE INTO votes VALUES (?,?,?,?)", (query_id, vote.labeller, vote.label, vote.at)
            )
        return cursor.rowcount == 1

    def load(self) -> dict[str, list[Vote]]:
        with self._lock:
            rows = self._db.execute(
                "SELECT query_id, labeller, label, answered_at FROM votes ORDER BY rowid"
            ).fetchall()
        votes: dict[str, list[Vote]] = {}
        for query_id, labeller, label, at in rows:
            votes.setdefault(query_id, []).append(Vote(labeller, label, at))
        return votes

    def close(self) -> None:
        with self._lock:
            self._db.close()
