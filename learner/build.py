"""The learner's core from the run's config: its seed, and an exported policy to start from."""

from __future__ import annotations

from zenpref.common import initial
from zenpref.common.compute import Compute
from zenpref.common.config import ExperimentConfig
from zenpref.common.envs import EnvSpec
from zenpref.common.seeds import LEARNER_SEED
from zenpref.learner.core import LearnerCore


def learner_core(cfg: ExperimentConfig, spec: EnvSpec, compute: Compute | None = None) -> LearnerCore:
    core = LearnerCore(
        spec, cfg.learner, cfg.schedule, cfg.reward, seed=cfg.seed + LEARNER_SEED, compute=compute
    )
    if cfg.learner.init:  # after the core's own seeding, so nothing else it draws changes
        actor = core.agent.actor_module()
        initial.policy_into(actor, cfg.learner.init, spec)
        core.agent.load_actor(actor.state_dict())
    return core
