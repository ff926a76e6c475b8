"""`zenpref play`: an exported (or a run's latest) policy on its task, with returns and a video.

The episodes are an actor's evaluation episodes: the deterministic policy through the same
network in fp32, on an environment seeded, by default, as actor-0 seeds its evaluation
environment. That environment's episodes continue one stream, so with the run's seed the first
`schedule.eval_episodes` episodes are those of the run's first evaluation, the next as many its
second's, and so on.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from zenpref.actors import video as videos
from zenpref.actors.build import eval_env_seed
from zenpref.common import export
from zenpref.common.config import ExperimentConfig
from zenpref.common.envs import Env
from zenpref.common.load import Policy


@dataclass(frozen=True)
class Episode:
    ret: float
    steps: int
    success: float


@dataclass
class Played:
    task: str
    seed: int
    policy_version: int
    episodes: list[Episode] = field(default_factory=list)
    video: Path | None = None
    frames: int = 0
    fps: float = 0.0
    video_s: float = 0.0  # wall time of the episodes with rendering and encoding

    @property
    def mean_return(self) -> float:
        return float(np.mean([e.ret for e in self.episodes]))


@dataclass(frozen=True)
class VideoOptions:
    path: Path
    width: int = 480
    height: int = 360
    fps: float | None = None  # None: the task's render rate (Gym) or videos.DEFAULT_FPS
    every: int = 1  # a frame every this many steps (and one at each reset)


def policy_dir(source: Path, stack: ExitStack) -> Path:
    """An export directory as it is; a run directory exported first into a temporary one."""
    if export.is_export(source):
        return source
    from zenpref.runtime.artefacts.export import export_run

    tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="zenpref-play-")))
    return export_run(source, tmp / "model").out_dir


def episode(env: Env, policy: Policy, record: Callable[[int], None] | None) -> Episode:
    """One episode as ActorCore.evaluate plays it; `record(step)` after the reset and each step."""
    obs, total, success, steps = env.reset(), 0.0, 0.0, 0
    if record is not None:
        record(0)
    while True:
        result = env.step(policy(obs))
        total += result.reward
        success = max(success, result.success)
        obs, steps = result.obs, steps + 1
        if record is not None:
            record(steps)
        if result.terminated or result.truncated:
            return Episode(total, steps, success)


def recorder(frame: Callable[[], np.ndarray], out: videos.Mp4Writer, every: int) -> Callable[[int], None]:
    def record(step: int) -> None:
        if step % every == 0:
            out.add(frame())

    return record


def play(
    source: Path,
    episodes: int | None = None,
    seed: int | None = None,
    video: VideoOptions | None = None,
    deterministic: bool = True,
) -> Played:
    """Play `episodes` (default: the run's eval_episodes) from an export or a run directory."""
    with ExitStack() as stack:
        directory = policy_dir(Path(source), stack)
        meta = export.read_meta(directory)
        cfg = ExperimentConfig.from_json(json.dumps(meta["config"]))
        env_seed = eval_env_seed(cfg) if seed is None else seed
        env = videos.open_env(cfg, env_seed, video is not None)
        stack.callback(env.close)
        policy = Policy(directory, deterministic=deterministic, seed=env_seed)
        played = Played(cfg.env.task, env_seed, policy.version)
        out = record = None
        if video is not None:
            frame, release = videos.frame_source(env, cfg, video.width, video.height)
            stack.callback(release)
            fps = video.fps or getattr(env, "fps", videos.DEFAULT_FPS)
            out = videos.Mp4Writer(video.path, fps)
            record = recorder(frame, out, video.every)
            played.video, played.fps = video.path, fps
        started = time.perf_counter()
        try:
            for _ in range(episodes or cfg.schedule.eval_episodes):
                played.episodes.append(episode(env, policy, record))
        finally:
            if out is not None:
                out.close()
                played.frames, played.video_s = out.frames, time.perf_counter() - started
        return played
