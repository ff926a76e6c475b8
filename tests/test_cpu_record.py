"""The opt-in per-test CPU recorder (tests/cpu_record.py) writes one line a test."""

import json

pytest_plugins = ["pytester"]


def test_each_test_gets_its_wall_and_cpu_seconds(pytester, tmp_path, monkeypatch):
    out = tmp_path / "cpu.jsonl"
    monkeypatch.setenv("ZENPREF_TEST_CPU", str(out))
    pytester.makepyfile(
        test_spin="""
import time

def test_spins():
    end = time.process_time() + 0.3
    while time.process_time() < end:
        pass

def test_sleeps():
    time.sleep(0.3)
"""
    )
    result = pytester.runpytest_inprocess(
        "-p", "tests.cpu_record", "-p", "no:cacheprovider", "-o", "addopts="
    )
    result.assert_outcomes(passed=2)
    records = {r["test"].split("::")[1]: r for r in map(json.loads, out.read_text().splitlines())}
    assert set(records) == {"test_spins", "test_sleeps"}
    assert records["test_spins"]["cpu_s"] >= 0.25 and records["test_spins"]["wall_s"] >= 0.25
    assert records["test_sleeps"]["wall_s"] >= 0.25 and records["test_sleeps"]["cpu_s"] < 0.2
