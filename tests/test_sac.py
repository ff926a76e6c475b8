import math

import torch
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from zenpref.common.config import SACConfig
from zenpref.common.nets import EnsembleMLP, mlp
from zenpref.common.policy import SquashedGaussianActor
from zenpref.learner.replay import TransitionBatch
from zenpref.learner.sac import SACAgent, sac_update


def test_squashed_gaussian_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    actor = SquashedGaussianActor(5, 3, hidden=16, depth=2)
    obs = torch.randn(64, 5)
    action, log_prob = actor.sample(obs)
    mu, std = actor.distribution(obs)
    reference = TransformedDistribution(Normal(mu, std), [TanhTransform(cache_size=1)])
    expected = reference.log_prob(action.clamp(-0.999999, 0.999999)).sum(-1, keepdim=True)
    assert torch.allclose(log_prob, expected, atol=1e-3)
    assert action.abs().max() <= 1.0


def test_log_std_is_mapped_into_its_bounds():
    actor = SquashedGaussianActor(2, 2, hidden=8, depth=1, log_std_bounds=(-5.0, 2.0))
    with torch.no_grad():
        actor.trunk[-1].bias.fill_(1e3)
        _, std = actor.distribution(torch.zeros(1, 2))
    assert torch.allclose(std.log(), torch.tensor(2.0))


def test_ensemble_mlp_equals_separate_mlps_with_the_same_weights():
    torch.manual_seed(0)
    ens = EnsembleMLP(2, 4, 8, 2, 1)
    x = torch.randn(10, 4)
    out = ens(x)
    for m in range(2):
        single = mlp(4, 8, 2, 1)
        layers = [layer for layer in single if isinstance(layer, torch.nn.Linear)]
        for dst, src in zip(layers, [*ens.hidden, ens.out], strict=True):
            dst.weight.data = src.weight.data[m].T.clone()
            dst.bias.data = src.bias.data[m, 0].clone()
        assert torch.allclose(single(x), out[m], atol=1e-6)


def batch(n=64, obs=3, act=2):
    g = torch.Generator().manual_seed(1)
    return TransitionBatch.of(
        torch.randn(n, obs, generator=g),
        torch.rand(n, act, generator=g) * 2 - 1,
        torch.randn(n, 1, generator=g),
        torch.randn(n, obs, generator=g),
        torch.ones(n, 1),
    )


def test_sac_update_moves_actor_critic_and_temperature_and_soft_updates_target():
    torch.manual_seed(0)
    cfg = SACConfig(hidden=16, depth=2, batch_size=64, actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3)
    agent = SACAgent(3, 2, cfg, torch.device("cpu"))
    actor0 = [p.clone() for p in agent.actor.parameters()]
    critic0 = [p.clone() for p in agent.critic.parameters()]
    target0 = [p.clone() for p in agent.critic_target.parameters()]
    alpha0 = agent.alpha.item()
    b = batch()
    metrics = sac_update(agent, b, b.reward, step=0)
    assert all(not torch.equal(a, p) for a, p in zip(actor0, agent.actor.parameters(), strict=True))
    assert all(not torch.equal(a, p) for a, p in zip(critic0, agent.critic.parameters(), strict=True))
    assert agent.alpha.item() != alpha0
    # step 0 is a multiple of the target period: target = lerp(target, critic, tau).
    for t0, t, c in zip(target0, agent.critic_target.parameters(), agent.critic.parameters(), strict=True):
        assert torch.allclose(t, t0 + cfg.critic_tau * (c - t0), atol=1e-6)
    assert {"losses/critic_loss", "losses/actor_loss", "values/alpha"} <= set(metrics)
    assert math.isfinite(metrics["losses/critic_loss"])
    # Odd step: no target update.
    before = [p.clone() for p in agent.critic_target.parameters()]
    sac_update(agent, b, b.reward, step=1)
    assert all(torch.equal(a, p) for a, p in zip(before, agent.critic_target.parameters(), strict=True))


def test_critic_regresses_onto_reward_with_no_bootstrap():
    torch.manual_seed(0)
    cfg = SACConfig(hidden=32, depth=2, critic_lr=3e-3, actor_lr=1e-4, discount=0.0)
    agent = SACAgent(3, 2, cfg, torch.device("cpu"))
    b = batch(256)
    reward = b.obs[:, :1] * 2.0
    losses = [
        sac_update(agent, b._replace(reward=reward), reward, step)["losses/critic_loss"]
        for step in range(300)
    ]
    assert losses[-1] < 0.1 * losses[0]


def test_reset_critic_keeps_the_actor_and_temperature():
    agent = SACAgent(3, 2, SACConfig(hidden=16, depth=2), torch.device("cpu"))
    actor = [p.clone() for p in agent.actor.parameters()]
    critic = [p.clone() for p in agent.critic.parameters()]
    agent.reset_critic()
    assert all(torch.equal(a, p) for a, p in zip(actor, agent.actor.parameters(), strict=True))
    assert not all(torch.equal(a, p) for a, p in zip(critic, agent.critic.parameters(), strict=True))
