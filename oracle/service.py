"""The oracle's service shell: ground truth from the trajectory stream, answers on request."""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import zenoh

from zenpref.common import wire
from zenpref.common.bus import Bus, Every
from zenpref.common.checkpoint import Checkpointer
from zenpref.common.config import ExperimentConfig
from zenpref.common.envs import probe_spec
from zenpref.common.ingest import SequenceTracker
from zenpref.common.reward_model import RewardEnsemble
from zenpref.common.types import Answer
from zenpref.common.weights import WeightsError, load_arrays
from zenpref.common.zenoh_config import BusSettings
from zenpref.oracle.core import OracleBackend, OracleCore

log = logging.getLogger("zenpref.oracle")

ANSWER_CACHE = 100_000  # answers kept so a repeated question gets the same answer


def make_backend(name: str, cfg: ExperimentConfig, episode_length: int) -> OracleBackend:
    if name == "scripted":
        return OracleCore(cfg.oracle, episode_length, seed=cfg.seed + 4)
    raise ValueError(f"unknown oracle backend {name!r}; available: scripted")


def run_oracle(
    cfg: ExperimentConfig,
    settings: BusSettings,
    backend: str = "scripted",
    run_dir: str | Path | None = None,
) -> None:
    spec = probe_spec(cfg.env.task, cfg.env.metaworld_mode)
    core = make_backend(backend, cfg, spec.max_episode_steps)
    answered: OrderedDict[str, Answer] = OrderedDict()
    tracker = SequenceTracker()
    checkpoints = Checkpointer(run_dir, "oracle", cfg.to_json())
    if (saved := checkpoints.load()) is not None:
        # The truth it had seen and the answers it gave: asked again, it answers the same.
        core.load_state_dict(saved["core"])
        answered.update(saved["answered"])
        vars(tracker).update(saved["tracker"])
        log.info("oracle resumed from %s: %d answers", checkpoints.path, len(answered))

    def checkpoint() -> None:
        tracker_state = {k: (dict(v) if isinstance(v, dict) else v) for k, v in vars(tracker).items()}
        checkpoints.save({"core": core.state_dict(), "answered": answered, "tracker": tracker_state})

    with Bus(settings, cfg.name, "oracle", "oracle") as bus:
        inbox = bus.inbox(bus.keys.traj_all, lambda p: wire.decode_trajectory(p, spec.obs_dim, spec.act_dim))
        queryable = bus.session.declare_queryable(bus.keys.oracle, zenoh.handlers.FifoChannel(256))
        # Reward recovery needs the truth, so it is measured here: each new reward model is
        # scored against the true returns of recent segments.
        reward_in = bus.latest(bus.keys.reward_weights, lambda p: wire.decode_weights(p, "reward"))
        model = RewardEnsemble.from_config(spec.obs_dim, spec.act_dim, cfg.reward)
        heartbeat, checkpoint_due = Every(2.0), Every(cfg.reliability.checkpoint_every_s)
        bus.ready()

        def take_in() -> None:
            for chunk in inbox.drain():
                exp = chunk.experience
                if not tracker.accept(exp.actor_id, exp.incarnation, exp.seq):
                    bus.rejections.add("replay", f"{exp.actor_id} seq {exp.seq}")
                    continue
                try:
                    core.observe(chunk)
                except ValueError as err:
                    bus.rejections.add("truth", str(err))

        log.info("oracle up: %s teacher", cfg.oracle.teacher)
        while not bus.stop_requested:
            take_in()
            query = queryable.try_recv()
            if query is None:
                inbox.wait(0.005)
            else:
                with query:
                    answer_query(query, core, answered, bus, take_in)
            weights = reward_in.poll()
            if weights is not None:
                try:
                    load_arrays(model, weights.arrays)
                except WeightsError as err:
                    bus.rejections.add("weights", f"reward v{weights.version}: {err}")
                else:
                    take_in()
                    fields = core.recovery(model, cfg.reward.segment) | {"reward_version": weights.version}
                    bus.publish_metrics(weights.env_steps, weights.labels, fields)
            if checkpoints.path is not None and checkpoint_due():
                checkpoint()
            if heartbeat():
                bus.publish_metrics(
                    0,
                    0,
                    {
                        "oracle/answered": len(answered),
                        "oracle/pending": len(core.pending()),
                        "oracle/backend": core.name,
                        **checkpoints.fields("oracle"),
                    },
                )
        queryable.undeclare()
        if checkpoints.path is not None:
            checkpoint()
        log.info("oracle stopping: %s", bus.stop_reason)


def answer_query(
    query: zenoh.Query,
    core: OracleBackend,
    answered: OrderedDict,
    bus: Bus,
    take_in: Callable[[], None],
) -> None:
    payload = query.payload
    try:
        queries = wire.decode_queries(payload.to_bytes() if payload is not None else b"")
    except wire.WireError as err:
        bus.rejections.add(err.reason, f"oracle query: {err}")
        query.reply_err(str(err).encode())
        return
    take_in()  # the segments asked about may still be on their way in
    fresh = [q for q in queries if q.query_id not in answered]
    new_answers, missing = core.answer(fresh) if fresh else ([], [])
    for answer in new_answers:
        answered[answer.query_id] = answer
    while len(answered) > ANSWER_CACHE:
        answered.popitem(last=False)
    batch = wire.AnswerBatch(
        answers=[answered[q.query_id] for q in queries if q.query_id in answered],
        pending=[q.query_id for q in queries if q.query_id in set(core.pending())],
        missing=[q.query_id for q in missing],
    )
    query.reply(bus.keys.oracle, wire.encode_answers(batch))
