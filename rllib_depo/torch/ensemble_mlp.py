"""K independent MLPs evaluated as one: stacked weights, one batched matmul a layer.

Member k owns slice ``[k]`` of every weight; no parameter is shared, and the
gradient of a loss that depends on member k alone is zero in every other slice.
"""

import math
from typing import Callable, Dict, Sequence

import torch
from torch import nn

_ACTIVATIONS: Dict[str, Callable[[], nn.Module]] = {
    # In place: every activation follows an EnsembleLinear, whose baddbmm output is
    # fresh and not needed by its backward; one (K, B, hidden) tensor fewer to stream.
    "relu": lambda: nn.ReLU(inplace=True),
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "silu": nn.SiLU,
    "swish": nn.SiLU,
    "linear": nn.Identity,
}


def activation_module(name) -> nn.Module:
    """Maps RLlib's ``fcnet_activation`` names to torch modules."""
    key = "linear" if name is None else str(name).lower()
    if key not in _ACTIVATIONS:
        raise ValueError(
            f"fcnet_activation={name!r} is not supported by DEPO's ensemble networks; "
            f"use one of {sorted(_ACTIVATIONS)}."
        )
    return _ACTIVATIONS[key]()


class EnsembleLinear(nn.Module):
    """K affine maps ``x_k W_k + b_k``; weight ``(K, in, out)``, bias ``(K, 1, out)``.

    Each member is initialised like ``nn.Linear`` (Kaiming-uniform), drawn
    independently, so members start with different random weights.
    """

    def __init__(self, num_policies: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_policies, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(num_policies, 1, out_features))
        bound = 1.0 / math.sqrt(in_features) if in_features > 0 else 0.0
        # nn.Linear's default: kaiming_uniform(a=sqrt(5)) == U(-1/sqrt(in), 1/sqrt(in)).
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: (B, in) shared by all members (a broadcast view, no copy), or (K, B, in)
        # one slice per member. baddbmm adds the bias inside the matmul: one pass over
        # the (K, B, out) output fewer than matmul + add, and under bf16 autocast the
        # output stays bf16 (matmul + an fp32 bias would promote it to fp32 and cast
        # it back for the next layer, forward and backward).
        if x.dim() == 2:
            x = x.expand(self.weight.shape[0], -1, -1)
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """K MLPs with the same layer sizes: ``(B, in)`` or ``(K, B, in)`` to ``(K, B, out)``."""

    def __init__(
        self,
        num_policies: int,
        in_features: int,
        hiddens: Sequence[int],
        out_features: int,
        activation="relu",
    ):
        super().__init__()
        sizes = [in_features, *hiddens, out_features]
        layers = []
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(EnsembleLinear(num_policies, n_in, n_out))
            if i < len(sizes) - 2:
                layers.append(activation_module(activation))
        self.net = nn.Sequential(*layers)
        self.num_policies = num_policies

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)
