import dataclasses

import numpy as np
import pytest
import torch

from tests.helpers import experience
from zenpref.common.config import LearnerConfig, RewardConfig, SACConfig, ScheduleConfig
from zenpref.common.envs import EnvSpec
from zenpref.common.reward_model import RewardEnsemble
from zenpref.common.types import REWARD_VERSION_ENV, REWARD_VERSION_NONE
from zenpref.common.weights import WeightsError, module_arrays
from zenpref.learner.core import LearnerCore, LearnerError
from zenpref.learner.sac_stack import make_critic

SPEC = EnvSpec("test", 3, 2, 100, False)
SCHEDULE = ScheduleConfig(total_env_steps=1000, seed_steps=20, unsup_steps=30)
REWARD = RewardConfig(members=2, hidden=8, depth=2)


def learner(source="model", **kw):
    cfg = LearnerConfig(
        sac=SACConfig(hidden=16, depth=2, batch_size=16),
        replay_capacity=500,
        reset_updates=5,
        reward_source=source,
        precision="fp32",
        **kw,
    )
    return LearnerCore(SPEC, cfg, SCHEDULE, REWARD, seed=0)


def reward_arrays(seed=0):
    torch.manual_seed(seed)
    return module_arrays(RewardEnsemble(3, 2, members=2, hidden=8, depth=2))


def test_phases_run_seed_then_unsupervised_then_learned_reward():
    core = learner()
    core.observe(experience(length=10))
    assert core.phase == "seed" and core.updates_owed() == 0
    core.observe(experience(start=10, length=20, seed=1))
    assert core.phase == "unsupervised" and core.updates_owed() == 10
    for _ in range(core.updates_owed()):
        core.update()  # intrinsic kNN reward
    assert core.entropy_stats.count > 1
    metrics = core.set_reward_weights(reward_arrays(), version=1)
    assert core.phase == "reward" and metrics["learner/relabelled_rows"] == 30
    assert core.updates == 10  # the 5 reset updates are extra, not counted against the ratio


def test_a_new_reward_version_relabels_every_row_and_new_rows_are_labelled_on_arrival():
    core = learner()
    core.observe(experience(length=40))
    assert (core.buffer.reward_version[:40] == REWARD_VERSION_NONE).all()
    core.set_reward_weights(reward_arrays(0), 1)
    core.observe(experience(start=40, length=10, seed=2))
    assert (core.buffer.reward_version[:50] == 1).all()
    expected = core.reward_model.mean_reward(
        torch.from_numpy(core.buffer.obs[:50]), torch.from_numpy(core.buffer.action[:50])
    ).numpy()
    assert np.allclose(core.buffer.reward[:50, 0], expected, atol=1e-6)
    core.set_reward_weights(reward_arrays(1), 2)
    assert (core.buffer.reward_version[:50] == 2).all()
    assert core.set_reward_weights(reward_arrays(2), 2) == {}  # stale versions are ignored


def test_first_reward_model_resets_the_critic_but_keeps_the_actor():
    core = learner()
    core.observe(experience(length=40))
    actor, critic = core.agent.actor_state(), core.agent.critic_state()
    # What the reset draws: a fresh critic from the RNG as it stands (no reset updates to train it).
    core.cfg = dataclasses.replace(core.cfg, reset_updates=0)
    arrays = reward_arrays()  # (which draws a fresh ensemble's weights itself)
    rng = torch.get_rng_state()
    core.set_reward_weights(arrays, 1)
    torch.set_rng_state(rng)
    fresh = make_critic(core.agent.stack.obs_dim, core.agent.stack.act_dim, core.cfg.sac).state_dict()
    after = core.agent.critic_state()
    assert all(torch.equal(after[k], fresh[k]) for k in fresh)
    assert not all(torch.equal(after[k], critic[k]) for k in critic)
    assert all(torch.equal(actor[k], core.agent.actor_state()[k]) for k in actor)  # kept


def test_model_learner_refuses_the_environment_reward():
    core = learner()
    exp = experience(length=5)
    from dataclasses import replace

    with pytest.raises(LearnerError, match="must not see"):
        core.observe(replace(exp, env_reward=np.ones(5, np.float32)))
    assert len(core.buffer) == 0


def test_sac_gt_learner_uses_env_reward_and_takes_no_model():
    core = learner("env")
    from dataclasses import replace

    core.observe(replace(experience(length=25), env_reward=np.arange(25, dtype=np.float32)))
    assert (core.buffer.reward_version[:25] == REWARD_VERSION_ENV).all()
    assert core.buffer.reward[:25, 0].tolist() == list(range(25))
    assert core.phase == "reward"
    with pytest.raises(LearnerError):
        core.set_reward_weights(reward_arrays(), 1)


def test_bad_reward_weights_are_refused_whole():
    core = learner()
    arrays = reward_arrays()
    arrays[next(iter(arrays))][:] = np.nan
    with pytest.raises(WeightsError, match="NaN"):
        core.set_reward_weights(arrays, 1)
    assert core.reward_version == REWARD_VERSION_NONE


def test_policy_weights_carry_increasing_versions():
    core = learner()
    core.observe(experience(length=40))
    core.update()
    assert core.publish_due()
    _, v1 = core.policy_weights()
    _, v2 = core.policy_weights()
    assert (v1, v2) == (1, 2)
