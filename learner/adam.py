"""Adam over parameters stacked along a seed axis, stepping only the seeds that ask.

Each parameter is a tensor `[M, ...]` whose leading axis holds `group` members per seed (1 for
the actor, 2 for the double-Q critic). Each seed has its own step count, so a seed that skipped
a step (a non-finite loss, no update due) keeps its moments and bias corrections as if it had
run alone. The arithmetic is torch.optim.Adam's (Kingma & Ba, Algorithm 1, with PyTorch's
epsilon placement: `m_hat / (sqrt(v) / sqrt(1 - beta2^t) + eps)`), in one foreach call per
operation over all parameters.
"""

from __future__ import annotations

import math

import torch

BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults, which B-Pref's SAC keeps
EPS = 1e-8


class StackedAdam:
    def __init__(self, params: list[torch.Tensor], group: int, seeds: int, lr: float) -> None:
        self.params, self.group, self.seeds, self.lr = params, group, seeds, lr
        self.exp_avg = [torch.zeros_like(p) for p in params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in params]
        self.steps = [0] * seeds  # per seed

    def _per_member(self, values: list[float]) -> torch.Tensor:
        """Per-seed values broadcast over each seed's members and the parameters' other axes
        (all parameters of one optimiser have the same number of axes)."""
        like = self.params[0]
        t = torch.tensor(values, dtype=like.dtype, device=like.device).repeat_interleave(self.group)
        return t.view(-1, *([1] * (like.dim() - 1)))

    def step(self, seeds: list[int]) -> None:
        """One Adam step for `seeds` (their gradients in `.grad`); the other seeds' parameters,
        moments and step counts stay as they are, whatever their gradients hold."""
        if not seeds:
            return
        b1, b2 = BETAS
        take = [0.0] * self.seeds
        for seed in seeds:
            self.steps[seed] += 1
            take[seed] = 1.0
        everyone = len(seeds) == self.seeds
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in self.params]
        n = len(self.params)
        if everyone:
            torch._foreach_lerp_(self.exp_avg, grads, 1 - b1)
            torch._foreach_mul_(self.exp_avg_sq, b2)
        else:
            # A NaN gradient of a seed that does not step must not reach its moments.
            steps_now = self._per_member(take) > 0
            grads = [torch.where(steps_now, g, 0.0) for g in grads]
            torch._foreach_mul_(self.exp_avg, [self._per_member([1 - (1 - b1) * k for k in take])] * n)
            torch._foreach_add_(self.exp_avg, torch._foreach_mul(grads, 1 - b1))
            torch._foreach_mul_(self.exp_avg_sq, [self._per_member([1 - (1 - b2) * k for k in take])] * n)
        torch._foreach_addcmul_(self.exp_avg_sq, grads, grads, 1 - b2)
        steps = [max(t, 1) for t in self.steps]  # a seed never stepped has nothing to correct
        denom = torch._foreach_sqrt(self.exp_avg_sq)
        with torch.no_grad():
            if everyone and len(set(steps)) == 1:  # the seeds in step: torch's Adam, scalar for scalar
                t = steps[0]
                torch._foreach_div_(denom, math.sqrt(1 - b2**t))
                torch._foreach_add_(denom, EPS)
                torch._foreach_addcdiv_(self.params, self.exp_avg, denom, -self.lr / (1 - b1**t))
                return
            root_bc2 = self._per_member([math.sqrt(1 - b2**t) for t in steps])
            step_size = self._per_member(
                [k * self.lr / (1 - b1**t) for k, t in zip(take, steps, strict=True)]
            )
            torch._foreach_div_(denom, [root_bc2] * n)
            torch._foreach_add_(denom, EPS)
            update = torch._foreach_div(self.exp_avg, denom)
            torch._foreach_mul_(update, [step_size] * n)
            torch._foreach_sub_(self.params, update)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def reset_seed(self, seed: int) -> None:
        """A fresh optimiser for one seed (its network was re-initialised)."""
        rows = slice(seed * self.group, (seed + 1) * self.group)
        for m, v in zip(self.exp_avg, self.exp_avg_sq, strict=True):
            m[rows] = 0
            v[rows] = 0
        self.steps[seed] = 0
