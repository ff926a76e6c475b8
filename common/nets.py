"""Network building blocks: plain MLPs and batched ensembles evaluated in one matmul per layer."""

from __future__ import annotations

import math

import torch
from torch import nn

ACTIVATIONS = {"relu": nn.ReLU, "leaky_relu": nn.LeakyReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid}


def orthogonal_init(module: nn.Module) -> None:
    """Orthogonal weights, zero biases: the initialisation B-Pref's SAC uses."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, EnsembleLinear):
        for member in range(module.members):
            nn.init.orthogonal_(module.weight.data[member].T)
        nn.init.zeros_(module.bias)


def mlp(
    in_dim: int, hidden: int, depth: int, out_dim: int, activation: str = "relu"
) -> nn.Sequential:
    """`depth` hidden layers of width `hidden`, then a linear output."""
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(depth):
        layers += [nn.Linear(width, hidden), ACTIVATIONS[activation]()]
        width = hidden
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """E independent linear layers applied as one batched matmul.

    Input `[E, N, in]` (one batch per member) or `[N, in]` (the same batch for every member);
    output `[E, N, out]`. Initialised like `nn.Linear`, member by member.
    """

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.members, self.in_features, self.out_features = members, in_features, out_features
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)
        # nn.Linear's default (kaiming_uniform, a=sqrt(5)) is U(-1/sqrt(in), 1/sqrt(in)).
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            return torch.matmul(x, self.weight) + self.bias
        return torch.baddbmm(self.bias, x, self.weight)

    def extra_repr(self) -> str:
        return f"members={self.members}, in={self.in_features}, out={self.out_features}"


class EnsembleMLP(nn.Module):
    """E MLPs of identical shape, each with its own weights, evaluated together."""

    def __init__(
        self,
        members: int,
        in_dim: int,
        hidden: int,
        depth: int,
        out_dim: int,
        activation: str = "relu",
        output_activation: str | None = None,
    ) -> None:
        super().__init__()
        self.members = members
        widths = [in_dim] + [hidden] * depth
        self.hidden = nn.ModuleList(
            EnsembleLinear(members, a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)
        )
        self.act = ACTIVATIONS[activation]()
        self.out = EnsembleLinear(members, widths[-1], out_dim)
        self.out_act = ACTIVATIONS[output_activation]() if output_activation else nn.Identity()

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """Penultimate-layer features `[E, N, hidden]`."""
        for layer in self.hidden:
            x = self.act(layer(x))
        return x

    def forward_with_embedding(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.embed(x)
        return self.out_act(self.out(features)), features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out_act(self.out(self.embed(x)))
