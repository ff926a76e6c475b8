"""Soft Actor-Critic as B-Pref runs it, with the double-Q critic as one batched ensemble."""

from __future__ import annotations

import contextlib
import copy
import math

import torch
from torch import nn

from zenpref.common.config import CORE_PRECISIONS, CorePrecision, SACConfig
from zenpref.common.nets import EnsembleMLP, orthogonal_init
from zenpref.common.policy import SquashedGaussianActor
from zenpref.common.precision import require_resolved
from zenpref.learner.replay import TransitionBatch


def make_critic(obs_dim: int, act_dim: int, cfg: SACConfig) -> EnsembleMLP:
    """Two Q-networks over concat(obs, action), evaluated together: output `[2, B, 1]`."""
    critic = EnsembleMLP(2, obs_dim + act_dim, cfg.hidden, cfg.depth, 1, activation="relu")
    critic.apply(orthogonal_init)
    return critic


def adam(params: list[torch.Tensor] | object, lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel (one kernel for all parameters instead of a dozen per tensor)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def precision_context(precision: CorePrecision, device: torch.device) -> contextlib.AbstractContextManager:
    """Mixed precision for the network passes: bf16 matmuls (AMX on CPU), fp32 weights and
    optimiser state, fp32 losses. fp32 changes nothing."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    if precision != "fp32":  # benches build agents without a validated config
        raise ValueError(f"precision {precision!r} not in {CORE_PRECISIONS}")
    return contextlib.nullcontext()


class SACAgent:
    """Networks, target network, temperature and optimisers of one SAC learner."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        cfg: SACConfig,
        device: torch.device,
        precision: CorePrecision = "fp32",
    ) -> None:
        self.cfg, self.device, self.precision = cfg, device, require_resolved(precision)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.actor = SquashedGaussianActor(
            obs_dim, act_dim, cfg.hidden, cfg.depth, (cfg.log_std_min, cfg.log_std_max)
        ).to(device)
        self.log_alpha = torch.tensor(math.log(cfg.init_temperature), device=device, requires_grad=True)
        self.target_entropy = -float(act_dim)
        self.skipped_nonfinite = 0  # gradient steps refused because a loss was NaN or inf
        self.actor_opt = adam(self.actor.parameters(), cfg.actor_lr)
        self.alpha_opt = adam([self.log_alpha], cfg.alpha_lr)
        self.reset_critic()

    def reset_critic(self) -> None:
        """Fresh critic, target and critic optimiser; the actor and temperature are kept."""
        self.critic = make_critic(self.obs_dim, self.act_dim, self.cfg).to(self.device)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_target.requires_grad_(False)
        self.critic_opt = adam(self.critic.parameters(), self.cfg.critic_lr)

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    _PARTS = ("actor", "critic", "critic_target", "actor_opt", "critic_opt", "alpha_opt")

    def state_dict(self) -> dict:
        return {k: getattr(self, k).state_dict() for k in self._PARTS} | {
            "log_alpha": self.log_alpha.detach().cpu(),
            "skipped_nonfinite": self.skipped_nonfinite,
        }

    def load_state_dict(self, state: dict) -> None:
        for key in self._PARTS:
            getattr(self, key).load_state_dict(state[key])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"].to(self.device))
        self.skipped_nonfinite = int(state["skipped_nonfinite"])


def _sa(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    return torch.cat([obs, action], dim=-1)


def sac_update(
    agent: SACAgent,
    batch: TransitionBatch,
    reward: torch.Tensor,
    step: int,
    update_actor: bool = True,
) -> dict[str, float]:
    """One SAC gradient step on `batch` with `reward` `[B, 1]`; returns namespaced metrics."""
    cfg = agent.cfg
    alpha = agent.alpha.detach()
    mixed = precision_context(agent.precision, agent.device)

    # Critic: soft Bellman target from the target critic, min over the two heads.
    with torch.no_grad(), mixed:
        next_action, next_log_prob = agent.actor.sample(batch.next_obs)
        target_q = agent.critic_target(_sa(batch.next_obs, next_action)).min(dim=0).values.float()
    target_q = reward + batch.not_done * cfg.discount * (target_q - alpha * next_log_prob.float())
    with mixed:
        q = agent.critic(batch.obs_action).float()  # [2, B, 1]
    critic_loss = (q - target_q).pow(2).mean(dim=(1, 2)).sum()  # MSE per head, summed
    if not torch.isfinite(critic_loss):
        # A NaN reward or a diverged critic: skip the whole step rather than poison the weights.
        agent.skipped_nonfinite += 1
        return {"learner/skipped_nonfinite": float(agent.skipped_nonfinite)}
    agent.critic_opt.zero_grad(set_to_none=True)
    critic_loss.backward()
    agent.critic_opt.step()
    metrics = {
        "losses/critic_loss": float(critic_loss.detach()),
        "values/q": float(q.detach().mean()),
        "values/batch_reward": float(reward.mean()),
    }

    # Actor and temperature, against the just-updated critic (frozen for this step).
    if update_actor and step % cfg.actor_update_every == 0:
        with mixed:
            action, log_prob = agent.actor.sample(batch.obs)
            agent.critic.requires_grad_(False)
            q_pi = agent.critic(_sa(batch.obs, action)).min(dim=0).values.float()
            agent.critic.requires_grad_(True)
        log_prob = log_prob.float()
        actor_loss = (alpha * log_prob - q_pi).mean()
        if not torch.isfinite(actor_loss):
            agent.skipped_nonfinite += 1
            return metrics | {"learner/skipped_nonfinite": float(agent.skipped_nonfinite)}
        alpha_loss = (agent.alpha * (-log_prob - agent.target_entropy).detach()).mean()
        # One backward for both: the actor loss holds alpha detached and the temperature loss
        # log_prob detached, so each parameter gets exactly its own loss's gradient.
        agent.actor_opt.zero_grad(set_to_none=True)
        agent.alpha_opt.zero_grad(set_to_none=True)
        (actor_loss + alpha_loss).backward()
        agent.actor_opt.step()
        agent.alpha_opt.step()
        metrics.update(
            {
                "losses/actor_loss": float(actor_loss.detach()),
                "losses/alpha_loss": float(alpha_loss.detach()),
                "values/alpha": float(agent.alpha.detach()),
                "values/entropy": float(-log_prob.detach().mean()),
            }
        )

    if step % cfg.critic_target_update_every == 0:
        soft_update(agent.critic, agent.critic_target, cfg.critic_tau)
    return metrics


@torch.no_grad()
def soft_update(source: nn.Module, target: nn.Module, tau: float) -> None:
    """target <- target + tau (source - target), all parameters in one foreach call."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)
