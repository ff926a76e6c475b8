"""The learner's service shell: trajectories and reward weights in; policy, flow, metrics out."""

from __future__ import annotations

import logging
import time
from collections import Counter
from pathlib import Path

import torch

from zenpref.common import wire
from zenpref.common.bus import Bus, Every
from zenpref.common.checkpoint import Checkpointer
from zenpref.common.config import ExperimentConfig
from zenpref.common.envs import probe_spec
from zenpref.common.ingest import SequenceTracker
from zenpref.common.weights import WeightsError
from zenpref.common.zenoh_config import BusSettings
from zenpref.learner.core import LearnerCore, LearnerError

log = logging.getLogger("zenpref.learner")

UPDATE_BURST = 50  # updates between looks at the bus, so weights and flow stay fresh


class Gate:
    """What holds the actors back besides the limiter: roles not up yet, a due feedback round.

    No env step is taken before the reward service and the oracle are alive (they would miss
    trajectories), and with the feedback barrier on, none past a due round until the reward
    service has finished it, so that the distributed run follows the serial loop's schedule.
    """

    def __init__(self, bus: Bus, cfg: ExperimentConfig) -> None:
        self.bus = bus
        self.required = {"reward", "oracle"} if cfg.uses_reward_model else set()
        self.barrier = cfg.learner.feedback_barrier and cfg.uses_reward_model
        self.ready = not self.required
        self.feedback: wire.FeedbackState | None = None
        self._feedback_in = bus.latest(bus.keys.feedback, wire.decode_feedback)
        self._check = Every(0.5)

    def poll(self) -> None:
        if not self.ready and self._check():
            missing = self.required - self.bus.alive_roles()
            if not missing:
                self.ready = True
                self.feedback = self._feedback_in.fetch() or self.feedback
                log.info("roles %s are up: actors may start", sorted(self.required))
        self.feedback = self._feedback_in.poll() or self.feedback

    def cap(self, allowance: int) -> int:
        if not self.ready:
            return 0
        state = self.feedback
        if self.barrier and state is not None and not state.exhausted and not state.needs_episodes:
            return min(allowance, state.next_at)
        return allowance


