"""The learner's driver: every protocol decision of the learner, with no bus.

The shell (service.py) hands it what arrived (trajectory chunks through the ingest, the roles
alive, the reward service's feedback state, reward weights) and the time; it runs the SAC
updates owed and says what to send: the flow (how far the actors may run ahead), policy weights,
checkpoints, metrics. It keeps what those answers rest on: the labels behind the reward model in
use, the steps taken in from each actor, whether the run is done. So each decision can be
tested by feeding it chunks, weights and clocks, without Zenoh.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from zenpref.common import wire
from zenpref.common.config import ExperimentConfig
from zenpref.common.shell import Report
from zenpref.common.types import Experience
from zenpref.common.weights import WeightsError
from zenpref.learner.core import LearnerCore

log = logging.getLogger("zenpref.learner")

UPDATE_BURST = 50  # updates between looks at the bus, so weights and flow stay fresh
FLOW_PERIOD_S = 0.02  # the flow is republished this often: actors pace against it

SendPolicy = Callable[[wire.Weights], None]


@dataclass
class LearnerOutgoing:
    """What one tick asks the shell to do, in this order: publish the flow, then checkpoint.

    Policy weights are not here: they go out through `send_policy` the moment they are made,
    in the middle of a burst of updates, so that actors get them while the burst goes on.
    """

    flow: wire.Flow | None = None
    checkpoint: bool = False
    rejections: list[tuple[str, str]] = field(default_factory=list)  # (reason, detail)
    idle: bool = False  # no update was owed: the shell may wait for input


class LearnerDriver:
    """The learner's protocol: the actors' gate and allowance, policy publication, reward
    versions and relabelling, checkpoints due, the done moment, the metrics.

    `incarnation` tells actors that this learner (re)started; `now` is the shell's monotonic
    clock at start, and every later `now` must come from the same clock.
    """

    def __init__(
        self,
        core: LearnerCore,
        cfg: ExperimentConfig,
        incarnation: int,
        now: float,
        update_burst: int = UPDATE_BURST,
        flow_period_s: float = FLOW_PERIOD_S,
    ) -> None:
        self.core, self.incarnation = core, incarnation
        self.update_burst, self.flow_period_s = update_burst, flow_period_s
        self.total = cfg.schedule.total_env_steps
        self.checkpoint_every = cfg.reliability.checkpoint_every_steps
        # No env step before the reward service and the oracle are alive (they would miss
        # trajectories); with the feedback barrier on, none past a due round until the reward
        # service has finished it, so that the distributed run follows the serial loop's schedule.
        self.required = {"reward", "oracle"} if cfg.uses_reward_model else set()
        self.barrier = cfg.learner.feedback_barrier and cfg.uses_reward_model
        self.ready = not self.required
        self.feedback: wire.FeedbackState | None = None
        self.labels = 0  # behind the reward weights taken last
        self.done = False
        self.per_actor: Counter[str] = Counter()
        self.over_budget = 0
        self.resumed = False
        self.last_metrics: dict[str, float] = {}
        self.next_checkpoint = self._checkpoint_after(core.env_steps)
        self._next_flow = -float("inf")
        self._rate_from = (0, now)

    # -- inputs --------------------------------------------------------------------------
    def observe(self, exp: Experience) -> None:
        """A chunk the ingest accepted (in sequence); raises LearnerError for one it refuses."""
        if self.core.env_steps >= self.total:
            self.over_budget += exp.length  # in flight when the budget was reached: unused
            return
        self.core.observe(exp)
        self.per_actor[exp.actor_id] += exp.length

    def roles_alive(self, roles: set[str]) -> bool:
        """The roles alive now; True when this opens the gate (fetch the feedback state then)."""
        if self.ready or not self.required <= roles:
            return False
        self.ready = True
        log.info("roles %s are up: actors may start", sorted(self.required))
        return True

    def on_feedback(self, state: wire.FeedbackState | None) -> None:
        """The reward service's newest feedback state (None: nothing new, the last one holds)."""
        self.feedback = state or self.feedback
        if state is not None and state.exhausted:
            self.core.end_of_feedback()

    # -- the loop ------------------------------------------------------------------------
    def start(self, send_policy: SendPolicy) -> LearnerOutgoing:
        """Before the first tick: the flow, and a resumed policy for late joiners and restarted
        actors at once."""
        if self.resumed and self.core.policy_version > 0:
            self._publish_policy(send_policy)
        return LearnerOutgoing(flow=self.flow())

    def tick(
        self, now: float, reward_weights: wire.Weights | None, send_policy: SendPolicy
    ) -> LearnerOutgoing:
        """One turn of the loop, after the ingest: take new reward weights, run the updates
        owed (at most a burst), then say whether the run is done and what else is due."""
        out = LearnerOutgoing()
        if reward_weights is not None:
            self._take_reward(reward_weights, out)
        core = self.core
        burst = min(core.updates_owed(), self.update_burst)
        for _ in range(burst):
            self.last_metrics |= core.update()
            if core.publish_due():
                self._publish_policy(send_policy)
        out.idle = burst == 0
        if not self.done and core.env_steps >= self.total and core.updates_owed() == 0:
            self.done = True
            self._publish_policy(send_policy)  # the final policy, which the last evaluation waits for
            out.flow = self.flow()
            log.info("learner done: %d env steps, %d updates", core.env_steps, core.updates)
        if core.env_steps >= self.next_checkpoint:
            out.checkpoint = True
            self.next_checkpoint = self._checkpoint_after(core.env_steps)
        if now >= self._next_flow:
            self._next_flow = now + self.flow_period_s
            out.flow = self.flow()
        return out

    # -- outputs -------------------------------------------------------------------------
    def allowance(self) -> int:
        """The env steps the actors may have sent, all together: the limiter's bound, held at 0
        until the roles are up and at a due feedback round while the barrier holds it."""
        if not self.ready:
            return 0
        allowance = self.core.limiter.insert_allowance(self.core.updates)
        state = self.feedback
        if self.barrier and state is not None and not state.exhausted and not state.needs_episodes:
            return min(allowance, state.next_at)
        return allowance

    def flow(self) -> wire.Flow:
        core = self.core
        return wire.Flow(
            received=core.env_steps,
            allowance=self.allowance(),
            updates=core.updates,
            policy_version=core.policy_version,
            reward_version=core.reward_version,
            labels=self.labels,
            done=self.done,
            per_actor=dict(self.per_actor),
            learner_incarnation=self.incarnation,
        )

    def heartbeat(self, now: float, seq_gaps: int) -> Report:
        core = self.core
        updates_from, time_from = self._rate_from
        rate = (core.updates - updates_from) / max(now - time_from, 1e-9)
        self._rate_from = (core.updates, now)
        fields = {f"learner/{k.replace('/', '_')}": v for k, v in self.last_metrics.items()}
        fields |= {
            "learner/updates": core.updates,
            "learner/policy_version": core.policy_version,
            "learner/reward_version": core.reward_version,
            "learner/updates_per_s": rate,
            "learner/buffer": len(core.buffer),
            "learner/phase": core.phase,
            "learner/done": self.done,
            "learner/seq_gaps": seq_gaps,
            "learner/over_budget_steps": self.over_budget,
            "learner/skipped_nonfinite": core.agent.skipped_nonfinite,
            "learner/nonfinite_policies": core.nonfinite_policies,
            "learner/actors": len(self.per_actor),
            "policy_version": core.policy_version,
            "reward_version": core.reward_version,
        }
        fields |= {f"learner/steps_from/{a}": n for a, n in self.per_actor.items()}
        return Report(core.env_steps, self.labels, fields)

    # -- checkpoints ---------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """What the checkpoint holds beside the core's state and the ingest's (keys as before)."""
        return {"labels": self.labels, "done": self.done, "per_actor": dict(self.per_actor)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume, after the core's own state is loaded: the next checkpoint counts from its env
        steps, and `start` republishes its policy."""
        self.labels, self.done = state["labels"], state["done"]
        self.per_actor = Counter(state["per_actor"])
        self.resumed = True
        self.next_checkpoint = self._checkpoint_after(self.core.env_steps)
        # The updates before the restart were not made at this run's rate.
        self._rate_from = (self.core.updates, self._rate_from[1])

    # -- decisions -----------------------------------------------------------------------
    def _take_reward(self, weights: wire.Weights, out: LearnerOutgoing) -> None:
        core = self.core
        if core.env_reward:
            return  # the sac-gt baseline learns from the environment's reward: no model
        held = core.reward_version
        try:
            # An older or equal version is not loaded (nothing is relabelled) by the core.
            self.last_metrics |= core.set_reward_weights(weights.arrays, weights.version)
        except WeightsError as err:
            out.rejections.append(("weights", f"reward v{weights.version}: {err}"))
            return
        # The reward service's count, even with a version already held: a restarted service
        # republishes its model with the labels stored since (as the learner always has).
        self.labels = weights.labels
        if weights.version > held:
            log.info(
                "reward v%d (%d labels): relabelled %d rows", weights.version, self.labels, len(core.buffer)
            )
        else:
            log.info(
                "reward v%d (%d labels): v%d already held, not relabelled", weights.version, self.labels, held
            )

    def _publish_policy(self, send_policy: SendPolicy) -> None:
        if (out := self.core.policy_weights()) is None:
            log.warning("policy weights hold NaN or inf: not published")
            return
        arrays, version = out
        send_policy(
            wire.Weights("policy", version, arrays, env_steps=self.core.env_steps, labels=self.labels)
        )

    def _checkpoint_after(self, env_steps: int) -> int:
        every = self.checkpoint_every
        return (env_steps // every + 1) * every
