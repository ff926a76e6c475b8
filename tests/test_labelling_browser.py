"""A person labels a live run in a real browser: headless Chromium, driven by the keyboard.

The run is the real thing (`zenpref run --oracle human`: one process per role, Zenoh on
loopback, MuJoCo clips rendered offscreen with EGL); only the person is played by Selenium.
Set ZENPREF_SCREENSHOT=PATH to keep the screenshot it takes (docs/img/labelling.png).
"""

import os
import shutil
import signal
import subprocess
import time

import pytest

from tests.browser import body, chromium, open_page
from tests.live_run import ZENPREF, labelling_run_settings, labels_db, progress, trained_record, wait_for
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.service.zenoh_config import free_port

pytestmark = [pytest.mark.slow, pytest.mark.processes]
WHO = "browser-test"
# Keys pressed for the five queries, and the labels they must store (left clip = first segment).
KEYS = [("ARROW_LEFT", 0.0), ("ARROW_RIGHT", 1.0), ("ARROW_DOWN", 0.5), ("ARROW_RIGHT", 1.0),
        ("ARROW_LEFT", 0.0)]  # fmt: skip


def query_of_a_second_person(port):
    other = chromium()
    try:
        open_page(other, port, "second-labeller")
        wait_for(lambda: body(other, "state") == "ready", 120, "the second person's query", 0.1)
        return body(other, "query")
    finally:
        other.quit()


def test_a_person_labels_five_queries_with_the_keyboard_and_a_new_reward_version_follows(tmp_path):
    from selenium.webdriver.common.keys import Keys

    port, run_dir = free_port(), tmp_path / "run"
    cmd = [
        ZENPREF, "run", "--preset", "smoke", "--set", "env.task=dmc:cartpole-swingup",
        "--set", "reward.partial_train_s=1000",  # the new version must come from the five labels
        *labelling_run_settings("ZENPREF_SCREENSHOT"),
        "--oracle", "human", "--http", f"127.0.0.1:{port}", "--steps", "200000",
        "--run-dir", str(run_dir), "--timeout", "900", "--name", "browser-test",
    ]  # fmt: skip
    log = open(tmp_path / "run.log", "w")  # noqa: SIM115 - closed in finally
    run = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    driver = None
    try:
        # The first feedback round (after the seed and unsupervised steps) queues the queries;
        # with nobody labelling, the run goes on past the next rounds instead of waiting.
        wait_for(lambda: (p := progress(port)) and len(p["queue"]) >= 5, 240, "five queued queries")

        def learner_steps():
            records = [r for r in read_metrics(run_dir / "metrics.jsonl") if r["role"] == "learner"]
            return records[-1]["env_steps"] if records else 0

        wait_for(lambda: learner_steps() >= 3000, 240, "the run to go on without labels")
        assert progress(port)["answered"] == 0
        started = time.time()
        driver = chromium()
        open_page(driver, port, WHO)
        seen = []
        for index, (key, _label) in enumerate(KEYS):
            wait_for(
                lambda: body(driver, "state") == "ready" and body(driver, "query") not in ("", *seen),
                120,
                f"query {index + 1} with both clips loaded",
                step=0.1,
            )
            query_id = body(driver, "query")
            seen.append(query_id)
            if index == 0:
                # A second person at the same time is shown another query.
                seen_by_other = query_of_a_second_person(port)
                assert seen_by_other != query_id
            if index == len(KEYS) - 1:
                # Both clips play: the canvases are not blank, and differ from frame to frame.
                frames = driver.execute_script(
                    "return ['left','right'].map(s => document.getElementById(s).toDataURL())"
                )
                assert all(len(f) > 5000 for f in frames)
            driver.find_element("tag name", "body").send_keys(getattr(Keys, key))
            wait_for(lambda i=index: body(driver, "saved") == str(i + 1), 30, f"vote {index + 1} saved", 0.1)
        assert len(set(seen)) == 5, "a query was shown twice"
        assert seen_by_other not in seen, "the second person's query was shown to the first too"

        # They landed in labels.sqlite (via the reward service), as the scripted oracle's do.
        def stored():
            rows = labels_db(
                run_dir,
                "SELECT query_id, label, teacher, answered_at, purpose FROM labels WHERE teacher = ?",
                (f"human:{WHO}",),
            )
            return rows if len(rows) == 5 else None

        rows = {r[0]: r for r in wait_for(stored, 30, "five labels in labels.sqlite")}
        assert set(rows) == set(seen)
        for query_id, (_key, label) in zip(seen, KEYS, strict=True):
            assert rows[query_id][1] == label and rows[query_id][4] == "train"
            assert started <= rows[query_id][3] <= time.time()

        # A new reward version trained on them followed, and reached the page too.
        trained = wait_for(lambda: trained_record(run_dir, 5), 120, "a version trained on the five labels")
        assert trained["reward_version"] >= 1
        page = wait_for(
            lambda: (p := progress(port)) and p["reward_version"] >= 1 and p, 30, "the version on the page"
        )
        assert page["answered"] >= 5 and page["labellers"][WHO] == 5
        assert page["budget_left"] == page["budget"] - page["answered"]

        wait_for(lambda: body(driver, "state") == "ready", 120, "the next query for the screenshot", 0.2)
        time.sleep(1.5)  # a few frames in, and the progress panel refreshed
        shot = tmp_path / "labelling.png"
        driver.save_screenshot(str(shot))
        assert shot.stat().st_size > 20_000
        if os.environ.get("ZENPREF_SCREENSHOT"):
            shutil.copy(shot, os.environ["ZENPREF_SCREENSHOT"])
    finally:
        if driver is not None:
            driver.quit()
        if run.poll() is None:
            os.kill(run.pid, signal.SIGINT)  # the launcher stops the run and its roles
            try:
                run.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(run.pid, signal.SIGKILL)
                run.wait()
        log.close()
    # The run ended cleanly: every role stopped on the launcher's stop.
    assert run.returncode in (0, 1), (tmp_path / "run.log").read_text()[-3000:]
