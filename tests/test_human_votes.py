"""Two people per query, through the labelling page's real HTTP API, on a live run: every vote
the page calls saved reaches labels.sqlite (a soft label, each person's vote beside it) and a
reward version trained on them follows."""

import time

import pytest

from tests.live_run import (
    LiveRun,
    http_json,
    labelling_run_settings,
    labels_db,
    progress,
    trained_record,
    wait_for,
)
from zenpref.common.service.zenoh_config import free_port

pytestmark = [pytest.mark.slow, pytest.mark.processes]
QUERIES = 6
# What each of the two people answers to the n-th query they are shown (left = first segment).
CHOICES = {
    "a": ["left", "right", "right", "equal", "left", "skip"],
    "b": ["left", "left", "equal", "right", "skip", "skip"],
}
LABELS = {"left": 0.0, "right": 1.0, "equal": 0.5, "skip": None}


def test_two_people_per_query_every_saved_vote_reaches_training(tmp_path):
    port, run_dir = free_port(), tmp_path / "run"
    run = LiveRun(
        [
            "--preset", "smoke", "--set", "env.task=dmc:cartpole-swingup",
            "--set", "oracle.human_labels_per_query=2",
            "--set", "reward.partial_train_s=1000",  # the new version must come from these labels
            *labelling_run_settings("ZENPREF_SCREENSHOT"),
            "--oracle", "human", "--http", f"127.0.0.1:{port}", "--steps", "200000",
            "--run-dir", str(run_dir), "--timeout", "900", "--name", "two-people",
        ],
        tmp_path / "run.log",
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for(lambda: (p := progress(port)) and len(p["queue"]) >= QUERIES, 240, "queued queries")
        started = time.time()
        votes: dict[str, dict[str, str]] = {}  # query id -> person -> choice
        shown = {"a": 0, "b": 0}
        while sum(len(v) == 2 for v in votes.values()) < QUERIES:
            for who in ("a", "b"):
                query = http_json(f"{base}/api/next?who={who}")["query"]
                assert query is not None, "the queue ran dry"
                choice = CHOICES[who][shown[who] % QUERIES]
                saved = http_json(f"{base}/api/label", {"id": query["id"], "who": who, "choice": choice})
                assert saved and saved["saved"], saved
                assert who not in votes.get(query["id"], {}), "a person was shown a query twice"
                votes.setdefault(query["id"], {})[who] = choice
                shown[who] += 1
        both = {q: v for q, v in votes.items() if len(v) == 2}

        def stored():
            rows = labels_db(
                run_dir,
                "SELECT query_id, label, teacher, answered_at FROM labels WHERE teacher LIKE 'human:%'",
            )
            return rows if {r[0] for r in rows} >= set(both) else None

        labels = wait_for(stored, 60, "every two-person query in labels.sqlite")
        cast = labels_db(run_dir, "SELECT query_id, labeller, label FROM votes")
        labels = {r[0]: r for r in labels}
        for query_id, people in both.items():
            given = [LABELS[c] for c in people.values() if LABELS[c] is not None]
            want = sum(given) / len(given) if given else None
            if want is None:
                assert labels[query_id][1] is None, "both skipped: a skip"
            else:
                assert labels[query_id][1] == pytest.approx(want), "the label is the mean of the votes"
            assert labels[query_id][2] == "human:a+b"
            assert started <= labels[query_id][3] <= time.time()
            kept = {who: label for q, who, label in cast if q == query_id}
            assert kept == {who: LABELS[c] for who, c in people.items()}, "a person's vote was not kept"
        soft = [q for q in both if labels[q][1] not in (None, 0.0, 0.5, 1.0)]
        assert soft, "the choices were meant to give soft labels (e.g. 0.75)"

        trained = wait_for(lambda: trained_record(run_dir, 5), 120, "a reward version trained on them")
        assert trained["reward_version"] >= 1
        page = progress(port)
        assert page["answered"] == len(both) and page["votes"] == sum(len(v) for v in votes.values())
        assert page["refused"] == {}
        assert page["budget_left"] == page["budget"] - page["answered"]
        print(f"\nFIGURES two people: {page['votes']} votes saved, {len(both)} queries answered, "
              f"{len(labels)} human rows in labels.sqlite, {len(soft)} soft labels")  # fmt: skip
    finally:
        code = run.stop()
    assert code in (0, 1), run.tail()
