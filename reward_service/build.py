"""The reward service's core from the run's config: its seed, label store and starting model."""

from __future__ import annotations

from pathlib import Path

from zenpref.common import initial
from zenpref.common.config import ExperimentConfig
from zenpref.common.envs import EnvSpec
from zenpref.common.seeds import REWARD_SEED
from zenpref.reward_service.core import RewardCore
from zenpref.reward_service.label_store import LabelStore


def reward_core(cfg: ExperimentConfig, spec: EnvSpec, run_dir: str | Path) -> RewardCore:
    store = LabelStore(Path(run_dir) / "labels.sqlite")
    core = RewardCore(spec, cfg.reward, cfg.schedule, store, seed=cfg.seed + REWARD_SEED)
    if cfg.reward.init:
        initial.reward_into(core.model, cfg.reward.init, spec)
    return core
