"""The oracle's service shell: ground truth from the trajectory stream, answers on request."""

from __future__ import annotations

import contextlib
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
from zenpref.oracle.clips import ClipRenderer, choose_gl_backend
from zenpref.oracle.core import OracleBackend, OracleCore
from zenpref.oracle.human import HumanBackend
from zenpref.oracle.journal import VoteJournal
from zenpref.oracle.web import LabellingServer
from zenpref.oracle.web_settings import WebSettings

log = logging.getLogger("zenpref.oracle")

ANSWER_CACHE = 100_000  # answers kept so a repeated question gets the same answer


def make_backend(cfg: ExperimentConfig, episode_length: int, run_dir: str | Path | None) -> OracleBackend:
    if cfg.oracle.backend == "scripted":
        return OracleCore(cfg.oracle, episode_length, seed=cfg.seed + 4)
    if cfg.oracle.backend == "human":
        journal = VoteJournal(Path(run_dir or ".") / "human_votes.sqlite")
        return HumanBackend(cfg.oracle, episode_length, seed=cfg.seed + 4, journal=journal)
    raise ValueError(f"unknown oracle backend {cfg.oracle.backend!r}; available: scripted, human")


def run_oracle(
    cfg: ExperimentConfig,
    settings: BusSettings,
    run_dir: str | Path | None = None,
    web: WebSettings | None = None,
) -> None:
    human = cfg.oracle.backend == "human"
    if human:
        choose_gl_backend()  # before anything imports MuJoCo
    spec = probe_spec(cfg.env.task, cfg.env.metaworld_mode)
    core = make_backend(cfg, spec.max_episode_steps, run_dir)
    page: LabellingServer | None = None
    if isinstance(core, HumanBackend):
        clips = ClipRenderer(cfg.env, cfg.oracle)
        clips.check()  # no clips, no labels: fail now, with what to install, not on the first query
        about = {"name": cfg.name, "method": cfg.method, "task": cfg.env.task}
        page = LabellingServer(web or WebSettings(), core, clips, cfg.reward.max_feedback, about)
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

    # The page (and its GL context) goes down however the loop ends, a Ctrl-C included.
    with Bus(settings, cfg.name, "oracle", "oracle") as bus, page or contextlib.nullcontext():
        inbox = bus.trajectories(lambda p: wire.decode_trajectory(p, spec.obs_dim, spec.act_dim))
        queryable = bus.session.declare_queryable(bus.keys.oracle, zenoh.handlers.FifoChannel(256))
        # Reward recovery needs the truth, so it is measured here: each new reward model is
        # scored against the true returns of recent segments.
        reward_in = bus.latest(bus.keys.reward_weights, lambda p: wire.decode_weights(p, "reward"))
        model = RewardEnsemble.from_config(spec.obs_dim, spec.act_dim, cfg.reward)
        heartbeat, checkpoint_due = Every(2.0), Every(cfg.reliability.checkpoint_every_s)
        # The page's learning curve: the evaluator actor's records.
        evals = bus.inbox(bus.keys.metrics("actor"), wire.decode_metrics, capacity=1000) if page else None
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

        log.info("oracle up: %s", core.name)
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
                    if checkpoints.path is not None:
                        # The reward service checkpointed its bank before publishing this
                        # version: keeping the truth now means a run resumed from both can
                        # label every episode that bank holds (else its next round is cut).
                        checkpoint()
                    fields = core.recovery(model, cfg.reward.segment) | {"reward_version": weights.version}
                    bus.publish_metrics(weights.env_steps, weights.labels, fields)
                    if isinstance(core, HumanBackend):
                        core.reward_version = weights.version
            if evals is not None and isinstance(core, HumanBackend):
                for rec in evals.drain():
                    if isinstance(rec.get("eval/true_return"), int | float):
                        core.curve.append((int(rec["env_steps"]), float(rec["eval/true_return"])))
            if checkpoints.path is not None and checkpoint_due():
                checkpoint()
            if heartbeat():
                bus.publish_metrics(
                    0,
                    0,
                    {
                        "oracle/answered": len(answered),
                        "oracle/pending": len(core.pending()),
                        "oracle/refused_answers": len(core.refused),
                        "oracle/backend": core.name,
                        **(page.metrics() if page else {}),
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
        try:
            wire.check_answer(answer)
        except wire.WireError as err:
            # Never dropped: the backend keeps it (a person's votes are in the journal), the
            # reward service hears why and keeps the query open, and it is asked again.
            if answer.query_id not in core.refused:
                log.warning("answer to %s refused by the wire, kept: %s", answer.query_id, err)
            core.refused[answer.query_id] = str(err)
            continue
        core.refused.pop(answer.query_id, None)
        answered[answer.query_id] = answer
    while len(answered) > ANSWER_CACHE:
        answered.popitem(last=False)
    waiting = set(core.pending())
    batch = wire.AnswerBatch(
        answers=[answered[q.query_id] for q in queries if q.query_id in answered],
        pending=[q.query_id for q in queries if q.query_id in waiting],
        missing=[q.query_id for q in missing],
        refused={q.query_id: core.refused[q.query_id] for q in queries if q.query_id in core.refused},
    )
    query.reply(bus.keys.oracle, wire.encode_answers(batch))
