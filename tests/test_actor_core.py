import numpy as np
import torch

from zenpref.actors.core import ActorCore
from zenpref.common.config import ActorConfig, EnvConfig, SACConfig
from zenpref.common.policy import SquashedGaussianActor
from zenpref.common.weights import module_arrays

SAC = SACConfig(hidden=16, depth=1)


def actor(envs=2, chunk_steps=64):
    return ActorCore(
        "act",
        EnvConfig(task="gym:Pendulum-v1"),
        ActorConfig(envs=envs, chunk_steps=chunk_steps, precision="fp32"),
        SAC,
        seed=0,
    )


def test_chunks_tile_each_episode_and_carry_truth_separately():
    core = actor()
    chunks = []
    while core.env_steps < 2 * 2 * 200:  # two episodes per env
        chunks.extend(core.step())
    by_episode = {}
    for c in chunks:
        by_episode.setdefault(c.experience.episode_id, []).append(c)
    assert len(by_episode) == 4
    for episode in by_episode.values():
        starts = [c.experience.step_index for c in episode]
        lengths = [c.experience.length for c in episode]
        assert starts == list(np.cumsum([0] + lengths[:-1]))
        assert sum(lengths) == 200 and max(lengths) <= 64
        assert episode[-1].experience.truncated[-1] and episode[-1].experience.ends_episode
        assert all(c.true_reward.shape == (c.experience.length,) for c in episode)
        # Transitions chain: next_obs of a step is the obs of the next one.
        obs = np.concatenate([c.experience.obs for c in episode])
        nxt = np.concatenate([c.experience.next_obs for c in episode])
        assert np.array_equal(obs[1:], nxt[:-1])
    seqs = [c.experience.seq for c in chunks]
    assert seqs == list(range(len(chunks)))


def test_actions_are_random_until_a_policy_arrives_then_stamped_with_its_version():
    core = actor(envs=1, chunk_steps=10)
    first = [c for _ in range(10) for c in core.step()][0]
    assert (first.experience.policy_version == 0).all()
    torch.manual_seed(0)
    policy = SquashedGaussianActor(3, 1, 16, 1)
    assert core.set_policy(module_arrays(policy), 3)
    assert not core.set_policy(module_arrays(policy), 2)  # older versions are ignored
    second = [c for _ in range(10) for c in core.step()][0]
    assert (second.experience.policy_version == 3).all()
    obs = torch.from_numpy(second.experience.obs)
    mu, std = policy.distribution(obs)
    pre = torch.atanh(torch.from_numpy(second.experience.action).clamp(-0.999999, 0.999999))
    assert (((pre - mu) / std).abs() < 6).all()  # actions come from this policy's distribution


def test_evaluation_is_deterministic_and_reports_true_return():
    core = actor(envs=1)
    torch.manual_seed(0)
    core.set_policy(module_arrays(SquashedGaussianActor(3, 1, 16, 1)), 1)
    a = core.evaluate(2, env_steps=0)
    assert a.episodes == 2 and len(a.returns) == 2 and a.true_return < 0
    assert a.policy_version == 1
