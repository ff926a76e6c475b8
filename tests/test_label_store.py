import sqlite3

import numpy as np

from zenpref.common.types import Answer, Query, SegmentRef
from zenpref.reward_service.label_store import LabelStore


def query(i, round_=0):
    return Query(f"r{round_}-{i}", round_, SegmentRef("a/0/0", i, 4), SegmentRef("a/0/1", i, 4))


def test_labels_survive_reopening_the_sqlite_file(tmp_path):
    path = tmp_path / "labels.sqlite"
    store = LabelStore(path)
    rng = np.random.default_rng(0)
    segs = [
        (rng.normal(size=(4, 5)).astype(np.float32), rng.normal(size=(4, 5)).astype(np.float32))
        for _ in range(3)
    ]
    labels = [1.0, None, 0.5]
    for i, ((a, b), y) in enumerate(zip(segs, labels, strict=True)):
        assert store.add(query(i), Answer(f"r0-{i}", y, "scripted:oracle", 1.0), a, b)
    store.close()

    reopened = LabelStore(path)
    loaded = reopened.load()
    assert loaded.queries == 3 and loaded.skipped == 1
    assert loaded.label.tolist() == [1.0, 0.5]
    assert np.array_equal(loaded.sa0[0], segs[0][0]) and np.array_equal(loaded.sa1[1], segs[2][1])
    assert reopened.answered_in(0) == 3 and reopened.closed_rounds() == 0
    reopened.close()

    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        teacher = db.execute("SELECT teacher FROM labels LIMIT 1").fetchone()[0]
        assert teacher == "scripted:oracle"


def test_a_duplicate_answer_is_not_stored_twice(tmp_path):
    store = LabelStore(tmp_path / "labels.sqlite")
    seg = np.zeros((4, 5), np.float32)
    assert store.add(query(0), Answer("r0-0", 1.0, "t", 1.0), seg, seg)
    assert not store.add(query(0), Answer("r0-0", 0.0, "t", 2.0), seg, seg)
    assert store.count() == (1, 0)
    assert store.load().label.tolist() == [1.0]


def test_heldout_labels_are_kept_apart_from_training_labels(tmp_path):
    store = LabelStore(tmp_path / "labels.sqlite")
    seg = np.zeros((4, 5), np.float32)
    store.add(query(0), Answer("r0-0", 1.0, "t", 1.0), seg, seg, purpose="heldout")
    assert store.load().queries == 0
    assert store.load("heldout").queries == 1
