"""The paper's networks: deep, narrow fully connected stacks (input layer, 50 hidden layers of 16
units, output layer), as plain ``nn.Sequential`` and as an ensemble that evaluates several members
(the twin critics) in one batched matrix product per layer.

The ensemble exists for speed: with 16-unit layers a forward pass is dominated by per-layer overhead,
not arithmetic, so evaluating both critics on both inputs in one pass is what makes the learner fast.
Both forms use He initialisation: with PyTorch's default init the signal of a 50-layer ReLU stack
shrinks by a constant factor per layer and the output is constant in the input.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def _he_(weight: torch.Tensor, fan_in: int, gain: float = math.sqrt(2.0)) -> None:
    with torch.no_grad():
        weight.normal_(0.0, gain / math.sqrt(fan_in))


def mlp(in_dim: int, out_dim: int, width: int = 16, depth: int = 50) -> nn.Sequential:
    """Input layer, ``depth`` hidden layers of ``width`` units (ReLU), linear output layer."""
    dims = [in_dim] + [width] * (depth + 1)
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        lin = nn.Linear(a, b)
        _he_(lin.weight, a)
        nn.init.zeros_(lin.bias)
        layers += [lin, nn.ReLU()]
    out = nn.Linear(width, out_dim)
    _he_(out.weight, width, gain=1.0)
    nn.init.zeros_(out.bias)
    layers.append(out)
    return nn.Sequential(*layers)


class EnsembleMLP(nn.Module):
    """``members`` independent MLPs of the same shape; input (E, B, in) → output (E, B, out)."""

    def __init__(self, members: int, in_dim: int, out_dim: int, width: int = 16, depth: int = 50) -> None:
        super().__init__()
        self.members = members
        dims = [in_dim] + [width] * (depth + 1) + [out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            w = torch.empty(members, a, b)
            _he_(w, a, gain=1.0 if i == len(dims) - 2 else math.sqrt(2.0))
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(members, 1, b)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _StackForward.apply(x, *self.weights, *self.biases)

    def member(self, i: int) -> nn.Sequential:
        """Member ``i`` as an ``nn.Sequential`` sharing nothing (a copy of its current weights)."""
        dims = [self.weights[0].shape[1]] + [w.shape[2] for w in self.weights]
        layers: list[nn.Module] = []
        for j, (w, b) in enumerate(zip(self.weights, self.biases)):
            lin = nn.Linear(dims[j], dims[j + 1])
            with torch.no_grad():
                lin.weight.copy_(w[i].T)
                lin.bias.copy_(b[i, 0])
            layers.append(lin)
            if j < len(self.weights) - 1:
                layers.append(nn.ReLU())
        return nn.Sequential(*layers)

    def load_members(self, nets: list[nn.Sequential]) -> None:
        """Copy the weights of plain MLPs (as built by :func:`mlp`) into the members."""
        linears = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        with torch.no_grad():
            for j, (w, b) in enumerate(zip(self.weights, self.biases)):
                for i, lins in enumerate(linears):
                    w[i].copy_(lins[j].weight.T)
                    b[i, 0].copy_(lins[j].bias)


class _StackForward(torch.autograd.Function):
    """Forward and backward of a ReLU stack of batched affine layers, written out by hand.

    Autograd's per-layer bookkeeping (graph nodes, gradient accumulation) costs more than the
    16-unit matrix products themselves; one Function for the whole stack keeps only the products.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, *params: torch.Tensor) -> torch.Tensor:
        half = len(params) // 2
        weights, biases = params[:half], params[half:]
        acts = [x]
        for i, (w, b) in enumerate(zip(weights, biases)):
            x = torch.baddbmm(b, x, w)
            if i < half - 1:
                x.relu_()
            acts.append(x)
        ctx.save_for_backward(*acts[:-1], *weights)
        ctx.layers = half
        return x

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        saved = ctx.saved_tensors
        n = ctx.layers
        acts, weights = saved[:n], saved[n:]
        gw: list[torch.Tensor | None] = [None] * n
        gb: list[torch.Tensor | None] = [None] * n
        for i in range(n - 1, -1, -1):
            if i < n - 1:
                g = torch.ops.aten.threshold_backward(g, acts[i + 1], 0)
            gw[i] = torch.bmm(acts[i].transpose(1, 2), g)
            gb[i] = g.sum(dim=1, keepdim=True)
            if i > 0 or ctx.needs_input_grad[0]:
                g = torch.bmm(g, weights[i].transpose(1, 2))
        gx = g if ctx.needs_input_grad[0] else None
        return (gx, *gw, *gb)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """θ' ← τ θ + (1 − τ) θ'."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
