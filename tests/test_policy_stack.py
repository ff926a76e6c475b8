"""Policies of several seeds in one stack: each member acts as its own network does."""

import numpy as np
import torch

from zenpref.common.config import SACConfig
from zenpref.common.policy import SquashedGaussianActor
from zenpref.common.policy_stack import ActRequest, PolicyStack, StackedActor, member_state
from zenpref.common.weights import module_arrays

CFG = SACConfig(hidden=16, depth=2)


def policies(n: int) -> list[SquashedGaussianActor]:
    out = []
    for seed in range(n):
        torch.manual_seed(seed)
        out.append(SquashedGaussianActor(4, 2, CFG.hidden, CFG.depth, (CFG.log_std_min, CFG.log_std_max)))
    return out


def test_each_member_acts_as_its_own_network_mean_and_sample():
    nets = policies(3)
    stack = PolicyStack(3, 4, 2, CFG, torch.float32)
    for seed, net in enumerate(nets):
        stack.load(seed, module_arrays(net))
    g = torch.Generator().manual_seed(9)
    obs = [torch.randn(rows, 4, generator=g) for rows in (5, 3, 5)]  # seed 1 asks for fewer rows
    noise = torch.randn(3, 2, generator=g)
    out = stack.act({0: ActRequest(obs[0], None), 1: ActRequest(obs[1], noise), 2: ActRequest(obs[2], None)})
    assert np.allclose(out[0], nets[0].act(obs[0], deterministic=True).numpy(), atol=1e-6)
    assert np.allclose(out[2], nets[2].act(obs[2], deterministic=True).numpy(), atol=1e-6)
    from zenpref.common.policy import squashed_sample

    mu, std = nets[1].distribution(obs[1])
    assert np.allclose(out[1], squashed_sample(mu, std, noise)[0].detach().numpy(), atol=1e-6)
    assert out[1].shape == (3, 2)


def test_a_member_goes_in_and_out_in_the_single_policys_layout():
    net = policies(1)[0]
    stacked = StackedActor(2, 4, 2, CFG)
    from zenpref.common.policy_stack import load_member

    load_member(stacked, 1, CFG.depth, net.state_dict())
    back = member_state(stacked, 1, CFG.depth)
    assert set(back) == set(net.state_dict())
    assert all(torch.equal(back[k], v) for k, v in net.state_dict().items())
