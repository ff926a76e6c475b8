"""The learner's core from the run's config: its seed, its precision, and an exported policy to
start from."""

from __future__ import annotations

import dataclasses

from zenpref.common import initial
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


def learner_core(cfg: ExperimentConfig, spec: EnvSpec) -> LearnerCore:
    learner_cfg = dataclasses.replace(cfg.learner, precision=learner_precision(cfg, spec))
    core = LearnerCore(spec, learner_cfg, cfg.schedule, cfg.reward, seed=cfg.seed + LEARNER_SEED)
    if cfg.learner.init:  # after the core's own seeding, so nothing else it draws changes
        initial.policy_into(core.agent.actor, cfg.learner.init, spec)
    return core
