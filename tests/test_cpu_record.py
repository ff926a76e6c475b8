"""The opt-in per-test CPU recorder (tests/cpu_record.py) writes one line a test."""

import json
from pathlib import Path

pytest_plugins = ["pytester"]

RECORDED = ("-p", "tests.cpu_record", "-p", "no:cacheprovider", "-o", "addopts=")


def records_of(pytester, tmp_path, monkeypatch, source: str, passed: int, subprocess: bool = False) -> dict:
    """Run the test module `source` under the recorder: its lines, by test name."""
    out = tmp_path / "cpu.jsonl"
    monkeypatch.setenv("ZENPREF_TEST_CPU", str(out))
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parents[1]))  # tests.cpu_record
    pytester.makepyfile(test_recorded=source)
    run = pytester.runpytest_subprocess if subprocess else pytester.runpytest_inprocess
    run(*RECORDED).assert_outcomes(passed=passed)
    return {r["test"].split("::")[1]: r for r in map(json.loads, out.read_text().splitlines())}


def test_each_test_gets_its_wall_and_cpu_seconds(pytester, tmp_path, monkeypatch):
    source = """
import time

def test_spins():
    end = time.process_time() + 0.3
    while time.process_time() < end:
        pass

def test_sleeps():
    time.sleep(0.3)
"""
    records = records_of(pytester, tmp_path, monkeypatch, source, passed=2)
    assert set(records) == {"test_spins", "test_sleeps"}
    assert records["test_spins"]["cpu_s"] >= 0.25 and records["test_spins"]["wall_s"] >= 0.25
    assert records["test_sleeps"]["wall_s"] >= 0.25 and records["test_sleeps"]["cpu_s"] < 0.2


def test_roles_forked_by_the_forkserver_are_counted(pytester, tmp_path, monkeypatch):
    """A launch in the test process forks its roles from a forkserver, whose children the test
    process never reaps: their CPU is read from the forkserver's /proc entry. In a subprocess, so
    that the forkserver is the recorded run's own."""
    source = """
import multiprocessing as mp
import time

def spin():
    end = time.process_time() + 0.5
    while time.process_time() < end:
        pass

def test_forks():
    proc = mp.get_context("forkserver").Process(target=spin)
    proc.start()
    proc.join()
    time.sleep(0.2)  # the forkserver reaps its child
"""
    records = records_of(pytester, tmp_path, monkeypatch, source, passed=1, subprocess=True)
    assert records["test_forks"]["cpu_s"] >= 0.4, records
