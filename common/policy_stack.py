"""SAC policies of several seeds stacked along a leading seed axis, and their layout as one.

Member `i` of `StackedActor` is seed `i`'s `SquashedGaussianActor`: the learner trains such a
stack (`learner/sac_stack.py`), and the actors of a pack act with one (`PolicyStack`): one batched
call for every seed's observations instead of one call a seed. A member moves in and out in the
single policy's layout (`SquashedGaussianActor.state_dict()`), the one published and exported.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from zenpref.common.config import SACConfig
from zenpref.common.nets import EnsembleMLP
from zenpref.common.policy import gaussian_from_trunk, squashed_sample


class StackedActor(nn.Module):
    """One `SquashedGaussianActor` per seed, evaluated together: obs `[N, B, O]`."""

    def __init__(self, seeds: int, obs_dim: int, act_dim: int, cfg: SACConfig) -> None:
        super().__init__()
        self.trunk = EnsembleMLP(
            seeds, obs_dim, cfg.hidden, cfg.depth, 2 * act_dim, activation="relu", batched=True
        )
        self.log_std_min, self.log_std_max = cfg.log_std_min, cfg.log_std_max

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return gaussian_from_trunk(self.trunk(obs), self.log_std_min, self.log_std_max)


def actor_keys(depth: int) -> list[str]:
    """`SquashedGaussianActor`'s keys: Linear layers at every other index of its Sequential trunk."""
    return [f"trunk.{2 * k}.{p}" for k in range(depth + 1) for p in ("weight", "bias")]


def to_single(key: str) -> Callable[[torch.Tensor], torch.Tensor]:
    """A stacked actor tensor's member (`[in, out]` weight, `[1, out]` bias) as nn.Linear holds it."""
    if key.endswith("weight"):
        return lambda t: t.T.clone()
    return lambda t: t[0].clone()


def to_stacked(key: str) -> Callable[[torch.Tensor], torch.Tensor]:
    if key.endswith("weight"):
        return lambda t: t.T
    return lambda t: t.unsqueeze(0)


def member_state(actor: StackedActor, seed: int, depth: int) -> dict[str, torch.Tensor]:
    """Seed `seed`'s policy as `SquashedGaussianActor.state_dict()` (copies)."""
    tensors = [t.detach()[seed] for t in actor.parameters()]
    return {k: to_single(k)(t) for k, t in zip(actor_keys(depth), tensors, strict=True)}


@torch.no_grad()
def load_member(actor: StackedActor, seed: int, depth: int, state: dict[str, torch.Tensor]) -> None:
    for key, stacked in zip(actor_keys(depth), actor.parameters(), strict=True):
        stacked[seed] = to_stacked(key)(torch.as_tensor(state[key]).to(stacked.device, stacked.dtype))


@dataclass(frozen=True)
class ActRequest:
    """One seed's observations `[M, O]` to act on; `noise` `[M, A]` for a sample, None for the mean."""

    obs: torch.Tensor
    noise: torch.Tensor | None


class PolicyStack:
    """The policies the actors of a process act with, one member a seed."""

    def __init__(self, seeds: int, obs_dim: int, act_dim: int, cfg: SACConfig, dtype: torch.dtype) -> None:
        self.seeds, self.depth, self.dtype = seeds, cfg.depth, dtype
        with torch.device("meta"):  # each member's weights come from its seed's learner
            actor = StackedActor(seeds, obs_dim, act_dim, cfg)
        self.actor = actor.to_empty(device="cpu").to(dtype).requires_grad_(False)
        self.act = functools.partial(stacked_act, self)  # one object: a pack groups calls by it

    def load(self, seed: int, arrays: dict[str, np.ndarray]) -> None:
        tensors = {k: torch.from_numpy(np.asarray(v)) for k, v in arrays.items()}
        load_member(self.actor, seed, self.depth, tensors)


@torch.no_grad()
def stacked_act(stack: PolicyStack, requests: dict[int, ActRequest]) -> dict[int, np.ndarray]:
    """Every asking seed's actions, one batched call: the squashed mean, or a sample with the
    seed's own noise. Rows are padded to the longest request (zeros), seeds not asking too."""
    rows = max(r.obs.shape[0] for r in requests.values())
    first = next(iter(requests.values())).obs
    obs = torch.zeros(stack.seeds, rows, first.shape[1], dtype=stack.dtype)
    for seed, request in requests.items():
        obs[seed, : request.obs.shape[0]] = request.obs
    mu, std = stack.actor.distribution(obs)
    out = {}
    for seed, request in requests.items():
        m = request.obs.shape[0]
        if request.noise is None:
            out[seed] = torch.tanh(mu[seed, :m]).numpy()
        else:
            out[seed] = squashed_sample(mu[seed, :m], std[seed, :m], request.noise)[0].numpy()
    return out
