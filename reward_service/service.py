"""The reward service's shell: trajectories in, queries to the oracle, reward weights out."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import torch

from zenpref.common import wire
from zenpref.common.bus import Bus, Every
from zenpref.common.checkpoint import Checkpointer
from zenpref.common.config import ExperimentConfig
from zenpref.common.envs import probe_spec
from zenpref.common.ingest import SequenceTracker
from zenpref.common.weights import all_finite
from zenpref.common.zenoh_config import BusSettings
from zenpref.reward_service.bank import BankError
from zenpref.reward_service.core import RewardCore
from zenpref.reward_service.label_store import LabelStore

log = logging.getLogger("zenpref.reward")

ORACLE_POLL_S = 0.2
MISSING_TIMEOUT_S = 10.0  # a segment the oracle never saw is given up on after this
TOP_UPS_PER_ROUND = 20  # rounds of replacement queries for those given up on (each excludes episodes)
QUERIES_PER_REQUEST = 500


class OracleClient:
    """Asks the oracle about the open queries; idempotent, so asking again is always safe."""

    def __init__(self, bus: Bus, timeout: float = 5.0) -> None:
        self.bus, self.timeout = bus, timeout

    def ask(self, queries: list[wire.Query]) -> list[wire.AnswerBatch]:
        batches = []
        for start in range(0, len(queries), QUERIES_PER_REQUEST):
            part = queries[start : start + QUERIES_PER_REQUEST]
            replies = self.bus.session.get(
                self.bus.keys.oracle, payload=wire.encode_queries(part), timeout=self.timeout
            )
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    batches.append(wire.decode_answers(reply.ok.payload.to_bytes()))
                except wire.WireError as err:
                    self.bus.rejections.add(err.reason, f"oracle reply: {err}")
        return batches


def run_reward(cfg: ExperimentConfig, settings: BusSettings, run_dir: str | Path, threads: int = 1) -> None:
    torch.set_num_threads(threads)
    spec = probe_spec(cfg.env.task, cfg.env.metaworld_mode)
    store = LabelStore(Path(run_dir) / "labels.sqlite")
    core = RewardCore(spec, cfg.reward, cfg.schedule, store, seed=cfg.seed + 3)
    checkpoints = Checkpointer(run_dir, "reward", cfg.to_json())
    saved = checkpoints.load()
    # The run's env steps are the learner's count (its flow): one count for every role, which
    # after a resume restarts from the learner's checkpoint, so the steps the actors take
    # again are not counted twice and rounds come at the configured steps.
    env_steps = 0
    if saved is not None:
        core.load_state_dict(saved["core"])
        log.info("resumed from %s: reward v%d, %d labels", checkpoints.path, core.version, core.labels)
    with Bus(settings, cfg.name, "reward", "reward") as bus:
        inbox = bus.trajectories(lambda p: wire.decode_experience(p, spec.obs_dim, spec.act_dim))
        weights_out = bus.serve_latest(bus.keys.reward_weights)
        feedback_out = bus.serve_latest(bus.keys.feedback)
        oracle = OracleClient(bus)
        # The learner's flow: the run's env-step count, and the reward version it holds (so a
        # restarted service never republishes a version number already used).
        flow_in = bus.latest(bus.keys.flow, wire.decode_flow)
        published: wire.FeedbackState | None = None

        def publish_feedback(force: bool = False) -> None:
            nonlocal published
            state = wire.FeedbackState(
                rounds=core.schedule.rounds,
                next_at=core.schedule.next_at,
                exhausted=core.schedule.exhausted,
                labels=core.labels,
                needs_episodes=core.needs_episodes(env_steps),
            )
            if force or state != published:
                feedback_out.put(wire.encode_feedback(state))
                published = state

        tracker = SequenceTracker()
        if saved is not None:
            vars(tracker).update(saved["tracker"])
        missing_since: dict[str, float] = {}
        refused: dict[str, str] = {}  # query id -> why its answer could not be taken
        poll, heartbeat = Every(ORACLE_POLL_S), Every(2.0)
        top_ups = 0
        nonfinite_models = 0
        last_trained = time.monotonic()

        def publish_weights() -> None:
            weights = wire.Weights(
                "reward", core.version, core.weights(), env_steps=env_steps, labels=core.labels
            )
            weights_out.put(wire.encode_weights(weights))

        def checkpoint() -> None:
            tracker_state = {k: (dict(v) if isinstance(v, dict) else v) for k, v in vars(tracker).items()}
            checkpoints.save({"core": core.state_dict(), "tracker": tracker_state})

        if core.version > 0:
            publish_weights()  # the resumed model, for a learner that has not got it yet
        publish_feedback(force=True)
        bus.ready()
        log.info("reward service up: %s, %d labels stored", spec.task, core.labels)
        while not bus.stop_requested:
            for exp in inbox.drain(5000):
                if not tracker.accept(exp.actor_id, exp.incarnation, exp.seq):
                    bus.rejections.add("replay", f"{exp.actor_id} seq {exp.seq}")
                    continue
                try:
                    core.observe(exp)
                except BankError as err:
                    bus.rejections.add("bank", str(err))
            if (flow := flow_in.poll()) is not None:
                env_steps = flow.received
                core.version = max(core.version, flow.reward_version)

            if not core.in_round and (count := core.queries_due(env_steps)):
                asked = core.make_queries(count, env_steps)
                missing_since.clear()
                top_ups = 0
                log.info(
                    "round %d: %d new queries at env step %d (%d queued at the teacher)",
                    core.schedule.rounds,
                    sum(q.purpose == "train" for q in asked),
                    env_steps,
                    len(core.deferred),
                )
            if (core.round_open or core.deferred) and poll():
                now = time.monotonic()
                for batch in oracle.ask(core.open_queries()):
                    for answer in batch.answers:
                        core.record(answer)
                        refused.pop(answer.query_id, None)
                    for query_id in batch.pending:
                        core.defer(query_id)  # a person has it queued: the round goes on
                    for query_id, reason in batch.refused.items():
                        # Answered, but not as the wire carries answers: the oracle keeps it;
                        # here it stays open (asked again each poll) and is reported.
                        core.defer(query_id)
                        if query_id not in refused:
                            log.warning("the oracle's answer to %s was refused: %s", query_id, reason)
                        refused[query_id] = reason
                    dropped = 0
                    for query_id in batch.missing:
                        if now - missing_since.setdefault(query_id, now) > MISSING_TIMEOUT_S:
                            dropped += core.drop(query_id)
                    if dropped and top_ups < TOP_UPS_PER_ROUND and core.in_round:
                        # E.g. a restarted oracle that lost the truth of older episodes.
                        top_ups += 1
                        replaced = core.top_up(dropped)
                        log.info(
                            "%d queries the oracle cannot answer: %d asked instead", dropped, len(replaced)
                        )
            stats = None
            if core.in_round and not core.round_open:
                stats = core.finish_round()
                if stats is None:
                    log.info("round %d closed with no label yet: training waits", core.schedule.rounds - 1)
                publish_feedback()
            elif core.untrained and (
                core.untrained >= cfg.reward.partial_train_labels
                or time.monotonic() - last_trained > cfg.reward.partial_train_s
            ):
                stats = core.train_partial()  # late answers: train now, not at the next round
            if stats is not None:
                last_trained = time.monotonic()
                if all_finite(core.weights()):
                    # Checkpoint first: a restart never republishes an older version.
                    checkpoint()
                    publish_weights()
                else:
                    nonfinite_models += 1
                    log.warning("reward v%d holds NaN or inf: not published", core.version)
                publish_feedback()
                fields = stats.metrics() | {
                    "reward/version": core.version,
                    "reward/feedback_used": core.schedule.used,
                    "reward/round": core.schedule.rounds,
                    "reward/deferred_queries": len(core.deferred),
                    "reward_version": core.version,
                }
                bus.publish_metrics(env_steps, core.labels, fields)
                log.info(
                    "reward v%d: %d labels, accuracy %.2f",
                    core.version,
                    core.labels,
                    stats.accuracy,
                )
            publish_feedback()
            if heartbeat():
                publish_feedback(force=True)
                bus.publish_metrics(
                    env_steps,
                    core.labels,
                    {
                        "reward/feedback_used": core.schedule.used,
                        "reward/pending_queries": len(core.pending),
                        "reward/deferred_queries": len(core.deferred),
                        "reward/refused_answers": len(refused),
                        "reward/bank_episodes": len(core.bank),
                        "reward/seq_gaps": tracker.gaps,
                        "reward/skipped_nonfinite": core.trainer.skipped_nonfinite,
                        "reward/nonfinite_models": nonfinite_models,
                        **checkpoints.fields("reward"),
                        "reward/version": core.version,
                        "reward_version": core.version,
                    },
                )
            if not core.in_round:
                inbox.wait(0.01)
        if checkpoints.path is not None:
            checkpoint()
        log.info("reward service stopping: %s", bus.stop_reason)
    store.close()
