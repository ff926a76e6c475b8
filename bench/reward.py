"""Reward-ensemble training steps per second, and relabelling throughput, against the
per-member loop B-Pref writes (one module per member, a Python loop, separate forwards)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch
from torch import nn

from zenpref.bench.common import interleaved, machine
from zenpref.bench.learner import random_experience
from zenpref.common.config import RewardConfig
from zenpref.common.reward_model import RewardEnsemble
from zenpref.reward_service.bank import TrajectoryBank
from zenpref.reward_service.losses import action_distance_loss, preference_loss, triplet_loss
from zenpref.reward_service.training import RewardTrainer


def bank_of_random_episodes(
    obs_dim: int, act_dim: int, episodes: int = 20, length: int = 1000
) -> TrajectoryBank:
    bank = TrajectoryBank(episodes, obs_dim, act_dim)
    for e in range(episodes):
        exp = random_experience(obs_dim, act_dim, length, seed=e)
        exp = dataclasses.replace(
            exp, episode_id=f"bench/{e}", env_reward=None, truncated=np.eye(length, dtype=bool)[-1]
        )
        bank.add(exp)
    return bank


class PerMemberLoop:
    """B-Pref's RewardModel training step, extended to the paper's two extra losses the way a
    per-member implementation would: every member its own nn.Sequential, forwards per input."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: RewardConfig) -> None:
        self.cfg = cfg
        self.members = []
        for _ in range(cfg.members):
            layers: list[nn.Module] = []
            width = obs_dim + act_dim
            for _ in range(cfg.depth):
                layers += [nn.Linear(width, cfg.hidden), nn.LeakyReLU()]
                width = cfg.hidden
            layers += [nn.Linear(width, 1), nn.Tanh()]
            self.members.append(nn.Sequential(*layers))
        self.opt = torch.optim.Adam([p for m in self.members for p in m.parameters()], lr=cfg.lr)

    def step(
        self,
        sa0: np.ndarray,
        sa1: np.ndarray,
        label: np.ndarray,
        bank: TrajectoryBank,
        rng: np.random.Generator,
    ) -> None:
        cfg = self.cfg
        self.opt.zero_grad()
        loss = 0.0
        for member in self.members:
            idx = rng.permutation(len(label))[: cfg.batch_pairs]
            x0, x1 = torch.from_numpy(sa0[idx]), torch.from_numpy(sa1[idx])
            y = torch.from_numpy(label[idx])
            r0, r1 = member(x0).squeeze(-1), member(x1).squeeze(-1)
            loss = loss + preference_loss(r0, r1, y)
            if cfg.triplet_weight > 0:
                _, anchors = bank.sample_segments(len(idx), sa0.shape[1], rng)
                ra = member(torch.from_numpy(anchors)).squeeze(-1)
                pos = torch.where((y > 0.5).unsqueeze(-1), r1, r0)
                neg = torch.where((y > 0.5).unsqueeze(-1), r0, r1)
                loss = loss + cfg.triplet_weight * triplet_loss(ra, pos, neg, cfg.triplet_margin)
            if cfg.ad_weight > 0:
                si, sj, gap, _steps = bank.sample_state_pairs(
                    cfg.ad_batch, cfg.ad_recent_episodes, cfg.ad_max_gap, rng
                )
                embed = member[:-2]
                ei, ej = embed(torch.from_numpy(si)), embed(torch.from_numpy(sj))
                loss = loss + cfg.ad_weight * action_distance_loss(
                    ei, ej, torch.from_numpy(gap / cfg.ad_gap_scale)
                )
        loss.backward()
        self.opt.step()

    @torch.no_grad()
    def relabel(self, obs: np.ndarray, action: np.ndarray, chunk: int = 200) -> np.ndarray:
        """B-Pref's relabel_with_predictor: chunks of 200, each member in turn, numpy mean."""
        out = np.empty(len(obs), np.float32)
        for start in range(0, len(obs), chunk):
            x = torch.from_numpy(
                np.concatenate([obs[start : start + chunk], action[start : start + chunk]], -1)
            )
            out[start : start + chunk] = np.mean([m(x).numpy()[:, 0] for m in self.members], axis=0)
        return out


