"""Builders of small, real test data shared by the test modules (no fakes of the system's parts)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from zenpref.common.persistence import state
from zenpref.common.protocol.ingest import SequenceTracker
from zenpref.common.protocol.types import Experience, TrajectoryChunk
from zenpref.learner.state import LearnerCoreState, LearnerState
from zenpref.oracle.state import OracleCoreState, OracleState
from zenpref.reward_service.state import RewardCoreState, RewardState


def experience(
    episode_id: str = "a/0/0",
    start: int = 0,
    length: int = 10,
    obs_dim: int = 3,
    act_dim: int = 2,
    end: bool = False,
    terminated: bool = False,
    seed: int = 0,
    actor_id: str = "a",
    seq: int = 0,
    policy_version: int = 0,
) -> Experience:
    rng = np.random.default_rng(seed)
    term = np.zeros(length, bool)
    trunc = np.zeros(length, bool)
    if end:
        (term if terminated else trunc)[-1] = True
    return Experience(
        actor_id=actor_id,
        episode_id=episode_id,
        step_index=start,
        seq=seq,
        policy_version=np.full(length, policy_version, np.int64),
        obs=rng.normal(size=(length, obs_dim)).astype(np.float32),
        action=rng.uniform(-1, 1, size=(length, act_dim)).astype(np.float32),
        next_obs=rng.normal(size=(length, obs_dim)).astype(np.float32),
        terminated=term,
        truncated=trunc,
    )


def chunk(exp: Experience, rewards: np.ndarray | None = None) -> TrajectoryChunk:
    rewards = np.zeros(exp.length, np.float32) if rewards is None else np.asarray(rewards, np.float32)
    return TrajectoryChunk(exp, rewards, np.zeros(exp.length, np.float32))


def episode_chunks(episode_id: str, length: int, chunk_len: int, **kw) -> list[Experience]:
    """One episode cut into consecutive chunks, the last one ending it."""
    out = []
    for i, start in enumerate(range(0, length, chunk_len)):
        n = min(chunk_len, length - start)
        out.append(experience(episode_id, start, n, end=start + n >= length, seed=i, **kw))
    return out


# A run of a few hundred steps with one feedback round and one evaluation (the wandb and Minari tests).
SHORT_RUN = [
    "schedule.total_env_steps=800",
    "schedule.seed_steps=200",
    "schedule.unsup_steps=200",
    "reward.num_interact=400",
    "schedule.eval_every=800",
]


# Networks a quarter the smoke preset's width and small batches, for the runs whose tests check
# what the system does with a run (packs, records, files, restarts), not what it learns: the
# updates cost a fraction, every role and message the same (the serial pack tests, idle:
# see docs/performance.md, The test suite's time).
SMALL_NETS = [
    "learner.sac.hidden=16",
    "learner.sac.batch_size=32",
    "reward.hidden=16",
    "reward.depth=2",
    "reward.batch_pairs=16",
    "reward.ad_batch=16",
]


def zenpref_cli(*args: object) -> tuple[int, str]:
    """`zenpref ARGS` in process: its exit code and output (a crash fails the test, not a code)."""
    from typer.testing import CliRunner

    from zenpref.runtime.cli.app import app

    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, result.output


def through_disk(inner: Any, tmp_path: Path) -> Any:
    """A core's state (`LearnerCore.state()`, ...) written in its role's state file and read back,
    as a checkpoint keeps it."""
    whole = {
        LearnerCoreState: lambda: LearnerState(inner, 0, False, {}, SequenceTracker()),
        RewardCoreState: lambda: RewardState(inner, SequenceTracker()),
        OracleCoreState: lambda: OracleState(inner),
    }[type(inner)]()
    state.write(tmp_path / "core.state", whole, "fp")
    return state.read(tmp_path / "core.state", type(whole), {"fp"}).core