def run_learner(
    cfg: ExperimentConfig, settings: BusSettings, threads: int = 1, run_dir: str | Path | None = None
) -> None:
    torch.set_num_threads(threads)
    spec = probe_spec(cfg.env.task, cfg.env.metaworld_mode)
    core = LearnerCore(spec, cfg.learner, cfg.schedule, cfg.reward, seed=cfg.seed + 2)
    checkpoints = Checkpointer(run_dir, "learner", cfg.to_json())
    saved = checkpoints.load()
    decode = wire.experience_decoder(cfg.learner.reward_source, spec.obs_dim, spec.act_dim)
    total = cfg.schedule.total_env_steps
    with Bus(settings, cfg.name, "learner", "learner") as bus:
        inbox = bus.trajectories(decode)
        reward_in = bus.latest(bus.keys.reward_weights, lambda p: wire.decode_weights(p, "reward"))
        policy_out = bus.serve_latest(bus.keys.policy_weights)
        flow_out = bus.serve_latest(bus.keys.flow)
        # Actors joining from other machines fetch the experiment's config from here.
        bus.serve_latest(bus.keys.config).put(wire.encode_config(cfg.to_json()))
        gate = Gate(bus, cfg)
        tracker = SequenceTracker()
        per_actor: Counter[str] = Counter()
        labels, done = 0, False
        over_budget = 0
        incarnation = time.time_ns()
        if saved is not None:
            core.load_state_dict(saved["core"])
            labels, done = saved["labels"], saved["done"]
            per_actor.update(saved["per_actor"])
            vars(tracker).update(saved["tracker"])
            log.info(
                "resumed from %s: %d env steps, %d updates", checkpoints.path, core.env_steps, core.updates
            )
        every = cfg.reliability.checkpoint_every_steps
        next_checkpoint = (core.env_steps // every + 1) * every

        def checkpoint() -> None:
            state = {
                "core": core.state_dict(),
                "labels": labels,
                "done": done,
                "per_actor": dict(per_actor),
                "tracker": {k: (dict(v) if isinstance(v, dict) else v) for k, v in vars(tracker).items()},
            }
            checkpoints.save(state)

        flow_tick, heartbeat = Every(0.02), Every(2.0)
        last_metrics: dict[str, float] = {}
        rate_updates, rate_time = 0, time.monotonic()

        def publish_policy() -> None:
            if (out := core.policy_weights()) is None:
                log.warning("policy weights hold NaN or inf: not published")
                return
            arrays, version = out
            weights = wire.Weights("policy", version, arrays, env_steps=core.env_steps, labels=labels)
            policy_out.put(wire.encode_weights(weights))

        def publish_flow() -> None:
            flow = wire.Flow(
                received=core.env_steps,
                allowance=gate.cap(core.limiter.insert_allowance(core.updates)),
                updates=core.updates,
                policy_version=core.policy_version,
                reward_version=core.reward_version,
                labels=labels,
                done=done,
                per_actor=dict(per_actor),
                learner_incarnation=incarnation,
            )
            flow_out.put(wire.encode_flow(flow))

        if saved is not None and core.policy_version > 0:
            publish_policy()  # late joiners and restarted actors get the resumed policy at once
        publish_flow()
        bus.ready()
        log.info("learner up: %s, replay %d", spec.task, cfg.learner.replay_capacity)
        while not bus.stop_requested:
            gate.poll()
            for exp in inbox.drain(5000):
                if not tracker.accept(exp.actor_id, exp.incarnation, exp.seq):
                    bus.rejections.add("replay", f"{exp.actor_id} seq {exp.seq}")
                    continue
                if core.env_steps >= total:
                    over_budget += exp.length  # in flight when the budget was reached: unused
                    continue
                try:
                    core.observe(exp)
                except LearnerError as err:
                    bus.rejections.add("truth", str(err))
                    continue
                per_actor[exp.actor_id] += exp.length

            weights = None if core.env_reward else reward_in.poll()
            if weights is not None:
                try:
                    last_metrics |= core.set_reward_weights(weights.arrays, weights.version)
                    labels = weights.labels
                    log.info(
                        "reward v%d (%d labels): relabelled %d rows",
                        weights.version,
                        labels,
                        len(core.buffer),
                    )
                except WeightsError as err:
                    bus.rejections.add("weights", f"reward v{weights.version}: {err}")

            burst = min(core.updates_owed(), UPDATE_BURST)
            for _ in range(burst):
                last_metrics |= core.update()
                if core.publish_due():
                    publish_policy()

            if not done and core.env_steps >= total and core.updates_owed() == 0:
                done = True
                publish_policy()
                publish_flow()
                log.info("learner done: %d env steps, %d updates", core.env_steps, core.updates)
            if checkpoints.path is not None and core.env_steps >= next_checkpoint:
                checkpoint()
                next_checkpoint = (core.env_steps // every + 1) * every
            if flow_tick():
                publish_flow()
            if heartbeat():
                now = time.monotonic()
                rate = (core.updates - rate_updates) / max(now - rate_time, 1e-9)
                rate_updates, rate_time = core.updates, now
                fields = {f"learner/{k.replace('/', '_')}": v for k, v in last_metrics.items()}
                fields |= {
                    "learner/updates": core.updates,
                    "learner/policy_version": core.policy_version,
                    "learner/reward_version": core.reward_version,
                    "learner/updates_per_s": rate,
                    "learner/buffer": len(core.buffer),
                    "learner/phase": core.phase,
                    "learner/done": done,
                    "learner/seq_gaps": tracker.gaps,
                    "learner/over_budget_steps": over_budget,
                    "learner/skipped_nonfinite": core.agent.skipped_nonfinite,
                    "learner/nonfinite_policies": core.nonfinite_policies,
                    **checkpoints.fields("learner"),
                    "learner/actors": len(per_actor),
                    "policy_version": core.policy_version,
                    "reward_version": core.reward_version,
                }
                fields |= {f"learner/steps_from/{a}": n for a, n in per_actor.items()}
                bus.publish_metrics(core.env_steps, labels, fields)
            if burst == 0:
                inbox.wait(0.005)
        if checkpoints.path is not None:
            checkpoint()
        log.info("learner stopping: %s", bus.stop_reason)
