"""RUNE's exploration bonus (Liang et al., ICLR 2022): the reward ensemble's disagreement.

The learner's reward for SAC is r_hat(s, a) + beta_t * sigma(s, a): r_hat the ensemble mean (as
for every method), sigma the std of the members' rewards at that step, and beta_t decaying with
the env step. RUNE's code stores both per transition and applies beta_t at update time
(agent/sac_explore.py, update_critic), so the weight follows the step of the update, not the
step a row was labelled at; the learner's replay does the same.
"""

from __future__ import annotations

import torch


def bonus_weight(step: int, beta0: float, decay: float) -> float:
    """beta_t = beta_0 (1 - rho)^t, t the env step (RUNE's `linear_decay` schedule)."""
    return beta0 * (1.0 - decay) ** step


def disagreement(member_rewards: torch.Tensor) -> torch.Tensor:
    """sigma: the population std across members (axis 0, as RUNE's np.std): `[E, ...] -> [...]`."""
    return member_rewards.std(dim=0, correction=0)
