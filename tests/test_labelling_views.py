"""The page's rating and ranking views in headless Chromium, end to end: a real run
(`zenpref run --oracle human --set reward.feedback=rating|ranking`: one process per role, Zenoh
on loopback, MuJoCo clips rendered with EGL) asks them, a person rates clips with the keys
1..K and orders four clips by keyboard and by dragging, and the reward service stores them,
turns each ranking of 4 into its 6 pairwise facts and trains a new version on them. Only the
person is played, by Selenium. Set ZENPREF_SCREENSHOT_DIR to keep the screenshots
(docs/img/labelling-rating.png, docs/img/labelling-ranking.png)."""

from __future__ import annotations

import itertools
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.browser import Labeller, body
from tests.live_run import LiveRun, labelling_run_settings, labels_db, progress, trained_record, wait_for
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.service.zenoh_config import free_port
from zenpref.reward_service.clip_sets import ranking_facts
from zenpref.reward_service.label_store import LabelReader

pytestmark = [pytest.mark.slow, pytest.mark.processes]
ENTER = "\ue007"


@pytest.fixture
def live(tmp_path) -> Iterator:
    """`start(kind, labels)`: a run asking `kind` whose reward service trains a new version once
    `labels` answers have come in, and the person at its page."""
    runs: list[LiveRun] = []
    people: list[Labeller] = []

    def start(kind: str, labels: int) -> tuple[LiveRun, int, Path]:
        port, run_dir = free_port(), tmp_path / "run"
        args = [
            "--preset", "smoke", "--set", "env.task=dmc:cartpole-swingup", "--set", f"reward.feedback={kind}",
            "--set", f"reward.partial_train_labels={labels}",
            "--set", "reward.partial_train_s=1000",  # the new version must come from these answers
            *labelling_run_settings("ZENPREF_SCREENSHOT_DIR"),
            "--oracle", "human", "--http", f"127.0.0.1:{port}", "--steps", "200000",
            "--run-dir", str(run_dir), "--timeout", "900", "--name", f"{kind}-test",
        ]  # fmt: skip
        runs.append(LiveRun(args, tmp_path / "run.log"))
        wait_for(lambda: (p := progress(port)) and len(p["queue"]) >= labels, 300, f"{labels} queued {kind}s")
        return runs[-1], port, run_dir

    def person(port: int) -> Labeller:
        people.append(Labeller(port, "ann"))
        return people[-1]

    yield start, person
    for one in people:
        one.quit()
    for run in runs:
        code = run.stop()
        assert code in (0, 1), run.tail()  # every role stopped on the launcher's stop


def press(person: Labeller, keys: str, saves: bool = True) -> None:
    before = int(body(person.driver, "saved"))
    person.driver.find_element("tag name", "body").send_keys(keys)
    if saves:
        wait_for(lambda: int(body(person.driver, "saved")) == before + 1, 30, f"{keys!r} saved", 0.1)


def screenshot(person: Labeller, name: str, tmp_path: Path) -> None:
    time.sleep(1.5)  # a few frames in, and the progress panel refreshed
    shot = tmp_path / name
    person.driver.save_screenshot(str(shot))
    assert shot.stat().st_size > 20_000
    if os.environ.get("ZENPREF_SCREENSHOT_DIR"):
        shutil.copy(shot, Path(os.environ["ZENPREF_SCREENSHOT_DIR"]) / name)


def stored(run_dir: Path, kind: str, count: int) -> dict | None:
    """The person's answers of `kind` in labels.sqlite (via the reward service): query -> (label, ranking)."""
    rows = labels_db(
        run_dir,
        "SELECT query_id, label, ranking FROM labels WHERE teacher = 'human:ann' AND kind = ? "
        "AND purpose = 'train'",
        (kind,),
    )
    return {q: (label, ranking) for q, label, ranking in rows} if len(rows) == count else None


