"""How cost grows: SAC update time with batch and width, relabel time with replay size,
reward-training time per round with the label count (docs/performance.md)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from zenpref.bench.common import machine, median_ms
from zenpref.bench.reward import bank_of_random_episodes, relabel
from zenpref.common.presets import resolve
from zenpref.common.reward_model import RewardEnsemble
from zenpref.learner.replay import TransitionBatch
from zenpref.learner.sac import SACAgent, sac_update
from zenpref.reward_service.pairs import PairSet
from zenpref.reward_service.training import RewardTrainer


def sac_ms(hidden: int, depth: int, batch: int, obs_dim: int, act_dim: int, precision: str) -> float:
    cfg = dataclasses.replace(
        resolve("quadruped-walk", "ours").learner.sac, hidden=hidden, depth=depth, batch_size=batch
    )
    agent = SACAgent(obs_dim, act_dim, cfg, torch.device("cpu"), precision)
    b = TransitionBatch.of(
        torch.randn(batch, obs_dim), torch.rand(batch, act_dim) * 2 - 1, torch.randn(batch, 1),
        torch.randn(batch, obs_dim), torch.ones(batch, 1),
    )  # fmt: skip
    step = iter(range(10**9))
    return median_ms(lambda: sac_update(agent, b, b.reward, next(step)), iterations=5, repeats=3)


def sac_table(precisions: tuple[str, ...] = ("fp32", "bf16")) -> list[dict]:
    rows = []
    for batch in (256, 512, 1024, 2048):
        rows.append(
            {"hidden": 1024, "depth": 2, "batch": batch}
            | {p: round(sac_ms(1024, 2, batch, 78, 12, p), 1) for p in precisions}
        )
    for hidden in (256, 512, 2048):
        rows.append(
            {"hidden": hidden, "depth": 2, "batch": 1024}
            | {p: round(sac_ms(hidden, 2, 1024, 78, 12, p), 1) for p in precisions}
        )
    return rows


def relabel_table(precision: str = "bf16") -> list[dict]:
    cfg = resolve("quadruped-walk", "ours").reward
    rows = []
    for n in (10_000, 100_000, 1_000_000):
        started = time.perf_counter()
        out = relabel(cfg, 78, 12, precision, n)
        rate = out["relabel_rows_per_s"]
        wall = round(time.perf_counter() - started, 1)
        rows.append({"rows": n, "seconds": round(n / rate, 2), "rows_per_s": rate, "wall_s": wall})
    return rows


def round_table(precision: str = "bf16", epochs: int = 2) -> list[dict]:
    """Seconds per epoch of a feedback round's training, by label count; a round runs up to
    `max_epochs` (50 on quadruped) epochs unless accuracy passes 97 % first."""
    base = resolve("quadruped-walk", "ours").reward
    cfg = dataclasses.replace(base, precision=precision, max_epochs=epochs, early_stop_accuracy=2.0)
    bank = bank_of_random_episodes(78, 12)
    rng = np.random.default_rng(0)
    rows = []
    for labels in (100, 200, 500, 1000):
        _, sa0 = bank.sample_segments(labels, cfg.segment, rng)
        _, sa1 = bank.sample_segments(labels, cfg.segment, rng)
        pairs = PairSet(cfg.segment, 90)
        pairs.add(sa0, sa1, (rng.random(labels) < 0.5).astype(np.float32))
        trainer = RewardTrainer(RewardEnsemble.from_config(78, 12, cfg), cfg, rng)
        started = time.perf_counter()
        stats = trainer.train(pairs, bank)
        per_epoch = (time.perf_counter() - started) / stats.epochs
        rows.append(
            {
                "labels": labels,
                "s_per_epoch": round(per_epoch, 2),
                "s_per_round_at_50_epochs": round(50 * per_epoch, 1),
            }
        )
    return rows


def measure() -> dict:
    return {
        "bench": "scaling",
        "machine": machine(),
        "sac_ms_per_update": sac_table(),
        "relabel": relabel_table(),
        "reward_round": round_table(),
    }
