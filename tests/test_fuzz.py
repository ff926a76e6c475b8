"""Bad input: thousands of malformed messages, first through each decoder, then onto a live run."""

import threading
import time

import numpy as np
import pytest
import zenoh

from tests.fuzzing import malformed, topics
from tests.helpers import SMALL_NETS
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.models.policy import SquashedGaussianActor
from zenpref.common.models.reward_model import RewardEnsemble
from zenpref.common.persistence.checkpoint import Checkpointer
from zenpref.common.protocol import wire
from zenpref.common.protocol.weights import WeightsError, load_arrays
from zenpref.common.service.zenoh_config import BusSettings, zenoh_config
from zenpref.common.settings.presets import resolve
from zenpref.learner.state import LearnerState
from zenpref.reward_service.state import RewardState
from zenpref.runtime.run.launcher import launch

OBS, ACT = 3, 1  # Pendulum-v1
PER_TOPIC = 1000


def receivers(cfg):
    """What each topic's subscribers do with a payload, as the roles do it."""
    sac = cfg.learner.sac
    actor = SquashedGaussianActor(OBS, ACT, sac.hidden, sac.depth, (sac.log_std_min, sac.log_std_max))
    ensemble = RewardEnsemble.from_config(OBS, ACT, cfg.reward)
    return {
        "traj": [
            lambda p: wire.decode_experience(p, OBS, ACT),
            lambda p: wire.decode_trajectory(p, OBS, ACT),
        ],
        "policy": [lambda p: load_arrays(actor, wire.decode_weights(p, "policy").arrays)],
        "reward": [lambda p: load_arrays(ensemble, wire.decode_weights(p, "reward").arrays)],
        "flow": [wire.decode_flow],
        "feedback": [wire.decode_feedback],
        "control": [wire.decode_control],
        "metrics": [wire.decode_metrics],
        "queries": [wire.decode_queries],
        "ranked_queries": [wire.decode_queries],
    }


def test_every_malformed_message_is_refused_by_every_decoder_of_its_topic():
    cfg = resolve("smoke", "ours")
    all_topics = topics(cfg, OBS, ACT)
    for name, decoders in receivers(cfg).items():
        kinds = set()
        for kind, payload in malformed(all_topics[name], PER_TOPIC, seed=1):
            kinds.add(kind)
            for decode in decoders:
                with pytest.raises((wire.WireError, WeightsError)):
                    decode(payload)
        assert len(kinds) >= 6, (name, kinds)
    # The templates themselves are valid: the damage, not the template, is what is refused.
    for name, decoders in receivers(cfg).items():
        import msgpack

        payload = msgpack.packb(all_topics[name].template, use_bin_type=True)
        for decode in decoders:
            decode(payload)


