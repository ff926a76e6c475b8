"""The actor's core: N environments stepped together with one batched policy call.

It acts uniformly at random until it holds a policy (the learner publishes its first one
once the seed steps are done), cuts each environment's stream into chunks of
`chunk_steps` transitions (an episode end closes a chunk early), and evaluates the
deterministic policy on a separate environment.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from zenpref.common.config import ActorConfig, EnvConfig, SACConfig
from zenpref.common.envs import Env, make_env
from zenpref.common.policy import SquashedGaussianActor
from zenpref.common.precision import require_resolved
from zenpref.common.types import EvalResult, Experience, TrajectoryChunk
from zenpref.common.weights import load_arrays


@dataclass
class _Stream:
    """The transitions of one environment's current episode not yet published."""

    env: Env
    index: int
    episode: int = 0
    step: int = 0
    start: int = 0
    obs: np.ndarray | None = None
    rows: dict[str, list] = field(default_factory=lambda: {k: [] for k in _FIELDS})


_FIELDS = (
    "obs",
    "action",
    "next_obs",
    "terminated",
    "truncated",
    "reward",
    "success",
    "version",
    "physics",
)


class ActorCore:
    def __init__(
        self,
        actor_id: str,
        env_cfg: EnvConfig,
        cfg: ActorConfig,
        policy_cfg: SACConfig,
        seed: int,
        record_physics: bool = False,
        incarnation: int = 0,
        make_eval_env: Callable[[int], Env] | None = None,
    ) -> None:
        """`make_eval_env(seed)`: the evaluation environment, when it must be another kind than
        the training ones' (one that renders, for evaluation videos); its seed is drawn as ever."""
        self.actor_id, self.cfg = actor_id, cfg
        self.incarnation = incarnation
        seeds = np.random.SeedSequence(seed).generate_state(cfg.envs + 2)
        self.streams = [
            _Stream(make_env(env_cfg.task, int(s), env_cfg.metaworld_mode), index)
            for index, s in enumerate(seeds[: cfg.envs])
        ]
        eval_seed = int(seeds[cfg.envs])
        self.eval_env = (
            make_eval_env(eval_seed)
            if make_eval_env is not None
            else make_env(env_cfg.task, eval_seed, env_cfg.metaworld_mode)
        )
        self.spec = self.eval_env.spec
        self.rng = np.random.default_rng(int(seeds[cfg.envs + 1]))
        torch.manual_seed(int(seeds[cfg.envs + 1]))
        self.policy = SquashedGaussianActor(
            self.spec.obs_dim,
            self.spec.act_dim,
            policy_cfg.hidden,
            policy_cfg.depth,
            (policy_cfg.log_std_min, policy_cfg.log_std_max),
        )
        self.policy.requires_grad_(False)
        self.dtype = torch.bfloat16 if require_resolved(cfg.precision) == "bf16" else torch.float32
        self.policy.to(self.dtype)
        self.policy_version = 0
        self.record_physics = record_physics
        self.seq = 0
        self.env_steps = 0
        self.episodes_done = 0
        for stream in self.streams:
            stream.obs = stream.env.reset()

    def resume(self, env_steps: int, episodes_done: int) -> None:
        """Go on counting from a checkpoint; the episodes in progress are not kept (a restarted
        actor starts fresh ones, under a new incarnation, so no sequence number is reused)."""
        self.env_steps, self.episodes_done = env_steps, episodes_done

    def set_policy(self, arrays: dict[str, np.ndarray], version: int) -> bool:
        """Take newer policy weights; older or equal versions are ignored."""
        if version <= self.policy_version:
            return False
        load_arrays(self.policy, arrays)
        self.policy_version = version
        return True

    def _actions(self, obs: np.ndarray) -> np.ndarray:
        if self.policy_version == 0:
            return self.rng.uniform(-1.0, 1.0, size=(obs.shape[0], self.spec.act_dim)).astype(np.float32)
        return self.policy.act(torch.from_numpy(obs).to(self.dtype), deterministic=False).numpy()

    def step(self) -> list[TrajectoryChunk]:
        """Step every environment once; return the chunks that filled up or ended an episode."""
        actions = self._actions(np.stack([s.obs for s in self.streams]))
        chunks = []
        for stream, action in zip(self.streams, actions, strict=True):
            result = stream.env.step(action)
            rows = stream.rows
            rows["obs"].append(stream.obs)
            rows["action"].append(action)
            rows["next_obs"].append(result.obs)
            rows["terminated"].append(result.terminated)
            rows["truncated"].append(result.truncated)
            rows["reward"].append(result.reward)
            rows["success"].append(result.success)
            rows["version"].append(self.policy_version)
            if self.record_physics:
                rows["physics"].append(stream.env.physics_state())
            stream.step += 1
            self.env_steps += 1
            done = result.terminated or result.truncated
            if done or len(rows["obs"]) >= self.cfg.chunk_steps:
                chunks.append(self._flush(stream))
            if done:
                stream.obs = stream.env.reset()
                stream.episode += 1
                stream.step = stream.start = 0
                self.episodes_done += 1
            else:
                stream.obs = result.obs
        return chunks

    def _flush(self, stream: _Stream) -> TrajectoryChunk:
        rows = stream.rows
        experience = Experience(
            actor_id=self.actor_id,
            episode_id=f"{self.actor_id}/{self.incarnation:x}/{stream.index}/{stream.episode}",
            step_index=stream.start,
            seq=self.seq,
            policy_version=np.asarray(rows["version"], np.int64),
            obs=np.asarray(rows["obs"], np.float32),
            action=np.asarray(rows["action"], np.float32),
            next_obs=np.asarray(rows["next_obs"], np.float32),
            terminated=np.asarray(rows["terminated"], bool),
            truncated=np.asarray(rows["truncated"], bool),
            incarnation=self.incarnation,
        )
        chunk = TrajectoryChunk(
            experience=experience,
            true_reward=np.asarray(rows["reward"], np.float32),
            success=np.asarray(rows["success"], np.float32),
            physics=np.asarray(rows["physics"]) if self.record_physics else None,
        )
        self.seq += 1
        stream.start = stream.step
        stream.rows = {k: [] for k in _FIELDS}
        return chunk

    def evaluate(self, episodes: int, env_steps: int, record: Callable[[], None] | None = None) -> EvalResult:
        """Deterministic-policy episodes on the evaluation environment (true return, success).

        `record()` is called after the first episode's reset and after each of its steps (a
        video's frames, taken from `eval_env`'s state); it must not touch the episode.
        """
        returns, successes = [], []
        for index in range(episodes):
            obs, total, success = self.eval_env.reset(), 0.0, 0.0
            watch = record if index == 0 else None
            if watch is not None:
                watch()
            while True:
                obs_t = torch.from_numpy(obs[None]).to(self.dtype)
                action = self.policy.act(obs_t, deterministic=True).numpy()[0]
                result = self.eval_env.step(action)
                total += result.reward
                success = max(success, result.success)
                obs = result.obs
                if watch is not None:
                    watch()
                if result.terminated or result.truncated:
                    break
            returns.append(total)
            successes.append(success)
        return EvalResult(
            env_steps=env_steps,
            policy_version=self.policy_version,
            episodes=episodes,
            true_return=float(np.mean(returns)),
            success_rate=float(np.mean(successes)),
            returns=tuple(float(r) for r in returns),
        )

    def close(self) -> None:
        for stream in self.streams:
            stream.env.close()
        self.eval_env.close()