def measure(
    cfg: RewardConfig,
    obs_dim: int,
    act_dim: int,
    precision: str = "bf16",
    labels: int = 1000,
    relabel_rows: int = 1_000_000,
    iterations: int = 3,
    repeats: int = 5,
) -> dict:
    rng = np.random.default_rng(0)
    bank = bank_of_random_episodes(obs_dim, act_dim)
    _, sa0 = bank.sample_segments(labels, cfg.segment, rng)
    _, sa1 = bank.sample_segments(labels, cfg.segment, rng)
    y = (rng.random(labels) < 0.5).astype(np.float32)
    sizes = {"obs": obs_dim, "act": act_dim, "members": cfg.members, "hidden": cfg.hidden}
    sizes |= {"depth": cfg.depth, "batch_pairs": cfg.batch_pairs, "segment": cfg.segment}
    out: dict = {"bench": "reward", "sizes": sizes, "precision": precision, "machine": machine()}
    data = (sa0, sa1, y, bank, rng)
    for name, variant in (
        ("ce", dataclasses.replace(cfg, triplet_weight=0.0, ad_weight=0.0, precision=precision)),
        ("all_losses", dataclasses.replace(cfg, precision=precision)),
    ):
        ms, peer_ms = training_step_ms(variant, obs_dim, act_dim, data, iterations, repeats)
        out[f"ms_per_step_{name}"] = round(ms, 1)
        out[f"peer_ms_per_step_{name}"] = round(peer_ms, 1)
        out[f"speedup_{name}"] = round(peer_ms / ms, 2)
    out["peer"] = "B-Pref-style per-member loop, fp32"
    out.update(relabel(cfg, obs_dim, act_dim, precision, relabel_rows))
    return out


def training_step_ms(
    cfg: RewardConfig, obs_dim: int, act_dim: int, data: tuple, iterations: int, repeats: int
) -> tuple[float, float]:
    """ms per training step (one minibatch of every member), ours and the per-member loop."""
    sa0, sa1, y, bank, rng = data
    torch.manual_seed(0)
    trainer = RewardTrainer(RewardEnsemble.from_config(obs_dim, act_dim, cfg), cfg, np.random.default_rng(0))
    peer = PerMemberLoop(obs_dim, act_dim, dataclasses.replace(cfg, precision="fp32"))

    def ours_step() -> None:
        idx = np.stack([rng.permutation(len(y))[: cfg.batch_pairs] for _ in range(cfg.members)])
        terms, _, _ = trainer.loss_terms(
            torch.from_numpy(sa0[idx]), torch.from_numpy(sa1[idx]), torch.from_numpy(y[idx]), bank
        )
        trainer._step(terms)

    return interleaved(ours_step, lambda: peer.step(sa0, sa1, y, bank, rng), iterations, repeats)


def relabel(cfg: RewardConfig, obs_dim: int, act_dim: int, precision: str, rows: int) -> dict:
    from zenpref.learner.replay import ReplayBuffer

    rng = np.random.default_rng(1)
    buf = ReplayBuffer(rows, obs_dim, act_dim)
    buf.obs[:] = rng.normal(size=buf.obs.shape).astype(np.float32)
    buf.action[:] = rng.uniform(-1, 1, size=buf.action.shape).astype(np.float32)
    buf.index, buf.full = 0, True
    model = RewardEnsemble.from_config(obs_dim, act_dim, cfg)
    model.requires_grad_(False)

    def label(obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16" else torch.no_grad()
        with torch.no_grad(), ctx:
            return model(torch.from_numpy(np.concatenate([obs, action], -1))).float().mean(0).numpy()

    started = time.perf_counter()
    buf.relabel(label, version=1, chunk=16384)
    ours_s = time.perf_counter() - started
    peer = PerMemberLoop(obs_dim, act_dim, cfg)
    sample = min(rows, 100_000)  # the peer is slow: time a slice and scale
    started = time.perf_counter()
    peer.relabel(buf.obs[:sample], buf.action[:sample])
    peer_s = (time.perf_counter() - started) * rows / sample
    return {
        "relabel_rows": rows,
        "relabel_rows_per_s": round(rows / ours_s),
        "peer_relabel_rows_per_s": round(rows / peer_s),
        "relabel_speedup": round(peer_s / ours_s, 2),
    }
