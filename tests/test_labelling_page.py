"""The labelling page's server over real HTTP, with real MuJoCo clips: who sees which query,
which votes it takes, the token, and votes surviving a killed oracle."""

import io
import json
import signal
import subprocess
import sys
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from PIL import Image

from zenpref.oracle.web_settings import WebError, WebSettings

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "a-token-of-enough-length"


class Page:
    """One host process serving the page; `get`/`vote` speak HTTP to it."""

    def __init__(self, run_dir: Path, token: str | None = None, queries: int = 4) -> None:
        args = [sys.executable, "-m", "tests.labelling_page_host", str(run_dir), token or "-", str(queries)]
        self.proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        assert line, "the page host did not start"
        self.base = f"http://127.0.0.1:{json.loads(line)['port']}"

    def request(self, path: str, data: dict | None = None, headers: dict | None = None) -> tuple:
        body = None if data is None else json.dumps(data).encode()
        req = urllib.request.Request(self.base + path, data=body, headers=headers or {})
        try:
            with urllib.request.urlopen(req, timeout=120) as response:
                return response.status, response.read(), dict(response.headers)
        except urllib.error.HTTPError as err:
            return err.code, err.read(), dict(err.headers)

    def get(self, path: str, **headers: str) -> dict:
        status, body, _ = self.request(path, headers=headers)
        assert status == 200, body
        return json.loads(body)

    def vote(self, query_id: str, who: str, choice: str, **headers: str) -> tuple[int, dict]:
        headers = {"Content-Type": "application/json", "X-Zenpref": "1"} | headers
        status, body, _ = self.request("/api/label", {"id": query_id, "who": who, "choice": choice}, headers)
        return status, json.loads(body)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()


@pytest.fixture
def page(tmp_path):
    served = Page(tmp_path)
    yield served
    served.kill()


def test_two_people_see_different_queries_with_both_clips_rendered_alike(page):
    alice = page.get("/api/next?who=alice")["query"]
    bob = page.get("/api/next?who=bob")["query"]
    assert alice["id"] != bob["id"]
    assert page.get("/api/next?who=alice")["query"]["id"] == alice["id"]  # a reload: the same
    layout = alice["clip"]
    assert layout["frames"] == 6 and layout["fps"] > 0  # 12 judged steps, every 2nd rendered
    sheets = []
    for side in ("left", "right"):
        status, jpeg, headers = page.request(f"/api/clip?id={alice['id']}&side={side}")
        assert status == 200 and headers["Content-Type"] == "image/jpeg"
        sheet = Image.open(io.BytesIO(jpeg))
        # Both clips: the same frame size, the same grid (the page plays them frame for frame).
        assert sheet.size == (layout["columns"] * layout["width"], layout["height"]) == (6 * 160, 120)
        sheets.append(sheet.convert("L"))
    assert sheets[0].getextrema()[1] > sheets[0].getextrema()[0], "a blank clip"
    assert sheets[0].tobytes() != sheets[1].tobytes(), "both sides show the same segment"
    progress = page.get("/api/progress")
    assert [q["with"] for q in progress["queue"][:2]] == [["alice"], ["bob"]]


def test_votes_are_taken_once_from_the_person_holding_the_query_and_bad_ones_are_refused(page):
    alice = page.get("/api/next?who=alice")["query"]["id"]
    page.get("/api/next?who=bob")
    # Not from another site's page (no X-Zenpref header, not JSON), not for another's query.
    status, _, _ = page.request("/api/label", {"id": alice, "who": "alice", "choice": "left"},
                                {"Content-Type": "text/plain"})  # fmt: skip
    assert status == 403
    assert page.vote(alice, "bob", "left")[0] == 409
    assert page.vote(alice, "alice", "better")[0] == 409
    assert page.vote(alice, "al ice", "left")[0] == 409
    assert page.request("/api/next?who=")[0] == 400
    assert page.request("/api/clip?id=nope&side=left")[0] == 404
    status, saved = page.vote(alice, "alice", "right")
    assert status == 200 and saved["saved"] and saved["label"] == 1.0
    assert page.vote(alice, "alice", "left")[0] == 409  # answered: not taken twice
    # A site whose name was rebound to 127.0.0.1 is not a loopback host name: refused.
    assert page.vote(page.get("/api/next?who=carol")["query"]["id"], "carol", "left",
                     Host="evil.example:80")[0] == 401  # fmt: skip
    assert page.request("/api/progress", headers={"Host": "evil.example"})[0] == 401
    progress = page.get("/api/progress")
    assert progress["answered"] == 1 and progress["labellers"] == {"alice": 1}
    assert progress["budget_left"] == 9 and alice not in [q["id"] for q in progress["queue"]]
    assert page.get("/api/next?who=alice")["query"]["id"] != alice

    # Taking an answer back: only from the page (JSON, X-Zenpref), only one's own, once.
    status, _, _ = page.request("/api/undo", {"who": "alice"}, {"Content-Type": "application/json"})
    assert status == 403
    headers = {"Content-Type": "application/json", "X-Zenpref": "1"}
    assert page.request("/api/undo", {"who": "dave"}, headers)[0] == 409
    status, body, _ = page.request("/api/undo", {"who": "alice"}, headers)
    assert status == 200 and json.loads(body) == {"undone": alice}
    assert page.get("/api/next?who=alice")["query"]["id"] == alice, "what was taken back comes next"
    assert page.request("/api/undo", {"who": "alice"}, headers)[0] == 409, "one answer, one undo"
    assert page.vote(alice, "alice", "left")[0] == 200
    assert page.get("/api/progress")["answered"] == 1, "the query counted once"
    assert page.request("/api/next?who=kappa")[0] == 400, "a name the progress figures use"


