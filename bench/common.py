"""Shared helpers for the benchmarks: timing with medians, a description of the machine, and
the shapes of the run entry points that the whole-run benchmarks are handed."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import torch

from zenpref.bench.chosen_precision import cpu_flags, native_bf16
from zenpref.common.config import ExperimentConfig


# runtime/ imports bench/ (`zenpref bench`, the study pages), so bench/ never imports runtime/:
# the benchmarks that time whole runs are handed the entry points by runtime/cli/bench.py.
class RunSerial(Protocol):
    """`zenpref.runtime.run.serial.run_serial`: every role's core in one process."""

    def __call__(self, cfg: ExperimentConfig, run_dir: str | Path) -> Any: ...


class Launch(Protocol):
    """`zenpref.runtime.run.launcher.launch`: one process per role on one Zenoh bus."""

    def __call__(
        self, cfg: ExperimentConfig, run_dir: str | Path, *, actors: int = 1, timeout_s: float | None = None
    ) -> Any: ...


def machine() -> dict:
    """What a figure was taken on, native bf16 above all: a figure from a CPU with it is not one
    for a CPU without it (docs/performance.md states each table's flags for that reason)."""
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as handle:
            cpu = next(line.split(":", 1)[1].strip() for line in handle if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "cpu_flags": cpu_flags(),
        "native_bf16": native_bf16(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def median_ms(step: Callable[[], object], iterations: int, repeats: int, warmup: int = 2) -> float:
    """Median over `repeats` of the mean milliseconds per call of `step` (`iterations` calls)."""
    for _ in range(warmup):
        step()
    samples = []
    for _ in range(repeats):
        started = time.perf_counter()
        for _ in range(iterations):
            step()
        samples.append((time.perf_counter() - started) / iterations * 1000)
    return statistics.median(samples)


def interleaved(
    ours: Callable[[], object], peer: Callable[[], object], iterations: int, repeats: int
) -> tuple[float, float]:
    """Median ms per call of both, measured in alternation so drifts hit both alike."""
    a, b = [], []
    for _ in range(repeats):
        a.append(median_ms(ours, iterations, 1, warmup=1))
        b.append(median_ms(peer, iterations, 1, warmup=1))
    return statistics.median(a), statistics.median(b)
