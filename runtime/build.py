"""One builder: from the config to each role's core, owning the seeds and sub-configs, used by
the role services and serial mode alike (so the two cannot seed or size a core differently)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from zenpref.actors.core import ActorCore
from zenpref.common.config import ExperimentConfig
from zenpref.common.envs import EnvSpec
from zenpref.common.seeds import LEARNER_SEED, ORACLE_SEED, REWARD_SEED, actor_seed
from zenpref.learner.core import LearnerCore
from zenpref.oracle.core import OracleBackend, OracleCore
from zenpref.reward_service.core import RewardCore
from zenpref.reward_service.label_store import LabelStore
from zenpref.runtime import initial, video


def eval_env_seed(cfg: ExperimentConfig, actor_id: str = "actor-0") -> int:
    """The seed of an actor's evaluation environment, drawn as ActorCore draws it (after its
    `envs` training environments), so that `zenpref play` replays the run's evaluation episodes."""
    return int(np.random.SeedSequence(actor_seed(cfg.seed, actor_id)).generate_state(cfg.actor.envs + 2)[-2])


def actor(
    cfg: ExperimentConfig, actor_id: str, incarnation: int | None = None, videos: bool = False
) -> ActorCore:
    """`videos`: this actor records evaluation videos, so its evaluation environment renders."""
    # Before the core makes any environment: MuJoCo takes its GL backend when first imported.
    make_eval_env = video.eval_env_factory(cfg) if videos else None
    return ActorCore(
        actor_id,
        cfg.env,
        cfg.actor,
        cfg.learner.sac,
        actor_seed(cfg.seed, actor_id),
        incarnation=time.time_ns() if incarnation is None else incarnation,
        # A person labels from clips rendered of these states; a script needs none.
        record_physics=cfg.oracle.backend == "human",
        make_eval_env=make_eval_env,
    )


def learner(cfg: ExperimentConfig, spec: EnvSpec) -> LearnerCore:
    core = LearnerCore(spec, cfg.learner, cfg.schedule, cfg.reward, seed=cfg.seed + LEARNER_SEED)
    if cfg.learner.init:  # after the core's own seeding, so nothing else it draws changes
        initial.policy_into(core.agent.actor, cfg.learner.init, spec)
    return core


def reward(cfg: ExperimentConfig, spec: EnvSpec, run_dir: str | Path) -> RewardCore:
    store = LabelStore(Path(run_dir) / "labels.sqlite")
    core = RewardCore(spec, cfg.reward, cfg.schedule, store, seed=cfg.seed + REWARD_SEED)
    if cfg.reward.init:
        initial.reward_into(core.model, cfg.reward.init, spec)
    return core


def oracle(
    cfg: ExperimentConfig,
    episode_length: int,
    run_dir: str | Path | None,
    clock: Callable[[], float] = time.monotonic,
) -> OracleBackend:
    """`clock`: the transport's, which a slow scripted teacher's delay is counted on."""
    if cfg.oracle.backend == "scripted":
        return OracleCore(cfg.oracle, episode_length, seed=cfg.seed + ORACLE_SEED, clock=clock)
    if cfg.oracle.backend == "human":
        from zenpref.oracle.human import HumanBackend
        from zenpref.oracle.journal import VoteJournal

        journal = VoteJournal(Path(run_dir or ".") / "human_votes.sqlite")
        return HumanBackend(cfg.oracle, episode_length, seed=cfg.seed + ORACLE_SEED, journal=journal)
    raise ValueError(f"unknown oracle backend {cfg.oracle.backend!r}; available: scripted, human")