def superseded(run_dir: Path, query_id: str) -> list[tuple]:
    """(label, ranking) of the answers to `query_id` that a later one replaced, oldest first."""
    sql = "SELECT label, ranking FROM superseded WHERE query_id = ? ORDER BY rowid"
    return labels_db(run_dir, sql, (query_id,))


def reward_heartbeat(run_dir: Path, field: str, value: int) -> dict | None:
    """The reward service's latest record of `field`, once it reads `value`."""
    records = [r for r in read_metrics(run_dir / "metrics.jsonl") if r["role"] == "reward" and field in r]
    return records[-1] if records and records[-1][field] == value else None


def test_a_person_rates_three_clips_with_the_keys_1_to_k_and_a_version_trains_on_them(live, tmp_path):
    start, person = live
    run, port, run_dir = start("rating", 3)
    ann = person(port)
    first = ann.shown()
    driver = ann.driver
    assert body(driver, "kind") == "rating"
    buttons = [b.text for b in driver.find_elements("css selector", "#rating-buttons button")]
    # K = 4 classes (the run's reward.rating_classes), named, lowest first, and a skip
    assert buttons == ["very bad 1", "bad 2", "good 3", "very good 4", "Can't tell, skip S"]
    assert driver.execute_script("return document.querySelectorAll('#multi-clips canvas').length") == 1
    assert not driver.find_element("id", "pair-clips").is_displayed()
    assert not driver.find_element("id", "ranking-buttons").is_displayed()
    screenshot(ann, "labelling-rating.png", tmp_path)
    press(ann, "3")
    second = ann.shown()
    press(ann, "1")
    third = ann.shown()
    press(ann, "5", saves=False)  # no fifth class: nothing is sent
    assert body(driver, "query") == third and body(driver, "saved") == "2"
    press(ann, "4")

    # Stored by the reward service as ratings (class index, lowest 0), counted one clip each.
    rows = wait_for(lambda: stored(run_dir, "rating", 3), 60, "three ratings in labels.sqlite")
    assert rows == {first: (2.0, None), second: (0.0, None), third: (3.0, None)}
    wait_for(lambda: reward_heartbeat(run_dir, "reward/ratings", 3), 60, "the reward service's three ratings")
    page = wait_for(lambda: (p := progress(port)) and p["answered"] == 3 and p, 30, "3 answers on the page")
    assert (page["budget_counts"], page["budget_left"]) == ("queries", page["budget"] - 3)
    # A new version trained on them with rating-based RL's loss.
    trained = wait_for(lambda: trained_record(run_dir, 3), 180, "a version trained on the three ratings")
    assert trained["reward_version"] >= 1 and np.isfinite(trained["reward/rating_loss"])
    assert "reward/ce_loss" not in trained  # ratings alone: no pairs to train on

    # Backspace takes the last rating back after the reward service stored it: the clip is shown
    # again, rated anew, and the new class replaces the old one, which moves to `superseded`.
    ann.press("undo")
    assert ann.shown() == third, "the rating taken back is shown again"
    press(ann, "2")
    rows = wait_for(lambda: (r := stored(run_dir, "rating", 3)) and r[third] == (1.0, None) and r, 60,
                    "the corrected rating in labels.sqlite")  # fmt: skip
    assert rows[first] == (2.0, None) and rows[second] == (0.0, None)
    assert superseded(run_dir, third) == [(3.0, None)]