@pytest.mark.slow
@pytest.mark.processes
def test_a_live_run_rejects_and_counts_every_malformed_message_and_stays_up(tmp_path):
    cfg = resolve("smoke", "ours", ["schedule.total_env_steps=5000", *SMALL_NETS], name="fuzz")
    keys = wire.Keys(cfg.name)
    all_topics = topics(cfg, OBS, ACT)
    key_of = {
        "traj": keys.traj("fuzzer"),
        "policy": keys.policy_weights,
        "reward": keys.reward_weights,
        "flow": keys.flow,
        "feedback": keys.feedback,
        "control": keys.control,
        "metrics": keys.metrics("fuzzer"),
    }
    sent: dict[str, int] = {}
    replays = {"sent": 0}
    state: dict = {}

    def fuzz(endpoint: str) -> None:
        # A client, as a remote stranger would be: everything through the router, no direct
        # peer links appearing half-way (a topology change can lose a message in flight).
        session = zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))
        # Real chunks of actor-0, recorded now and sent again later: replayed and out of order.
        recorded: list[bytes] = []
        rec = session.declare_subscriber(
            keys.traj("actor-0"), lambda s: recorded.append(s.payload.to_bytes())
        )
        # Until some have come: an actor paced behind the learner (a reward round on a slow
        # machine) can publish nothing for seconds, and a fixed 2 s once recorded none at all.
        deadline = time.monotonic() + 30.0
        while len(recorded) < 20 and time.monotonic() < deadline:
            time.sleep(0.1)
        rec.undeclare()
        state["recorded"] = len(recorded)
        pubs = {n: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for n, k in key_of.items()}  # fmt: skip
        for name, pub in pubs.items():
            for i, (_kind, payload) in enumerate(malformed(all_topics[name], PER_TOPIC, seed=2)):
                pub.put(payload)
                sent[name] = sent.get(name, 0) + 1
                if i % 50 == 0:
                    time.sleep(0.01)  # a flood, but one the run keeps running under
        # Replayed on actor-0's own key (on another key they would be refused as naming
        # another actor): the sequence tracker is what must catch them.
        replay_pub = session.declare_publisher(
            keys.traj("actor-0"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        for payload in recorded[::-1][:100]:  # newest first: all at or below the last seq seen
            replay_pub.put(payload)
            replays["sent"] += 1
        replay_pub.undeclare()
        for _kind, payload in malformed(all_topics["queries"], PER_TOPIC, seed=3):
            for reply in session.get(keys.oracle, payload=payload, timeout=5.0):
                state["oracle_errors"] = state.get("oracle_errors", 0) + (reply.err is not None)
            sent["queries"] = sent.get("queries", 0) + 1
        for pub in pubs.values():
            pub.undeclare()
        session.close()
        state["done"] = True

    def start_fuzz(result, procs):
        if "thread" not in state and result.env_steps >= 1500:
            state["thread"] = threading.Thread(target=fuzz, args=(result.endpoint,), daemon=True)
            state["thread"].start()

    result = launch(cfg, tmp_path / "run", timeout_s=600, on_tick=start_fuzz)
    state["thread"].join(timeout=120)
    assert state.get("done"), "the fuzzer did not finish before the run ended"
    assert result.finished and not result.restarts, (result.restarts, result.exit_codes)
    assert all(code == 0 for code in result.exit_codes.values()), result.exit_codes
    assert sum(sent.values()) >= 8 * PER_TOPIC
    assert state["oracle_errors"] == sent["queries"]  # every bad query got an error reply

    last: dict[str, dict] = {}
    for rec in read_metrics(tmp_path / "run" / "metrics.jsonl"):
        if "wire/rejected" in rec:
            last[rec["instance"]] = rec
    # Reliable topics (trajectories, queries, control) are counted exactly; latest-value
    # topics (weights, flow, feedback) are a ring of one: a value overwritten before it was
    # looked at is counted as superseded (never decoded, never used).
    exact = {
        "learner": sent["traj"] + replays["sent"] + sent["control"],
        "reward": sent["traj"] + replays["sent"] + sent["control"],
        "oracle": sent["traj"] + replays["sent"] + sent["control"] + sent["queries"],
        "actor-0": sent["control"],
    }
    latest = {
        "learner": sent["reward"] + sent["feedback"],
        "reward": sent["flow"],
        "oracle": sent["reward"],
        "actor-0": sent["policy"] + sent["flow"],
    }
    for role, floor in exact.items():
        rec = last[role]
        rejected, superseded = rec["wire/rejected"], rec["wire/superseded"]
        assert floor <= rejected <= floor + latest[role], (role, rec)
        assert rejected + superseded >= floor + latest[role], (role, rec)
    assert replays["sent"] > 0, f"no chunk of actor-0 was recorded to replay ({state['recorded']} in 30 s)"
    for role in ("learner", "reward", "oracle"):
        assert last[role].get("wire/rejected_replay", 0) == replays["sent"], (role, last[role])
    assert result.rejected["wire/rejected"] == sent["metrics"] + sent["control"]  # the launcher's
    counts = {r: (last[r]["wire/rejected"], last[r]["wire/superseded"]) for r in exact}
    print(
        f"\nFIGURES fuzz: sent={sent} replays={replays['sent']} (rejected, superseded)={counts} "
        f"launcher_rejected={result.rejected['wire/rejected']}"
    )

    # Nothing malformed entered a buffer: the learner's replay rows and the reward bank, as
    # checkpointed at the end of the run, are finite and hold exactly what the actor sent.
    learner = Checkpointer(tmp_path / "run", "learner", cfg.to_json()).load(LearnerState)
    buf = learner.replay
    assert all(np.isfinite(getattr(buf, k)).all() for k in ("obs", "next_obs", "action", "reward"))
    assert len(buf.obs) == learner.counters.env_steps == cfg.schedule.total_env_steps
    assert set(learner.per_actor) == {"actor-0"}
    bank = Checkpointer(tmp_path / "run", "reward", cfg.to_json()).load(RewardState).episodes()
    assert all(ep.episode_id.startswith("actor-0/") and np.isfinite(ep.sa).all() for ep in bank)
