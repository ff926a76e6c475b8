"""People who label well, on a live run through real browsers: undo before and after the reward
service has the answer, agreement and Cohen's kappa checked by hand, gold checks, and a
labeller whose gold accuracy marks their votes, which the reward service leaves out.

One `zenpref run --oracle human` (every role its own process, Zenoh on loopback, clips
rendered offscreen), two people per query, half of what each person sees gold pairs. Three
people are played by Selenium in headless Chromium: ann and bob label the same ten queries in
step, ann mistypes twice and takes it back; then eve answers every gold pair wrong. The gold
pairs' true answers are read from the oracle's journal: the scripted people know them, the
reward service never does. Set ZENPREF_SCREENSHOT=PATH to keep the page's screenshot
(docs/img/labelling-quality.png) and run with -s to see the figures and labels.sqlite's rows.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import sqlite3
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.browser import Labeller
from tests.live_run import ZENPREF, LiveRun, labelling_run_settings, labels_db, progress, wait_for
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.service.zenoh_config import free_port
from zenpref.oracle.gold import GOLD_MIN_ASKED

pytestmark = [pytest.mark.slow, pytest.mark.processes]
LABELS = {"left": 0.0, "right": 1.0, "equal": 0.5}
# What ann and bob answer to the n-th real query (both see the same ones, in the same order).
ANN = ["left", "right", "left", "left", "right", "equal", "left", "right", "right", "left"]
BOB = ["left", "right", "right", "left", "right", "equal", "left", "left", "right", "left"]
# By hand: they agree on 8 of the 10 (all but the 3rd and the 8th): 0.8. Ann said left 5
# times, right 4, equal 1; bob the same 5, 4, 1; chance agreement (5*5 + 4*4 + 1*1) / 100
# = 0.42, so kappa = (0.8 - 0.42) / (1 - 0.42) = 19/29.
AGREEMENT, KAPPA = 0.8, 19 / 29
MISTYPED = {2: "right", 9: "equal"}  # ann's first key for her 3rd and 10th real query
ANN_WRONG_GOLD = 3  # ann answers her 4th gold pair wrong: 9 right of 10
QUERIES = 10


@dataclass
class Person:
    """A scripted labeller at the page, and what they answered."""

    page: Labeller
    real: list[str] = field(default_factory=list)
    gold: list[str] = field(default_factory=list)


def journal(run_dir: Path, sql: str, args: tuple = ()) -> list:
    with sqlite3.connect(f"file:{run_dir / 'human_votes.sqlite'}?mode=ro", uri=True) as db:
        return db.execute(sql, args).fetchall()


def gold_truth(run_dir: Path, query_id: str) -> float | None:
    rows = journal(run_dir, "SELECT truth FROM gold WHERE query_id = ?", (query_id,))
    return rows[0][0] if rows else None


def answer_gold(person: Person, query_id: str, truth: float, right: bool) -> None:
    correct = "right" if truth == 1.0 else "left"
    person.page.press(correct if right else {"left": "right", "right": "left"}[correct])
    person.gold.append(query_id)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("quality")
    port, run_dir = free_port(), tmp / "run"
    run = LiveRun(
        [
            "--preset", "smoke", "--set", "env.task=dmc:cartpole-swingup",
            "--set", "oracle.human_labels_per_query=2", "--set", "oracle.human_gold_share=0.5",
            "--set", "oracle.human_gold_min=0.7", "--set", "oracle.human_drop_marked=true",
            *labelling_run_settings("ZENPREF_SCREENSHOT"), "--set", "reward.partial_train_s=2",
            "--oracle", "human", "--http", f"127.0.0.1:{port}", "--steps", "200000",
            "--run-dir", str(run_dir), "--timeout", "900", "--name", "quality",
        ],
        tmp / "run.log",
    )  # fmt: skip
    try:
        # Enough queued for ten shared queries, and finished episodes to cut gold pairs from.
        wait_for(lambda: (p := progress(port)) and len(p["queue"]) >= QUERIES + 2, 240, "queued queries")

        def env_steps():
            records = [r for r in read_metrics(run_dir / "metrics.jsonl") if r["role"] == "learner"]
            return records[-1]["env_steps"] if records else 0

        wait_for(lambda: env_steps() >= 2500, 240, "finished episodes for gold pairs")
        yield port, run_dir, run
    finally:
        code = run.stop()
        assert code in (0, 1), run.tail()


def test_undo_agreement_gold_and_marked_votes_on_the_page(live):
    port, run_dir, run = live
    ann, bob = Person(Labeller(port, "ann")), Person(Labeller(port, "bob"))
    eve = None
    try:
        # --- ann and bob label the same ten queries in step; ann takes back a mistyped key
        # while the query still waits for bob (it just goes back to the queue) ---
        while len(ann.real) < QUERIES or len(ann.gold) < QUERIES:
            for person, choices in ((ann, ANN), (bob, BOB)):
                if person is bob and len(bob.real) == QUERIES:
                    continue
                query_id = person.page.shown()
                if (truth := gold_truth(run_dir, query_id)) is not None:
                    answer_gold(person, query_id, truth, person is bob or len(ann.gold) != ANN_WRONG_GOLD)
                    continue
                index = len(person.real)
                if person is ann and index == 2:
                    person.page.press(MISTYPED[index])
                    person.page.press("undo")
                    assert person.page.shown() == query_id, "the query taken back is shown again"
                # Ann's 10th: mistyped, taken back only once the reward service has it (below).
                person.page.press(MISTYPED[9] if person is ann and index == 9 else choices[index])
                person.real.append(query_id)
        assert ann.real == bob.real, "ann and bob were to label the same queries in the same order"
        before = ann.real[2]
        assert journal(run_dir, "SELECT delivered FROM undone WHERE query_id = ? AND labeller = 'ann'",
                       (before,)) == [(0,)]  # fmt: skip

        # --- after the reward service stored ann's 10th answer (mistyped), she takes back her
        # last two answers (a gold pair and that one) and answers again: a correction ---
        after = ann.real[-1]
        wait_for(lambda: labels_db(run_dir, "SELECT 1 FROM labels WHERE query_id = ?", (after,)), 30,
                 "ann's 10th answer in labels.sqlite")  # fmt: skip
        last_gold = ann.gold[-1]
        ann.page.press("undo")
        assert ann.page.shown() == last_gold, "what was taken back is shown again"
        ann.page.press("undo")
        assert ann.page.shown() == after, "the last taken back first: the reopened query"
        ann.page.press(ANN[-1])
        assert ann.page.shown() == last_gold, "then the gold pair taken back before it"
        answer_gold(ann, last_gold, gold_truth(run_dir, last_gold), right=True)
        ann.gold.pop()  # the same pair, answered again

        def corrected():
            sql = "SELECT label, teacher, answered_at FROM labels WHERE query_id = ?"
            rows = labels_db(run_dir, sql, (after,))
            return rows if rows and rows[0][0] == np.mean([LABELS[ANN[-1]], LABELS[BOB[-1]]]) else None

        (label, teacher, answered_at), *_ = wait_for(corrected, 30, "the corrected label in labels.sqlite")
        old = labels_db(run_dir, "SELECT label, teacher, answered_at, superseded_at FROM superseded "
                        "WHERE query_id = ?", (after,))  # fmt: skip
        assert len(old) == 1 and old[0][0] == np.mean([LABELS[MISTYPED[9]], LABELS[BOB[-1]]])
        assert old[0][2] < answered_at <= old[0][3], "superseded when the new vote came, after the old"
        assert labels_db(run_dir, "SELECT COUNT(*) FROM superseded WHERE query_id = ?", (before,)) == [(0,)]
        votes = dict(labels_db(run_dir, "SELECT labeller, label FROM votes WHERE query_id = ?", (after,)))
        assert votes == {"ann": LABELS[ANN[-1]], "bob": LABELS[BOB[-1]]}
        for query_id, a, b in zip(ann.real, ANN, BOB, strict=True):
            (stored,) = labels_db(run_dir, "SELECT label FROM labels WHERE query_id = ?", (query_id,))
            assert stored[0] == np.mean([LABELS[a], LABELS[b]])

        # It trains on the corrected set at its next training, and counts the query once.
        def trained_after():
            return [
                r for r in read_metrics(run_dir / "metrics.jsonl")
                if r["role"] == "reward" and r.get("reward/accuracy") is not None and r["time"] > old[0][3]
            ]  # fmt: skip

        wait_for(trained_after, 60, "a reward version trained after the correction")

        def counted_once():
            page = progress(port)
            (stored,) = labels_db(run_dir, "SELECT COUNT(*) FROM labels WHERE teacher LIKE 'human:%'")
            return page if page["answered"] == stored[0] else None

        page = wait_for(counted_once, 10, "the page's count of answered queries to match labels.sqlite")
        assert page["budget_left"] == page["budget"] - page["answered"]

        # --- agreement and kappa, as worked out by hand above; gold: ann 9 of 10 ---
        assert page["agreement"]["ann"] == pytest.approx(AGREEMENT)
        assert page["agreement"]["bob"] == pytest.approx(AGREEMENT)
        assert page["agreement"]["kappa"] == {"ann+bob": pytest.approx(KAPPA)}
        assert {k: page["gold"]["ann"][k] for k in ("asked", "correct")} == {"asked": QUERIES, "correct": 9}
        assert page["gold"]["bob"]["asked"] == page["gold"]["bob"]["correct"] >= QUERIES - 1
        assert not page["gold"]["ann"]["marked"]
        ann.page.quit()

        # --- eve answers every gold pair wrong: marked; her votes stay, the labels leave them out ---
        eve = Person(Labeller(port, "eve"))
        bob_votes: set[str] = set()
        for _turn in range(60):
            if len(eve.gold) >= GOLD_MIN_ASKED + 1 and len(set(eve.real) & bob_votes) >= 3:
                break
            for person, choice in ((eve, "left"), (bob, "right")):
                query_id = person.page.shown()
                if (truth := gold_truth(run_dir, query_id)) is not None:
                    answer_gold(person, query_id, truth, right=person is bob)
                    continue
                person.page.press(choice)
                person.real.append(query_id)
                if person is bob:
                    bob_votes.add(query_id)
        shared = set(eve.real) & bob_votes
        assert len(shared) >= 3, "eve and bob were to share some queries"

        def marked_and_left_out():
            rows = labels_db(
                run_dir,
                "SELECT l.query_id, l.label, v.label, v.marked FROM labels l JOIN votes v USING (query_id) "
                f"WHERE v.labeller = 'eve' AND l.query_id IN ({','.join('?' * len(shared))})",
                tuple(shared),
            )
            left_out = all(marked == 1 and label == 1.0 for _q, label, _v, marked in rows)
            return rows if len(rows) == len(shared) and left_out else None

        rows = wait_for(marked_and_left_out, 60, "eve's votes marked and left out of the labels")
        assert all(vote == 0.0 for _q, _l, vote, _m in rows), "her votes themselves are kept"
        assert not labels_db(run_dir, "SELECT 1 FROM votes WHERE labeller != 'eve' AND marked = 1")
        page = progress(port)
        assert page["gold"]["eve"]["correct"] == 0 and page["gold"]["eve"]["marked"]
        wait_for(lambda: eve.page.driver.find_element("id", "warning").is_displayed(), 10, "eve's warning")
        # The truth boundary: no gold pair ever reached the reward service.
        gold_ids = {q for (q,) in journal(run_dir, "SELECT query_id FROM gold")}
        assert not gold_ids & {q for (q,) in labels_db(run_dir, "SELECT query_id FROM labels")}

        shot = run_dir.parent / "labelling-quality.png"
        eve.page.driver.set_window_size(1400, 1100)  # the side panel down to the gold checks
        eve.page.shown()
        screen = eve.page.driver
        wait_for(lambda: screen.find_element("id", "gold").text.count("\n") >= 2, 10, "the gold panel")
        assert not screen.find_element("id", "intro").is_displayed(), "read once, then out of the way"
        eve.page.driver.save_screenshot(str(shot))
        if os.environ.get("ZENPREF_SCREENSHOT"):
            shutil.copy(shot, os.environ["ZENPREF_SCREENSHOT"])

        # --- the same figures in `zenpref status`, and recomputed from `labels export` ---
        endpoint = re.search(r"role processes on (\S+);", run.log_path.read_text()).group(1)
        status = subprocess.run(
            [ZENPREF, "status", "--connect", endpoint, "--run", "quality", "--seconds", "3"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert f"agreement ann {AGREEMENT:.2f}" in status.stdout, status.stdout + status.stderr
        assert f"kappa ann+bob {KAPPA:.2f}" in status.stdout and "gold ann 9/10" in status.stdout
        assert re.search(r"gold eve 0/\d+ MARKED", status.stdout)
        export = run_dir.parent / "labels.h5"
        subprocess.run([ZENPREF, "labels", "export", str(run_dir), str(export), "--no-episodes"], check=True,
                       capture_output=True, timeout=120)  # fmt: skip
        assert recompute_agreement(export, "ann") == pytest.approx(AGREEMENT)
        with h5py.File(export) as f:
            assert after in set(f["superseded/query_id"].asstr()[()])

        print(f"\nFIGURES labelling quality: agreement {json.dumps(page['agreement'])}; "
              f"gold {json.dumps(page['gold'])}\n{status.stdout}")  # fmt: skip
        print("labels.sqlite after the undo of", after)
        row = "SELECT query_id, label, teacher, answered_at, stored_at FROM labels WHERE query_id = ?"
        print(" labels:    ", labels_db(run_dir, row, (after,)))
        print(" superseded:", labels_db(run_dir, "SELECT * FROM superseded WHERE query_id = ?", (after,)))
        print(" votes:     ", labels_db(run_dir, "SELECT * FROM votes WHERE query_id = ?", (after,)))
    finally:
        for person in (ann, bob, eve):
            if person is not None:
                with contextlib.suppress(Exception):  # ann's browser was closed already
                    person.page.quit()


def recompute_agreement(path: Path, who: str) -> float:
    """docs/formats.md's recipe: pairs of votes on one query, skips left out."""
    with h5py.File(path) as f:
        v = f["votes"]
        votes = list(zip(v["query_id"].asstr()[()], v["labeller"].asstr()[()], v["label"][()], strict=True))
    by_query: dict[str, dict[str, float]] = {}
    for query_id, labeller, label in votes:
        if not np.isnan(label):
            by_query.setdefault(query_id, {})[labeller] = label
    same = [mine == other for q in by_query.values() if (mine := q.get(who)) is not None
            for name, other in q.items() if name != who]  # fmt: skip
    return sum(same) / len(same)