def test_four_people_labelling_as_fast_as_they_can_never_get_or_answer_a_query_twice(tmp_path):
    page = Page(tmp_path, queries=20)
    votes: dict[str, list[str]] = {}

    def person(name: str) -> None:
        mine = votes.setdefault(name, [])
        while (query := page.get(f"/api/next?who={name}")["query"]) is not None:
            status, saved = page.vote(query["id"], name, "left")
            assert status == 200, saved
            mine.append(query["id"])

    try:
        with ThreadPoolExecutor(4) as pool:
            for future in [pool.submit(person, f"p{i}") for i in range(4)]:
                future.result()
        answered = [q for mine in votes.values() for q in mine]
        assert sorted(answered) == sorted(f"q{i}" for i in range(20)), "a query twice, or one lost"
        assert sum(1 for mine in votes.values() if mine) >= 2, "one person took every query"
        progress = page.get("/api/progress")
        assert progress["answered"] == 20 and progress["queue"] == []
        assert progress["labellers"] == {name: len(mine) for name, mine in votes.items() if mine}
    finally:
        page.kill()


def test_a_vote_acknowledged_before_the_oracle_is_killed_is_answered_after_it_restarts(tmp_path):
    page = Page(tmp_path)
    query_id = page.get("/api/next?who=alice")["query"]["id"]
    assert page.vote(query_id, "alice", "equal")[0] == 200
    page.kill()  # at once: no checkpoint, the vote is only in the journal
    again = Page(tmp_path)
    try:
        progress = again.get("/api/progress")
        assert progress["answered"] == 1 and progress["labellers"] == {"alice": 1}
        assert query_id not in [q["id"] for q in progress["queue"]]
        assert again.get("/api/next?who=alice")["query"]["id"] != query_id
    finally:
        again.kill()


def test_with_a_token_nothing_is_served_without_it(tmp_path):
    page = Page(tmp_path, TOKEN)
    try:
        assert page.request("/")[0] == 401 and page.request("/api/progress")[0] == 401
        assert page.request("/?token=wrong")[0] == 401
        status, html, headers = page.request(f"/?token={TOKEN}")
        assert status == 200 and b"Which clip is better?" in html
        cookie = headers["Set-Cookie"].split(";")[0]
        assert "HttpOnly" in headers["Set-Cookie"]
        assert page.get("/api/progress", Cookie=cookie)["budget"] == 10  # the page's own requests
        assert page.get("/api/progress", Authorization=f"Bearer {TOKEN}")["budget"] == 10
    finally:
        page.kill()


def test_the_page_stays_on_loopback_unless_told_otherwise_with_a_token():
    assert WebSettings.parse("127.0.0.1:8080", None, False).loopback
    assert WebSettings.parse("[::1]:8080", None, False).loopback
    assert WebSettings.parse("localhost:9", None, False).port == 9
    for address, token, public, match in (
        ("0.0.0.0:8080", None, False, "http-public"),
        ("10.1.2.3:8080", TOKEN, False, "http-public"),
        ("0.0.0.0:8080", None, True, "token"),
        ("0.0.0.0:8080", "short", True, "token"),
        ("8080", None, False, "HOST:PORT"),
        ("host:99999", None, False, "range"),
    ):
        with pytest.raises(WebError, match=match):
            WebSettings.parse(address, token, public)
    assert not WebSettings.parse("0.0.0.0:8080", TOKEN, True).loopback
