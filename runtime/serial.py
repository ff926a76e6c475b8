"""Serial mode: every role's core and driver in one process, in lock-step.

The same builder, chunks, seeds and drivers as a distributed run, on a bus that is a function
call: one actor step, its chunks to the learner, the reward service and the oracle, a tick of
the reward driver (which asks the teacher through the oracle's own answering code), then the
SAC updates owed. Without a teacher delay it is deterministic for a seed; with one
(`oracle.answer_delay_s`) queries are deferred and answered late, as a person would.
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import torch

from zenpref.actors.driver import video_due
from zenpref.common import wire
from zenpref.common.checkpoint import Checkpointer
from zenpref.common.config import ExperimentConfig
from zenpref.common.metrics import MetricsFile, eval_fields, record
from zenpref.common.types import Query, with_env_reward
from zenpref.learner.core import LearnerCore
from zenpref.oracle.answers import answer_batch
from zenpref.reward_service.driver import RewardDriver
from zenpref.runtime import build
from zenpref.runtime import video as videos
from zenpref.runtime.result import RunResult
from zenpref.runtime.wandb_sink import MetricsTee, WandbSettings, WandbSink, open_sink

LEARNER_LOG_EVERY = 1000
TICK_EVERY = 100  # env steps between progress updates


def learner_fields(learner: LearnerCore, update_metrics: dict[str, float]) -> dict:
    fields = {f"learner/{name.replace('/', '_')}": value for name, value in update_metrics.items()}
    return fields | {
        "learner/updates": learner.updates,
        "learner/policy_version": learner.policy_version,
        "policy_version": learner.policy_version,
        "reward_version": learner.reward_version,
    }


def prepare(cfg: ExperimentConfig, run_dir: str | Path) -> Path:
    if cfg.oracle.backend != "scripted":
        raise ValueError("--serial answers with the scripted teacher; a person labels in a distributed run")
    run_dir = Path(run_dir)
    if run_dir.exists() and any(run_dir.iterdir()):
        raise FileExistsError(f"run directory {run_dir} is not empty; choose a new one")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(cfg.to_json())
    return run_dir


class SerialRun:
    """The roles of one run, wired by function calls instead of Zenoh."""

    def __init__(
        self,
        cfg: ExperimentConfig,
        run_dir: Path,
        say: Callable[[str], None],
        on_tick: Callable[[RunResult], None] | None = None,
        sink: WandbSink | None = None,
    ) -> None:
        self.cfg, self.say, self.on_tick = cfg, say, on_tick
        recording = cfg.schedule.video_every > 0
        self.actor = build.actor(cfg, "actor-0", incarnation=0, videos=recording)
        self.videos = videos.EvalVideos(cfg, self.actor.eval_env, run_dir) if recording else None
        spec = self.actor.spec
        self.learner = build.learner(cfg, spec)
        self.driver = self.oracle = None
        if cfg.uses_reward_model:
            core = build.reward(cfg, spec, run_dir)
            # Asked at every tick (not every 0.2 s of wall time), so a run is a function of its seed.
            self.driver = RewardDriver(core, cfg.reward, now=time.monotonic(), poll_s=0.0)
            self.oracle = build.oracle(cfg, spec.max_episode_steps, run_dir)
        self.answered: OrderedDict = OrderedDict()
        self.checkpoints = Checkpointer(run_dir, "reward", cfg.to_json())
        self.metrics = MetricsTee(MetricsFile(run_dir / "metrics.jsonl"), sink)
        self.result = RunResult(run_dir)
        self.next_eval = cfg.schedule.eval_every

    @property
    def labels(self) -> int:
        return self.driver.core.labels if self.driver else 0

    def teacher(self, queries: list[Query]) -> list[wire.AnswerBatch]:
        return [answer_batch(queries, self.oracle, self.answered)]

    def run(self) -> RunResult:
        learner = self.learner
        try:
            while learner.env_steps < self.cfg.schedule.total_env_steps:
                for chunk in self.actor.step():
                    learner.observe(chunk.experience if self.driver else with_env_reward(chunk))
                    if self.driver is not None:
                        self.driver.core.observe(chunk.experience)
                        self.oracle.observe(chunk)
                if self.driver is not None:
                    self.driver.counted(learner.env_steps, learner.reward_version)
                    self.reward_tick()
                self.updates()
                self.evaluate()
                if self.on_tick is not None and learner.env_steps % TICK_EVERY == 0:
                    self.on_tick(self.finish())  # where the run stands, for a progress bar
            if self.driver is not None:
                # The reward service's last checkpoint, as a distributed one writes on its way
                # out: its bank holds the episodes behind the labels (`zenpref labels export`).
                self.checkpoints.save({"core": self.driver.core.state_dict(), "tracker": {}})
            self.save_learner()
        finally:
            self.close()
        return self.finish()

    def reward_tick(self) -> None:
        out = self.driver.tick(time.monotonic(), self.teacher)
        if out.feedback is not None and out.feedback.exhausted:
            self.learner.end_of_feedback()  # as the learner's driver does on this state
        if out.weights is None or out.metrics is None:
            return
        steps, core = self.learner.env_steps, self.driver.core
        # The oracle scores each new model as it arrives, as in a distributed run.
        fields = out.metrics | self.oracle.recovery(core.model, self.cfg.reward.segment)
        fields |= self.learner.set_reward_weights(out.weights.arrays, out.weights.version)
        self.metrics.write(record("reward", steps, self.labels, fields))
        accuracy = out.stats.accuracy if out.stats else float("nan")
        self.say(
            f"step {steps}: feedback round {core.schedule.rounds}, labels {self.labels}, "
            f"accuracy {accuracy:.2f}, reward v{core.version}"
        )

    def updates(self) -> None:
        learner = self.learner
        for _ in range(learner.updates_owed()):
            update_metrics = learner.update()
            # By update count only (learner.publish_every_s is the distributed driver's): a time
            # bound would make the actor's policy, and so the run, depend on the machine's speed.
            if learner.publish_due() and (weights := learner.policy_weights()) is not None:
                self.actor.set_policy(*weights)
            if learner.updates % LEARNER_LOG_EVERY == 0:
                fields = learner_fields(learner, update_metrics)
                self.metrics.write(record("learner", learner.env_steps, self.labels, fields))

    def evaluate(self) -> None:
        if self.learner.env_steps < self.next_eval:
            return
        recording = self.videos if video_due(self.cfg.schedule, self.next_eval) else None
        episodes = self.cfg.schedule.eval_episodes
        evaluation, video_fields = videos.evaluate(self.actor, episodes, self.next_eval, recording)
        fields = eval_fields(evaluation, self.learner.reward_version) | video_fields
        rec = record("actor", self.next_eval, self.labels, fields)
        self.metrics.write(rec)
        self.result.evals.append(rec)
        self.say(f"step {self.next_eval}: eval return {evaluation.true_return:.1f}")
        self.next_eval += self.cfg.schedule.eval_every

    def save_learner(self) -> None:
        """The learner's last checkpoint, in a learner role's form (its core, the driver's keys,
        the ingest's): the policy that `zenpref export` reads, as from a distributed run."""
        learner = self.learner
        state = {"core": learner.state_dict(), "labels": self.labels, "done": True, "tracker": {}}
        state["per_actor"] = {"actor-0": learner.env_steps}
        Checkpointer(self.result.run_dir, "learner", self.cfg.to_json()).save(state)

    def close(self) -> None:
        self.metrics.close()
        if self.videos is not None:
            self.videos.close()
        self.actor.close()
        if self.driver is not None:
            self.driver.core.store.close()

    def finish(self) -> RunResult:
        result, learner = self.result, self.learner
        result.env_steps, result.updates = learner.env_steps, learner.updates
        result.labels = self.labels
        result.feedback_used = self.driver.core.schedule.used if self.driver else 0
        result.reward_version = self.driver.core.version if self.driver else 0
        result.policy_version = learner.policy_version
        result.finished = result.env_steps >= self.cfg.schedule.total_env_steps
        return result


def run_serial(
    cfg: ExperimentConfig,
    run_dir: str | Path,
    progress: Callable[[str], None] | None = None,
    on_tick: Callable[[RunResult], None] | None = None,
    wandb_settings: WandbSettings | None = None,
) -> RunResult:
    """`wandb_settings`: also log every metrics record to a wandb run (`run --wandb`)."""
    run_dir = prepare(cfg, run_dir)
    torch.set_num_threads(cfg.threads or os.cpu_count() or 1)
    started = time.time()
    say = progress or (lambda _msg: None)
    sink = open_sink(wandb_settings, cfg, run_dir, False, say)
    try:
        serial = SerialRun(cfg, run_dir, say, on_tick, sink)
    except BaseException:
        if sink is not None:  # SerialRun.close() would have; it never got it
            sink.close()
        raise
    result = serial.run()
    result.wall_s = time.time() - started
    return result
