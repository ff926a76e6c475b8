"""The serial driver: every role's core in one process, in lock-step, deterministic for a seed.

It is B-Pref's training loop expressed over zenpref's cores: one env step, feed the
learner, the bank and the oracle, run a feedback round when due, then the SAC updates owed.
It serves debugging and tests, and is the baseline the distributed run is measured against.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from zenpref.actors.core import ActorCore
from zenpref.common.config import ExperimentConfig
from zenpref.common.metrics import MetricsFile, eval_fields, record
from zenpref.common.types import EvalResult, with_env_reward
from zenpref.learner.core import LearnerCore
from zenpref.oracle.core import OracleCore
from zenpref.reward_service.core import RewardCore
from zenpref.reward_service.label_store import LabelStore


@dataclass
class SerialResult:
    run_dir: Path
    evals: list[EvalResult] = field(default_factory=list)
    env_steps: int = 0
    updates: int = 0
    labels: int = 0
    feedback_used: int = 0
    reward_version: int = 0
    policy_version: int = 0
    wall_s: float = 0.0


LEARNER_LOG_EVERY = 1000


def learner_fields(learner: LearnerCore, update_metrics: dict[str, float]) -> dict:
    fields = {f"learner/{name.replace('/', '_')}": value for name, value in update_metrics.items()}
    return fields | {
        "learner/updates": learner.updates,
        "learner/policy_version": learner.policy_version,
        "policy_version": learner.policy_version,
        "reward_version": learner.reward_version,
    }


def run_serial(
    cfg: ExperimentConfig,
    run_dir: str | Path,
    progress: Callable[[str], None] | None = None,
) -> SerialResult:
    if cfg.oracle.backend != "scripted":
        raise ValueError("--serial answers with the scripted teacher; a person labels in a distributed run")
    run_dir = Path(run_dir)
    if run_dir.exists() and any(run_dir.iterdir()):
        raise FileExistsError(f"run directory {run_dir} is not empty; choose a new one")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(cfg.to_json())
    torch.set_num_threads(cfg.threads or os.cpu_count() or 1)
    say = progress or (lambda _msg: None)
    started = time.time()

    # One transition per chunk: the learner and the bank see each step as B-Pref's loop does.
    actor_cfg = dataclasses.replace(cfg.actor, chunk_steps=1)
    actor = ActorCore("actor-0", cfg.env, actor_cfg, cfg.learner.sac, seed=cfg.seed + 1)
    spec = actor.spec
    learner = LearnerCore(spec, cfg.learner, cfg.schedule, cfg.reward, seed=cfg.seed + 2)
    reward = oracle = store = None
    if cfg.uses_reward_model:
        store = LabelStore(run_dir / "labels.sqlite")
        reward = RewardCore(spec, cfg.reward, cfg.schedule, store, seed=cfg.seed + 3)
        oracle = OracleCore(cfg.oracle, spec.max_episode_steps, seed=cfg.seed + 4)
    metrics = MetricsFile(run_dir / "metrics.jsonl")
    result = SerialResult(run_dir)
    next_eval = cfg.schedule.eval_every

    def labels() -> int:
        return reward.labels if reward else 0

    try:
        while learner.env_steps < cfg.schedule.total_env_steps:
            for chunk in actor.step():
                learner.observe(chunk.experience if reward else with_env_reward(chunk))
                if reward is not None and oracle is not None:
                    reward.observe(chunk.experience)
                    oracle.observe(chunk)
            steps = learner.env_steps

            stats = None
            if reward is not None and oracle is not None and (count := reward.queries_due(steps)):
                queries = reward.make_queries(count, steps)
                answers, _missing = oracle.answer(queries)
                for answer in answers:
                    reward.record(answer)
                stats = reward.finish_round()  # None only if no label at all has come yet
            if reward is not None and oracle is not None and stats is not None:
                fields = stats.metrics() | {
                    "reward/version": reward.version,
                    "reward_version": reward.version,
                    "reward/feedback_used": reward.schedule.used,
                    "reward/round": reward.schedule.rounds,
                }
                fields |= oracle.recovery(reward.model, cfg.reward.segment)
                fields |= learner.set_reward_weights(reward.weights(), reward.version)
                metrics.write(record("reward", steps, labels(), fields))
                say(
                    f"step {steps}: feedback round {reward.schedule.rounds}, labels {labels()}, "
                    f"accuracy {stats.accuracy:.2f}, reward v{reward.version}"
                )

            for _ in range(learner.updates_owed()):
                update_metrics = learner.update()
                if learner.publish_due() and (weights := learner.policy_weights()) is not None:
                    actor.set_policy(*weights)
                if learner.updates % LEARNER_LOG_EVERY == 0:
                    fields = learner_fields(learner, update_metrics)
                    metrics.write(record("learner", steps, labels(), fields))

            if steps >= next_eval:
                evaluation = actor.evaluate(cfg.schedule.eval_episodes, next_eval)
                result.evals.append(evaluation)
                fields = eval_fields(evaluation, learner.reward_version)
                metrics.write(record("actor", next_eval, labels(), fields))
                say(f"step {next_eval}: eval return {evaluation.true_return:.1f}")
                next_eval += cfg.schedule.eval_every
    finally:
        metrics.close()
        actor.close()
        if store is not None:
            store.close()

    result.env_steps = learner.env_steps
    result.updates = learner.updates
    result.labels = labels()
    result.feedback_used = reward.schedule.used if reward else 0
    result.reward_version = reward.version if reward else 0
    result.policy_version = learner.policy_version
    result.wall_s = time.time() - started
    return result
