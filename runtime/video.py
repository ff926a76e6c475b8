"""Frames of a played episode and the H.264 file they go into (`zenpref play --video`).

MuJoCo tasks (dm_control, Meta-World) render offscreen from the current physics state, as the
labelling page's clips do (oracle/clips.py: EGL unless MUJOCO_GL says otherwise); Gym's
classic-control tasks with their own rgb_array renderer (pygame). The MP4 is written by the
ffmpeg binary that imageio-ffmpeg ships, so nothing else has to be installed.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from zenpref.common.config import RENDERABLE_FAMILIES, ExperimentConfig
from zenpref.common.env_gym import GymEnv
from zenpref.common.envs import Env, make_env, parse_task

DEFAULT_FPS = 30.0


class VideoError(RuntimeError):
    """The task cannot be rendered here (the message says what to install or set)."""


class RenderedGymEnv(GymEnv):
    """GymEnv made with render_mode="rgb_array": the same dynamics and seeding (that mode only
    adds a renderer), and `frame()`."""

    def __init__(self, name: str, seed: int) -> None:
        import gymnasium as gym

        super().__init__(name, seed)
        self._env.close()
        self._env = gym.make(name, render_mode="rgb_array")
        self.fps = float(self._env.metadata.get("render_fps") or DEFAULT_FPS)

    def frame(self) -> np.ndarray:
        try:
            return np.asarray(self._env.render())
        except Exception as err:  # gymnasium's DependencyNotInstalled when pygame is missing
            raise VideoError(f"{self.spec.task} cannot render: {err}") from err


def open_env(cfg: ExperimentConfig, seed: int, video: bool) -> Env:
    """The task's environment, able to render when a video is asked for."""
    family, name = parse_task(cfg.env.task)
    if video and cfg.env.task.startswith(RENDERABLE_FAMILIES):
        from zenpref.oracle.clips import RenderError, choose_gl_backend

        try:  # before MuJoCo is imported: it takes its GL backend from the environment once
            choose_gl_backend()
        except RenderError as err:
            raise VideoError(str(err)) from err
    if video and family == "gym":
        return RenderedGymEnv(name, seed)
    return make_env(cfg.env.task, seed, cfg.env.metaworld_mode)


def frame_source(
    env: Env, cfg: ExperimentConfig, width: int, height: int
) -> tuple[Callable[[], np.ndarray], Callable[[], None]]:
    """A function giving the RGB frame `[H, W, 3]` of the environment's current state, and one
    that frees what it holds."""
    if isinstance(env, RenderedGymEnv):
        return env.frame, lambda: None
    if not hasattr(env, "render_state") or env.physics_state() is None:
        raise VideoError(f"{cfg.env.task} has neither MuJoCo physics nor a Gym renderer to record")
    # Frames come from a second instance of the task, as the labelling page's clips do: rendering
    # from a state resets the rendering instance's simulator (dm_control's reset_context clears
    # the solver's warm start), which would change the episode being played.
    renderer = make_env(cfg.env.task, 0, cfg.env.metaworld_mode)
    renderer.reset()
    camera = cfg.oracle.clip_camera  # the labelling page's camera: the same view as its clips

    def frame() -> np.ndarray:
        try:
            return renderer.render_state(env.physics_state(), width, height, camera)
        except Exception as err:  # noqa: BLE001 - no GL at all: say what to install
            raise VideoError(
                f"offscreen rendering failed: {err} (install Debian's libegl1 and libgl1-mesa-dri, "
                "or libosmesa6 and set MUJOCO_GL=osmesa)"
            ) from err

    return frame, renderer.close


class Mp4Writer:
    """H.264 (yuv420p, so every player plays it) through imageio-ffmpeg's own ffmpeg."""

    def __init__(self, path: Path, fps: float) -> None:
        import imageio.v2 as imageio

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.fps, self.frames = path, fps, 0
        # macro_block_size 2: any even size is kept as it is (Pendulum's frames are 500 x 500).
        self._writer = imageio.get_writer(
            str(path),
            format="FFMPEG",
            mode="I",
            fps=fps,
            codec="libx264",
            pixelformat="yuv420p",
            macro_block_size=2,
            ffmpeg_log_level="error",
        )

    def add(self, frame: np.ndarray) -> None:
        self._writer.append_data(np.ascontiguousarray(frame, dtype=np.uint8))
        self.frames += 1

    def close(self) -> None:
        self._writer.close()
