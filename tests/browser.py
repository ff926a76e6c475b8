"""Headless Chromium for the labelling page's tests, and the scripted person who drives it.

The page is the real one; only the person is played, by Selenium pressing the page's keys.
"""

from __future__ import annotations

from pathlib import Path

from tests.live_run import wait_for

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
KEYS = {"left": "ARROW_LEFT", "right": "ARROW_RIGHT", "equal": "ARROW_DOWN", "skip": "s", "undo": "BACKSPACE"}


def chromium():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    for path in (CHROMIUM, CHROMEDRIVER):
        assert Path(path).exists(), f"{path} is missing: ./dev.sh test installs Debian's chromium-driver"
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    # This machine has no network: without the background-networking flags Chromium keeps
    # trying (and failing) to reach Google's hosts.
    for flag in (
        "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--window-size=1400,900",
    ):  # fmt: skip
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def body(driver, name):
    return driver.execute_script(f"return document.body.dataset.{name}")


def open_page(driver, port: int, who: str) -> None:
    """Open the page as `who` and read the instructions it shows on a first visit."""
    driver.get(f"http://127.0.0.1:{port}/?who={who}")
    wait_for(lambda: driver.execute_script("return !document.getElementById('intro').hidden"), 30,
             "the instructions shown on a first visit", 0.1)  # fmt: skip
    driver.find_element("id", "intro-ok").click()


class Labeller:
    """One person at the page, in their own browser: waits for a query with both clips loaded,
    presses a key, waits until the page says it was saved (or undone)."""

    def __init__(self, port: int, who: str) -> None:
        self.who, self.driver = who, chromium()
        open_page(self.driver, port, who)

    def shown(self, timeout: float = 120) -> str:
        """The query on screen once it is ready to be judged."""
        return wait_for(
            lambda: body(self.driver, "state") == "ready" and body(self.driver, "query"),
            timeout, f"a query ready for {self.who}", 0.1,
        )  # fmt: skip

    def press(self, choice: str) -> None:
        """Answer the query on screen with `choice`'s key (left, right, equal, skip) or take
        the last answer back (undo), and wait until the page has heard back."""
        from selenium.webdriver.common.keys import Keys

        counter = "undone" if choice == "undo" else "saved"
        if choice == "undo":  # the page takes it with a query on screen, or none waiting
            wait_for(lambda: body(self.driver, "state") in ("ready", "empty"), 120, "the page to settle", 0.1)
        before = int(body(self.driver, counter))
        key = KEYS[choice]
        self.driver.find_element("tag name", "body").send_keys(getattr(Keys, key, key))
        wait_for(lambda: int(body(self.driver, counter)) == before + 1, 30, f"{self.who}'s {choice}", 0.1)

    def quit(self) -> None:
        self.driver.quit()
