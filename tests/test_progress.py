"""The live progress bar: drawn on a terminal (a pseudo-terminal here), absent off one."""

import os
import pty
import select
import subprocess
import sys
import time
from pathlib import Path

ZENPREF = str(Path(sys.executable).parent / "zenpref")


def run_on_a_terminal(args: list[str], timeout_s: float = 240) -> str:
    """Run a command with a pty as its stdout and stderr; everything it wrote, as text."""
    leader, follower = pty.openpty()
    env = os.environ | {"TERM": "xterm-256color", "COLUMNS": "160"}
    proc = subprocess.Popen(args, stdout=follower, stderr=follower, stdin=subprocess.DEVNULL, env=env)
    os.close(follower)
    out, deadline = bytearray(), time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([leader], [], [], 0.5)
            if ready:
                try:
                    chunk = os.read(leader, 65536)
                except OSError:  # the follower side closed: the process ended
                    break
                if not chunk:
                    break
                out += chunk
            elif proc.poll() is not None:
                break
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        os.close(leader)
    assert proc.returncode == 0, out.decode(errors="replace")[-2000:]
    return out.decode(errors="replace")


def test_a_serial_run_on_a_terminal_draws_a_live_bar_with_steps_labels_and_versions(tmp_path):
    text = run_on_a_terminal(
        [ZENPREF, "run", "--preset", "smoke", "--serial", "--steps", "1500", "--run-dir", str(tmp_path / "r")]
    )
    assert "\x1b[" in text  # drawn with terminal control sequences, redrawn in place
    assert "/1500" in text and "env steps" in text and "ETA" in text
    assert "labels 20/200" in text and "reward v1" in text and "policy v" in text
    assert "done in" in text  # the summary still follows the bar


def test_off_a_terminal_the_run_prints_plain_lines_and_no_bar(tmp_path):
    proc = subprocess.run(
        [
            ZENPREF,
            "run",
            "--preset",
            "smoke",
            "--serial",
            "--steps",
            "1200",
            "--run-dir",
            str(tmp_path / "r"),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr
    assert "\x1b[" not in proc.stdout and "ETA" not in proc.stdout
    # The launcher's status lines, every 2 s, and the summary.
    assert "env steps" in proc.stdout and "/1,200 | labels" in proc.stdout
    assert "done in" in proc.stdout and "20 labels" in proc.stdout
