"""The learner's core from the run's config: its seed, its precision, and an exported policy to
start from."""

from __future__ import annotations

import dataclasses

from zenpref.common import initial
from zenpref.common.compute import Compute
from zenpref.common.config import CorePrecision, ExperimentConfig
from zenpref.common.envs import EnvSpec
from zenpref.common.precision import NetShape, resolve_for_role
from zenpref.common.seeds import LEARNER_SEED
from zenpref.learner.core import LearnerCore


def learner_precision(cfg: ExperimentConfig, spec: EnvSpec) -> CorePrecision:
    """learner.precision resolved: "auto" by the device and the SAC update's size (the update is
    nearly all of the learner's arithmetic; relabelling goes with it)."""
    sac = cfg.learner.sac
    shape = NetShape(sac.hidden, sac.depth, sac.batch_size, train=True)
    return resolve_for_role(
        "learner", cfg.learner.precision, cfg.learner.device, shape, lambda: spec.obs_dim + spec.act_dim
    )


def learner_core(cfg: ExperimentConfig, spec: EnvSpec, compute: Compute | None = None) -> LearnerCore:
    """`compute`: where the SAC updates run (a pack's seat, or alone)."""
    learner_cfg = dataclasses.replace(cfg.learner, precision=learner_precision(cfg, spec))
    core = LearnerCore(
        spec, learner_cfg, cfg.schedule, cfg.reward, seed=cfg.seed + LEARNER_SEED, compute=compute
    )
    if cfg.learner.init:  # after the core's own seeding, so nothing else it draws changes
        actor = core.agent.actor_module()
        initial.policy_into(actor, cfg.learner.init, spec)
        core.agent.load_actor(actor.state_dict())
    return core
