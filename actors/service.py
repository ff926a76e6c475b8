"""The actor's service shell: policy weights and flow in, trajectory chunks and metrics out."""

from __future__ import annotations

import logging
import time
import zlib
from pathlib import Path

import torch

from zenpref.actors.core import ActorCore
from zenpref.common import wire
from zenpref.common.bus import Bus, Every
from zenpref.common.checkpoint import Checkpointer
from zenpref.common.config import ExperimentConfig
from zenpref.common.flow import may_send
from zenpref.common.metrics import eval_fields
from zenpref.common.weights import WeightsError
from zenpref.common.zenoh_config import BusSettings

log = logging.getLogger("zenpref.actor")


LOST_AFTER_S = 5.0  # sent steps the learner has not counted after this long are presumed lost
DONE_QUIET_S = 30.0  # a done learner's flow silent this long: the run is over, stop was missed


def actor_seed(seed: int, actor_id: str) -> int:
    """Each actor's streams differ, and the same actor id reproduces its own."""
    return (seed * 1_000_003 + zlib.crc32(actor_id.encode())) % 2**31


def eval_steps(cfg: ExperimentConfig) -> list[int]:
    every, total = cfg.schedule.eval_every, cfg.schedule.total_env_steps
    return list(range(every, total + 1, every))


def run_actor(
    cfg: ExperimentConfig,
    settings: BusSettings,
    actor_id: str,
    evaluator: bool = False,
    threads: int = 1,
    run_dir: str | Path | None = None,
) -> None:
    torch.set_num_threads(threads)
    core = ActorCore(
        actor_id,
        cfg.env,
        cfg.actor,
        cfg.learner.sac,
        actor_seed(cfg.seed, actor_id),
        incarnation=time.time_ns(),
        # A person labels from clips rendered of these states; a script needs none.
        record_physics=cfg.oracle.backend == "human",
    )
    spec = core.spec
    pending_evals = eval_steps(cfg) if evaluator else []
    checkpoints = Checkpointer(run_dir, actor_id, cfg.to_json())
    if (saved := checkpoints.load()) is not None:
        # The counters go on; the episodes in progress are not kept (a restarted actor starts
        # fresh ones, under a new incarnation, so no sequence number is reused).
        core.env_steps, core.episodes_done = saved["env_steps"], saved["episodes_done"]
        pending_evals = [s for s in pending_evals if s not in set(saved["evals_done"])]
        log.info("actor %s resumed: %d env steps, %d episodes", actor_id, core.env_steps, core.episodes_done)
    evals_done = sorted(set(eval_steps(cfg)) - set(pending_evals)) if evaluator else []

    def checkpoint() -> None:
        checkpoints.save(
            {"env_steps": core.env_steps, "episodes_done": core.episodes_done, "evals_done": evals_done}
        )

    with Bus(settings, cfg.name, "actor", actor_id) as bus:
        out = bus.publisher(bus.keys.traj(actor_id))
        policy = bus.latest(bus.keys.policy_weights, lambda p: wire.decode_weights(p, "policy"))
        flow_in = bus.latest(bus.keys.flow, wire.decode_flow)
        flow: wire.Flow | None = None
        sent = chunks_sent = 0
        waited = 0.0
        heartbeat, checkpoint_due = Every(2.0), Every(cfg.reliability.checkpoint_every_s)
        learner_incarnation = None
        last_received, last_progress, lost_steps = -1, time.monotonic(), 0
        last_flow_at = time.monotonic()
        ended = ""
        bus.ready()
        rate_steps, rate_time = 0, time.monotonic()
        log.info("actor %s up: %s, %d envs", actor_id, spec.task, cfg.actor.envs)
        while not bus.stop_requested:
            weights = policy.poll()
            if weights is not None:
                try:
                    core.set_policy(weights.arrays, weights.version)
                except WeightsError as err:
                    bus.rejections.add("weights", f"policy v{weights.version}: {err}")
            fresh = flow_in.poll()
            flow = fresh or flow
            if flow is None:  # the learner is not up yet
                time.sleep(0.01)
                continue
            received_from_me = flow.per_actor.get(actor_id, 0)
            now = time.monotonic()
            if fresh is not None:
                last_flow_at = now
            elif flow.done and not pending_evals and now - last_flow_at > DONE_QUIET_S:
                # A done learner publishes its flow until it is stopped: silence this long means
                # the run is over and its stop never came (the launcher, which serves it to late
                # askers, is gone too). Nothing is left for this actor to do.
                ended = f"the learner was done and its flow silent for {now - last_flow_at:.0f}s"
                break
            if flow.learner_incarnation != learner_incarnation:
                # A (re)started learner: what it never took in is not in flight any more.
                learner_incarnation = flow.learner_incarnation
                sent = received_from_me
            if received_from_me != last_received or sent <= received_from_me:
                last_received, last_progress = received_from_me, now
            elif fresh is not None and now - last_progress > LOST_AFTER_S:
                # The learner is reachable (its flow is fresh) yet has not counted what this
                # actor sent for a while: those chunks were lost (a link that was cut and
                # closed). Counting them in flight for ever would hold this actor back for
                # good. While no flow arrives (a partition) nothing is presumed: the actor
                # waits, its unsent chunks queued, rather than send into the void.
                log.warning("%d env steps sent but never received: presumed lost", sent - received_from_me)
                lost_steps += sent - received_from_me
                sent = received_from_me
            if (
                pending_evals
                and flow.received >= pending_evals[0]
                and (pending_evals[0] < cfg.schedule.total_env_steps or flow.done)
            ):
                step_mark = pending_evals.pop(0)
                result = core.evaluate(cfg.schedule.eval_episodes, step_mark)
                bus.publish_metrics(step_mark, flow.labels, eval_fields(result, flow.reward_version))
                evals_done.append(step_mark)
                checkpoint()
                continue
            lagging = cfg.actor.max_policy_lag > 0 and (
                flow.policy_version - core.policy_version > cfg.actor.max_policy_lag
            )
            if (
                flow.done
                or lagging
                or not may_send(flow.received, flow.allowance, sent, flow.per_actor.get(actor_id, 0))
            ):
                time.sleep(0.002)
                waited += 0.002
                continue
            for chunk in core.step():
                out.put(wire.encode_trajectory(chunk))
                sent += chunk.experience.length
                chunks_sent += 1
            if checkpoints.path is not None and checkpoint_due():
                checkpoint()
            if heartbeat():
                now = time.monotonic()
                rate = (core.env_steps - rate_steps) / max(now - rate_time, 1e-9)
                rate_steps, rate_time = core.env_steps, now
                bus.publish_metrics(
                    flow.received,
                    flow.labels,
                    {
                        "actor/env_steps": core.env_steps,
                        "actor/env_steps_per_s": rate,
                        "actor/chunks_sent": chunks_sent,
                        "actor/episodes": core.episodes_done,
                        "actor/waiting_s": waited,
                        "actor/lost_steps": lost_steps,
                        "policy_version": core.policy_version,
                        "reward_version": flow.reward_version,
                    },
                )
        if checkpoints.path is not None:
            checkpoint()
        log.info("actor %s stopping: %s", actor_id, bus.stop_reason or ended)
    core.close()
