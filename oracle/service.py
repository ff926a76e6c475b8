"""The oracle's service shell: ground truth from the trajectory stream, answers on request.

What an answer is (cached, refused, pending, missing) is decided in answers.py; this file
moves bytes: the bus, the ingest, the queryable, the page, heartbeats and checkpoints."""

from __future__ import annotations

import contextlib
import logging
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import zenoh

from zenpref.common import wire
from zenpref.common.bus import Bus
from zenpref.common.checkpoint import Checkpointer
from zenpref.common.config import ExperimentConfig
from zenpref.common.envs import probe_spec
from zenpref.common.ingest import Ingest
from zenpref.common.reward_model import RewardEnsemble
from zenpref.common.shell import RoleShell
from zenpref.common.types import Answer
from zenpref.common.weights import WeightsError, load_arrays
from zenpref.common.zenoh_config import BusSettings
from zenpref.oracle.answers import answer_batch
from zenpref.oracle.clips import ClipRenderer, choose_gl_backend
from zenpref.oracle.core import OracleBackend
from zenpref.oracle.human import HumanBackend
from zenpref.oracle.web import LabellingServer
from zenpref.oracle.web_settings import WebSettings
from zenpref.runtime import build

log = logging.getLogger("zenpref.oracle")


def run_oracle(
    cfg: ExperimentConfig,
    settings: BusSettings,
    run_dir: str | Path | None = None,
    web: WebSettings | None = None,
) -> None:
    if cfg.oracle.backend == "human":
        choose_gl_backend()  # before anything imports MuJoCo
    spec = probe_spec(cfg.env.task, cfg.env.metaworld_mode)
    core = build.oracle(cfg, spec.max_episode_steps, run_dir)
    page: LabellingServer | None = None
    if isinstance(core, HumanBackend):
        clips = ClipRenderer(cfg.env, cfg.oracle)
        clips.check()  # no clips, no labels: fail now, with what to install, not on the first query
        about = {"name": cfg.name, "method": cfg.method, "task": cfg.env.task}
        page = LabellingServer(web or WebSettings(), core, clips, cfg.reward.max_feedback, about)
    checkpoints = Checkpointer(run_dir, "oracle", cfg.to_json())
    # The page (and its GL context) goes down however the loop ends, a Ctrl-C included.
    with Bus(settings, cfg.name, "oracle", "oracle") as bus, page or contextlib.nullcontext():
        inbox = bus.trajectories(lambda p: wire.decode_trajectory(p, spec.obs_dim, spec.act_dim))
        ingest = Ingest(inbox, core.observe, bus.rejections, (ValueError,), "truth", lambda c: c.experience)
        shell = OracleShell(cfg, bus, core, ingest, checkpoints, page)
        shell.resume()
        shell.serve()
        log.info("oracle stopping: %s", bus.stop_reason)


class OracleShell(RoleShell):
    def __init__(
        self,
        cfg: ExperimentConfig,
        bus: Bus,
        core: OracleBackend,
        ingest: Ingest,
        checkpoints: Checkpointer,
        page: LabellingServer | None,
    ) -> None:
        super().__init__(bus, checkpoints, cfg.reliability.checkpoint_every_s)
        self.cfg, self.core, self.ingest, self.page = cfg, core, ingest, page
        self.answered: OrderedDict[str, Answer] = OrderedDict()
        spec = probe_spec(cfg.env.task, cfg.env.metaworld_mode)
        self.queryable = bus.session.declare_queryable(bus.keys.oracle, zenoh.handlers.FifoChannel(256))
        # Reward recovery needs the truth, so it is measured here: each new reward model is
        # scored against the true returns of recent segments.
        self.reward_in = bus.latest(bus.keys.reward_weights, lambda p: wire.decode_weights(p, "reward"))
        self.model = RewardEnsemble.from_config(spec.obs_dim, spec.act_dim, cfg.reward)
        # The page's learning curve: the evaluator actor's records.
        self.evals = (
            bus.inbox(bus.keys.metrics("actor"), wire.decode_metrics, capacity=1000) if page else None
        )

    def resume(self) -> None:
        if (saved := self.checkpoints.load()) is None:
            return
        # The truth it had seen and the answers it gave: asked again, it answers the same.
        self.core.load_state_dict(saved["core"])
        self.answered.update(saved["answered"])
        self.ingest.load_state_dict(saved["tracker"])
        log.info("oracle resumed from %s: %d answers", self.checkpoints.path, len(self.answered))

    def state(self) -> dict:
        return {
            "core": self.core.state_dict(),
            "answered": self.answered,
            "tracker": self.ingest.state_dict(),
        }

    def start(self) -> None:
        log.info("oracle up: %s", self.core.name)

    def turn(self) -> str:
        self.ingest.pump()
        query = self.queryable.try_recv()
        if query is None:
            self.ingest.inbox.wait(0.005)
        else:
            with query:
                answer_query(query, self.core, self.answered, self.bus, self.ingest.pump)
        if (weights := self.reward_in.poll()) is not None:
            self.score(weights)
        if self.evals is not None and isinstance(self.core, HumanBackend):
            for rec in self.evals.drain():
                if isinstance(rec.get("eval/true_return"), int | float):
                    self.core.heard_eval(int(rec["env_steps"]), float(rec["eval/true_return"]))
        return ""

    def finish(self) -> None:
        self.queryable.undeclare()

    def score(self, weights: wire.Weights) -> None:
        """A new reward model: measure its recovery of the true reward, keep the truth now."""
        try:
            load_arrays(self.model, weights.arrays)
        except WeightsError as err:
            self.bus.rejections.add("weights", f"reward v{weights.version}: {err}")
            return
        self.ingest.pump()
        if self.checkpoints.path is not None:
            # The reward service checkpointed its bank before publishing this version: keeping
            # the truth now means a run resumed from both can label every episode that bank
            # holds (else its next round is cut).
            self.checkpoint()
        fields = self.core.recovery(self.model, self.cfg.reward.segment) | {"reward_version": weights.version}
        self.bus.publish_metrics(weights.env_steps, weights.labels, fields)
        if isinstance(self.core, HumanBackend):
            self.core.heard_reward(weights.version)

    def heartbeat(self) -> tuple[int, int, dict]:
        return (
            0,
            0,
            {
                "oracle/answered": len(self.answered),
                "oracle/pending": len(self.core.pending()),
                "oracle/refused_answers": len(self.core.refused),
                "oracle/backend": self.core.name,
                **(self.page.metrics() if self.page else {}),
                **self.checkpoints.fields("oracle"),
            },
        )


def answer_query(
    query: zenoh.Query,
    core: OracleBackend,
    answered: OrderedDict,
    bus: Bus,
    take_in: Callable[[], object],
) -> None:
    payload = query.payload
    try:
        queries = wire.decode_queries(payload.to_bytes() if payload is not None else b"")
    except wire.WireError as err:
        bus.rejections.add(err.reason, f"oracle query: {err}")
        query.reply_err(str(err).encode())
        return
    batch = answer_batch(queries, core, answered, take_in)
    query.reply(bus.keys.oracle, wire.encode_answers(batch))