def test_a_person_orders_four_clips_and_the_reward_service_has_their_six_pairwise_facts(live, tmp_path):
    start, person = live
    run, port, run_dir = start("ranking", 2)
    ann = person(port)
    first = ann.shown()
    driver = ann.driver
    assert body(driver, "kind") == "ranking"
    assert driver.execute_script("return document.querySelectorAll('#multi-clips canvas').length") == 4
    assert not driver.find_element("id", "pair-clips").is_displayed()
    assert driver.find_element("id", "save-order").is_displayed()
    press(ann, "2", saves=False)
    press(ann, "4", saves=False)
    assert (body(driver, "order"), body(driver, "picked")) == ("1,3,0,2", "2")
    screenshot(ann, "labelling-ranking.png", tmp_path)
    press(ann, "1", saves=False)  # the third pick places the last clip too
    assert (body(driver, "order"), body(driver, "picked")) == ("1,3,0,2", "4")
    press(ann, ENTER)  # Enter saves the order

    # One ranking of 4 clips: the reward service holds its 4 * 3 / 2 = 6 pairwise facts.
    wait_for(lambda: reward_heartbeat(run_dir, "reward/ranking_facts", 6), 60, "the ranking's six facts")
    # The budget counts a ranking's clips (reward.ranking_budget=clips), and the page says so.
    page = wait_for(lambda: (p := progress(port)) and p["answered"] == 1 and p, 30, "one answer on the page")
    assert (page["budget_counts"], page["budget_left"]) == ("clips", page["budget"] - 4)
    assert "in clips shown" in driver.find_element("id", "budget-counts").text

    second = ann.shown()
    # Drag clip 4 onto clip 1: it goes before it. The page's own drop handler, fed a real drag's data.
    driver.execute_script(
        """const data = new DataTransfer();
        const from = document.querySelector('[data-clip="3"]');
        const to = document.querySelector('[data-clip="0"]');
        from.dispatchEvent(new DragEvent('dragstart', {dataTransfer: data, bubbles: true}));
        to.dispatchEvent(new DragEvent('drop', {dataTransfer: data, bubbles: true}));"""
    )
    assert body(driver, "order") == "3,0,1,2"
    press(ann, ENTER)
    wait_for(lambda: reward_heartbeat(run_dir, "reward/ranking_facts", 12), 60, "both rankings' facts")

    rows = wait_for(lambda: stored(run_dir, "ranking", 2), 60, "two rankings in labels.sqlite")
    assert {q: ranking for q, (_, ranking) in rows.items()} == {first: "[1, 3, 0, 2]", second: "[3, 0, 1, 2]"}
    # Backspace takes the second ranking back: its clips are shown again, put in another order,
    # and the new order replaces the old, which moves to `superseded`.
    ann.press("undo")
    assert ann.shown() == second, "the ranking taken back is shown again"
    for key in "123":  # the third pick places the last clip too
        press(ann, key, saves=False)
    assert body(driver, "order") == "0,1,2,3"
    press(ann, ENTER)
    rows = wait_for(lambda: (r := stored(run_dir, "ranking", 2)) and r[second][1] == "[0, 1, 2, 3]" and r, 60,
                    "the corrected ranking in labels.sqlite")  # fmt: skip
    assert rows[first][1] == "[1, 3, 0, 2]"
    assert [ranking for _, ranking in superseded(run_dir, second)] == ["[3, 0, 1, 2]"]
    # The facts are the order's: every clip better than each one placed after it.
    with LabelReader(run_dir / "labels.sqlite") as reader:
        clips = {(c.query_id, c.position): c.sa for c in reader.clips()}
        ranked = reader.load_rankings()[4]
    better, worse, label = ranking_facts(ranked[:1])
    order = (1, 3, 0, 2)
    pairs = itertools.combinations(range(4), 2)
    expected = [(clips[first, order[i]], clips[first, order[j]]) for i, j in pairs]
    assert len(label) == 6 and set(label.tolist()) == {0.0}  # 0.0: the first (better) preferred
    for fact, (b, w) in enumerate(expected):
        assert np.array_equal(better[fact], b) and np.array_equal(worse[fact], w)

    # A new version trained on the rankings' Plackett-Luce likelihood.
    trained = wait_for(lambda: trained_record(run_dir, 2), 180, "a version trained on the two rankings")
    assert trained["reward_version"] >= 1 and np.isfinite(trained["reward/ranking_loss"])
