"""The paper's networks: deep, narrow fully connected stacks (input layer, 50 hidden layers of 16
units, output layer), as plain ``nn.Sequential`` and as an ensemble that evaluates several members
(the twin critics) in one batched matrix product per layer.

The ensemble exists for speed: with 16-unit layers a forward pass is dominated by per-layer overhead,
not arithmetic, so evaluating both critics on both inputs in one pass is what makes the learner fast;
where a C compiler is available a whole stack's forward or backward is one call of a compiled loop
(`common.algo.stack_kernel`), the PyTorch ops otherwise.
Both forms use He initialisation: with PyTorch's default init the signal of a 50-layer ReLU stack
shrinks by a constant factor per layer and the output is constant in the input.
"""

from __future__ import annotations

import ctypes
import logging
import math
from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import nn

from common import numerics
from common.algo import stack_kernel

log = logging.getLogger(__name__)

Params = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""A stack's parameters in `EnsembleMLP.parameters()` order: w_in, b_in, w_h, b_h, w_out, b_out."""


def _he_(weight: torch.Tensor, fan_in: int, gain: float = math.sqrt(2.0)) -> None:
    with torch.no_grad():
        weight.normal_(0.0, gain / math.sqrt(fan_in))


def activation(negative_slope: float = 0.0) -> nn.Module:
    """The hidden layers' activation: ReLU (the paper's stacks, slope 0) or a leaky ReLU."""
    return nn.LeakyReLU(negative_slope) if negative_slope else nn.ReLU()


def _check_slope(negative_slope: float) -> float:
    if not 0.0 <= negative_slope < 1.0:
        raise ValueError(f"negative_slope must be in [0, 1), not {negative_slope}")
    return float(negative_slope)


def mlp(in_dim: int, out_dim: int, width: int = 16, depth: int = 50, negative_slope: float = 0.0) -> nn.Sequential:
    """Input layer, ``depth`` hidden layers of ``width`` units (ReLU, or a leaky ReLU of
    ``negative_slope``), linear output layer."""
    _check_slope(negative_slope)
    dims = [in_dim] + [width] * (depth + 1)
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        lin = nn.Linear(a, b)
        _he_(lin.weight, a)
        nn.init.zeros_(lin.bias)
        layers += [lin, activation(negative_slope)]
    out = nn.Linear(width, out_dim)
    _he_(out.weight, width, gain=1.0)
    nn.init.zeros_(out.bias)
    layers.append(out)
    return nn.Sequential(*layers)


class EnsembleMLP(nn.Module):
    """``members`` independent MLPs of the same shape; input (E, B, in) → output (E, B, out).

    Stored fused: the input layer, *all* hidden layers as one (depth, E, width, width) tensor, and the
    output layer, so that autograd and Adam see six tensors instead of two per layer (their per-tensor
    bookkeeping cost more than the 16-unit products) and every hidden layer's weight gradient is one
    batched product. ``state_dict`` keeps the per-layer layout of earlier versions (``weights.i``,
    ``biases.i``: (E, in, out) and (E, 1, out) for layer i), which checkpoints and Weights messages use.
    """

    def __init__(self, members: int, in_dim: int, out_dim: int, width: int = 16, depth: int = 50,
                 negative_slope: float = 0.0, layer_norm: bool = False) -> None:
        super().__init__()
        if depth < 1:
            raise ValueError(f"depth must be at least 1, not {depth}")
        self.members, self.depth = members, depth
        self.negative_slope = _check_slope(negative_slope)
        """The hidden layers' negative slope: 0 is ReLU (the paper's); above, a leaky ReLU."""
        self.layer_norm = bool(layer_norm)
        """Each hidden layer's pre-activation normalised over its units before the activation (layer
        normalisation without gain or bias, ``nn.LayerNorm(width, elementwise_affine=False)``): its
        units are centred in every row, so a layer cannot die whole. Not the paper's (it names no
        normalisation); no parameters, so the weights' layout is the plain stack's."""
        self.w_in = nn.Parameter(torch.empty(members, in_dim, width))
        self.b_in = nn.Parameter(torch.zeros(members, 1, width))
        self.w_h = nn.Parameter(torch.empty(depth, members, width, width))
        self.b_h = nn.Parameter(torch.zeros(depth, members, 1, width))
        self.w_out = nn.Parameter(torch.empty(members, width, out_dim))
        self.b_out = nn.Parameter(torch.zeros(members, 1, out_dim))
        _he_(self.w_in, in_dim)
        _he_(self.w_h, width)
        _he_(self.w_out, width, gain=1.0)
        self._spare_acts: dict[tuple[int, int], torch.Tensor] = {}
        self._views_of: tuple[int, int] | None = None
        self._views: tuple[tuple[torch.Tensor, ...], ...] = ()
        self._register_state_dict_hook(_per_layer_state)
        self.register_load_state_dict_pre_hook(_fused_state)

    @property
    def weights(self) -> list[torch.Tensor]:
        """Layer i's weight (E, in, out), as views of the fused storage (writes go through)."""
        return [self.w_in, *self.w_h.unbind(0), self.w_out]

    @property
    def biases(self) -> list[torch.Tensor]:
        return [self.b_in, *self.b_h.unbind(0), self.b_out]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (E, B, in), or (B, in) for the same input to every member → (E, B, out).

        The compiled kernel (`common.algo.stack_kernel`) does the whole stack in one call where it
        is available; a pass that needs no gradient skips autograd and keeps no activations."""
        params = self._params()
        lib = stack_kernel.load()
        if lib is not None and stack_kernel.usable(x, self.w_h):
            if torch.is_grad_enabled() and (x.requires_grad or self.w_h.requires_grad):
                return _KernelStack.apply(x, *params, lib, self.negative_slope, self.layer_norm)
            return stack_kernel.forward(lib, x, *params, keep_acts=False, slope=self.negative_slope,
                                        norm=self.layer_norm)[0]
        if x.dim() == 2:
            x = x.expand(self.members, -1, -1)
        return _StackForward.apply(x, *params, self._hidden_views(), self.negative_slope, self.layer_norm)

    def record(self, x: torch.Tensor, members: int | None = None) -> tuple[torch.Tensor, Pass]:
        """A pass outside autograd that keeps what :meth:`backprop` needs: for updates that write out
        their losses' gradient instead of recording a graph (autograd's engine and its per-node
        bookkeeping cost more than these networks' arithmetic). x as for :meth:`forward`; with
        ``members`` only the first that many members are evaluated (y is (members, B, out))."""
        m = self.members if members is None else members
        if not 1 <= m <= self.members:
            raise ValueError(f"members must be 1..{self.members}, not {members}")
        params = cast(Params, tuple(p.detach() for p in self._params()))
        lib = stack_kernel.load()
        if lib is not None and stack_kernel.usable(x, self.w_h):
            x = x.detach().contiguous()
            key = (m, x.shape[-2])
            y, acts, norm_rec = stack_kernel.forward(lib, x, *params, keep_acts=True, members=m,
                                                     acts_buffer=self._spare_acts.pop(key, None),
                                                     slope=self.negative_slope, norm=self.layer_norm)
            return y, Pass(x, acts, lib, m, norm_rec)
        views = self._hidden_views()
        first = params
        if m < self.members:
            first = cast(Params, tuple(p[:m] if i not in (2, 3) else p[:, :m] for i, p in enumerate(params)))
            views = tuple(tuple(v[:m] for v in vs) for vs in views)
        with torch.no_grad():
            y, layers, record = _torch_forward(x.expand(m, -1, -1) if x.dim() == 2 else x[:m], first, views,
                                               self.negative_slope, self.layer_norm)
        return y, Pass(x.detach(), layers, None, m, record)

    def backprop(self, p: Pass, g: torch.Tensor, need_x: bool, need_w: bool,
                 into_grad: bool = False) -> tuple[torch.Tensor | None, tuple[torch.Tensor, ...] | None]:
        """(∂L/∂x, ∂L/∂ each parameter in ``parameters()`` order) of a recorded pass, for
        g = ∂L/∂y (E, B, out); what is not asked for is None. ∂L/∂x is summed over the members when
        they read one x. ``into_grad`` writes the weight gradients into the parameters' ``.grad``
        (made on first use), overwriting what was there: an update's step reuses their memory."""
        if p.acts is None:
            raise ValueError("this pass was released; record it again")
        if need_w and p.members < self.members:
            raise ValueError(f"weight gradients need every member's pass ({p.members} of {self.members} recorded)")
        w_in, w_h, w_out = self.w_in.detach(), self.w_h.detach(), self.w_out.detach()
        if p.lib is not None:
            out = None
            if into_grad and need_w:
                out = tuple(q.grad if q.grad is not None and q.grad.shape == q.shape and q.grad.is_contiguous()
                            else torch.empty_like(q) for q in self._params())
            gx, *grads = stack_kernel.backward(p.lib, g, p.x, w_in, w_h, w_out, p.acts, need_x, need_w, out,
                                               self.negative_slope, p.norm_rec)
        else:
            m, w_t = p.members, self._hidden_views()[2]
            x = p.x.expand(m, -1, -1) if p.x.dim() == 2 else p.x[:m]
            if m < self.members:
                w_in, w_out, w_t = w_in[:m], w_out[:m], tuple(v[:m] for v in w_t)
            with torch.no_grad():
                gx, *grads = _torch_backward(g, x, w_in, w_out, p.acts, w_t, need_x, need_w, self.negative_slope,
                                             p.norm_rec)
            if gx is not None and p.x.dim() == 2:
                gx = gx.sum(dim=0)
        if not need_w:
            return gx, None
        weights = cast(tuple[torch.Tensor, ...], tuple(grads))  # all there when asked for
        if into_grad:
            weights = tuple(q.grad.copy_(grad) if q.grad is not None and q.grad is not grad
                            and q.grad.shape == grad.shape else grad for q, grad in zip(self._params(), weights))
            self.set_grads(weights)
        return gx, weights

    def release(self, p: Pass) -> None:
        """Hand a recorded pass's activations back for the next :meth:`record` of the same shape
        (a few hundred kB each time; fresh memory costs cache misses): ``p`` cannot be used after."""
        if p.lib is not None and p.acts is not None:
            self._spare_acts[(p.members, p.acts.shape[2])] = p.acts
        p.acts = None

    def set_grads(self, grads: tuple[torch.Tensor, ...]) -> None:
        """Give each parameter its gradient (from :meth:`backprop`) for the optimiser's step."""
        for param, grad in zip(self._params(), grads):
            param.grad = grad

    def _params(self) -> Params:
        return self.w_in, self.b_in, self.w_h, self.b_h, self.w_out, self.b_out

    def _hidden_views(self) -> tuple[tuple[torch.Tensor, ...], ...]:
        """The hidden layers' weights, biases and transposed weights as per-layer views, made once:
        unbinding 50 layers costs as much as several of their products, and every optimiser step, soft
        update and checkpoint load writes the fused tensors in place, so the views stay current. They
        are made again when the storage changes (a copy of the module, a move to another device)."""
        key = (self.w_h.data_ptr(), self.b_h.data_ptr())
        if self._views_of != key:
            w, b = self.w_h.detach(), self.b_h.detach()
            self._views = (w.unbind(0), b.unbind(0), w.transpose(-1, -2).unbind(0))
            self._views_of = key
        return self._views

    def member(self, i: int) -> nn.Sequential:
        """Member ``i`` as an ``nn.Sequential`` sharing nothing (a copy of its current weights)."""
        weights, biases = self.weights, self.biases
        layers: list[nn.Module] = []
        for j, (w, b) in enumerate(zip(weights, biases)):
            lin = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                lin.weight.copy_(w[i].T)
                lin.bias.copy_(b[i, 0])
            layers.append(lin)
            if j < len(weights) - 1:
                if self.layer_norm:
                    layers.append(nn.LayerNorm(w.shape[2], elementwise_affine=False))
                layers.append(activation(self.negative_slope))
        return nn.Sequential(*layers)

    def load_members(self, nets: list[nn.Sequential]) -> None:
        """Copy the weights of plain MLPs (as built by :func:`mlp`) into the members."""
        linears = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        with torch.no_grad():
            for j, (w, b) in enumerate(zip(self.weights, self.biases)):
                for i, lins in enumerate(linears):
                    w[i].copy_(lins[j].weight.T)
                    b[i, 0].copy_(lins[j].bias)


_FUSED = ("w_in", "b_in", "w_h", "b_h", "w_out", "b_out")


def _per_layer_state(module: EnsembleMLP, state: dict, prefix: str, _meta) -> None:
    """state_dict hook: the fused tensors as the per-layer ``weights.i`` / ``biases.i`` entries."""
    for kind, parts in (("weights", ("w_in", "w_h", "w_out")), ("biases", ("b_in", "b_h", "b_out"))):
        first, hidden, last = (state.pop(prefix + name) for name in parts)
        for i, t in enumerate([first, *hidden.unbind(0), last]):
            state[f"{prefix}{kind}.{i}"] = t


def _fused_state(module: EnsembleMLP, state: dict, prefix: str, *_args) -> None:
    """load_state_dict pre-hook: per-layer entries (this version's state_dict and earlier versions'
    checkpoints) back into the fused tensors; a wrong layer count is left for the strict check."""
    n = module.depth + 2
    for kind, parts in (("weights", ("w_in", "w_h", "w_out")), ("biases", ("b_in", "b_h", "b_out"))):
        keys = [f"{prefix}{kind}.{i}" for i in range(n)]
        if not all(k in state for k in keys) or f"{prefix}{kind}.{n}" in state:
            continue
        layers = [state.pop(k) for k in keys]
        state[prefix + parts[0]], state[prefix + parts[2]] = layers[0], layers[-1]
        state[prefix + parts[1]] = torch.stack([torch.as_tensor(t) for t in layers[1:-1]])


def fuse_adam_state(saved: dict, depth: int) -> dict:
    """An Adam state_dict of an earlier version (one entry per layer tensor: the 2 (depth + 2) weights,
    then the biases) in the fused layout of :class:`EnsembleMLP` (w_in, b_in, w_h, b_h, w_out, b_out);
    a state_dict already fused is returned as it is."""
    n = depth + 2
    old = saved["state"]
    if len(saved["param_groups"][0]["params"]) != 2 * n:
        return saved
    hidden = old.get(2, {}).get("exp_avg")  # with depth 1 both layouts have six entries: the fused
    if hidden is not None and hidden.ndim == 4:  # one's third is the (depth, E, out, in) hidden stack
        return saved

    def fused(first: int, last: int) -> dict:
        if first not in old:
            return {}
        entries = [old[i] for i in range(first, last)]
        return {k: (torch.stack([e[k] for e in entries]) if k != "step" else entries[0][k]) for k in entries[0]}

    w, b = 0, n  # where the weights and the biases begin
    state = {0: old.get(w), 1: old.get(b), 2: fused(w + 1, w + n - 1), 3: fused(b + 1, b + n - 1),
             4: old.get(w + n - 1), 5: old.get(b + n - 1)}
    groups = [dict(saved["param_groups"][0], params=list(range(6)))]
    return {"state": {i: v for i, v in state.items() if v}, "param_groups": groups}


class _KernelStack(torch.autograd.Function):
    """The stack's forward and backward as one call each of the compiled kernel."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, w_in: torch.Tensor, b_in: torch.Tensor, w_h: torch.Tensor,
                b_h: torch.Tensor, w_out: torch.Tensor, b_out: torch.Tensor, lib, slope: float,
                norm: bool) -> torch.Tensor:
        x = x.detach().contiguous()
        y, acts, norm_rec = stack_kernel.forward(lib, x, w_in, b_in, w_h, b_h, w_out, b_out, keep_acts=True,
                                                 slope=slope, norm=norm)
        ctx.save_for_backward(x, w_in, w_h, w_out, acts, norm_rec)  # (weights saved: autograd checks they were not changed since)
        ctx.lib, ctx.slope = lib, slope
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        x, w_in, w_h, w_out, acts, norm_rec = ctx.saved_tensors
        need_x, need_w = ctx.needs_input_grad[0], any(ctx.needs_input_grad[1:7])
        return (*stack_kernel.backward(ctx.lib, g, x, w_in.detach(), w_h.detach(), w_out.detach(), acts,
                                       need_x, need_w, slope=ctx.slope, norm_rec=norm_rec), None, None, None)


class _StackForward(torch.autograd.Function):
    """Forward and backward of a ReLU stack of batched affine layers, written out by hand (the
    PyTorch ops: where the kernel is not available, or for float64 and GPU tensors).

    Autograd's per-layer bookkeeping (graph nodes, gradient accumulation) costs more than the
    16-unit matrix products themselves; one Function for the whole stack keeps only the products,
    and the hidden layers' weight and bias gradients are one batched product and one sum each.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, w_in: torch.Tensor, b_in: torch.Tensor, w_h: torch.Tensor,
                b_h: torch.Tensor, w_out: torch.Tensor, b_out: torch.Tensor,
                views: tuple[tuple[torch.Tensor, ...], ...], slope: float, norm: bool) -> torch.Tensor:
        """``views``: the hidden layers' weights, biases and transposed weights, per layer
        (`EnsembleMLP._hidden_views`); ``slope``: their activation's negative slope; ``norm``: layer
        normalisation before it."""
        y, acts, norm_rec = _torch_forward(x, (w_in, b_in, w_h, b_h, w_out, b_out), views, slope, norm)
        ctx.save_for_backward(x, w_in, w_h, w_out, *acts)
        ctx.w_t, ctx.slope, ctx.norm_rec = views[2], slope, norm_rec  # (intermediates, not inputs: on ctx)
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        x, w_in, w_h, w_out, *acts = ctx.saved_tensors  # (w_h saved: autograd checks it was not changed since)
        need_x, need_w = ctx.needs_input_grad[0], any(ctx.needs_input_grad[1:])
        return (*_torch_backward(g, x, w_in, w_out, acts, ctx.w_t, need_x, need_w, ctx.slope, ctx.norm_rec),
                None, None, None)


@dataclass
class Pass:
    """What :meth:`EnsembleMLP.record` keeps of a pass for its backward."""

    x: torch.Tensor
    acts: Any
    """Every hidden layer's output after its activation: one (L + 1, E, B, W) tensor from the kernel, a
    list of (E, B, W) tensors from the PyTorch ops."""
    lib: ctypes.CDLL | None
    members: int
    """How many members (the first) the pass evaluated."""
    norm_rec: Any = None
    """With layer normalisation, each layer's normalised pre-activations z and per-row 1 / sqrt(var + eps):
    an (L + 1, E, B, W + 1) tensor from the kernel, a list of (z, 1 / sqrt(var + eps)) pairs from the PyTorch ops; None
    without it."""


def _act_(h: torch.Tensor, slope: float) -> torch.Tensor:
    return torch.nn.functional.leaky_relu_(h, slope) if slope else h.relu_()


LN_EPS = 1e-5
"""The layer normalisation's epsilon (PyTorch's LayerNorm default; the kernel's LN_EPS)."""


def _torch_forward(x: torch.Tensor, params, views, slope: float = 0.0, norm: bool = False
                   ) -> tuple[torch.Tensor, list[torch.Tensor], list[tuple[torch.Tensor, torch.Tensor]] | None]:
    """(y, each hidden layer's output, with ``norm`` each layer's (z, 1 / sqrt(var + eps)), else None)."""
    w_in, b_in, _, _, w_out, b_out = params
    norm_rec: list[tuple[torch.Tensor, torch.Tensor]] | None = [] if norm else None

    def layer(a: torch.Tensor) -> torch.Tensor:
        if norm_rec is not None:
            a = a - a.mean(dim=-1, keepdim=True)
            r = torch.rsqrt(a.square().mean(dim=-1, keepdim=True) + LN_EPS)
            a = a * r
            norm_rec.append((a.clone(), r))
        return _act_(a, slope)
    h = layer(torch.baddbmm(b_in, x, w_in))
    acts = [h]
    for w, b in zip(views[0], views[1]):
        h = layer(torch.baddbmm(b, h, w))
        acts.append(h)
    return torch.baddbmm(b_out, h, w_out), acts, norm_rec


def _torch_backward(g: torch.Tensor, x: torch.Tensor, w_in: torch.Tensor, w_out: torch.Tensor,
                    acts: list[torch.Tensor], w_t: tuple[torch.Tensor, ...], need_x: bool,
                    need_w: bool, slope: float = 0.0,
                    norm_rec: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> tuple[torch.Tensor | None, ...]:
    """(gx, gw_in, gb_in, gw_h, gb_h, gw_out, gb_out); the weights' entries None unless ``need_w``;
    ``norm_rec``: the forward's, when it normalised."""
    def gate(grad: torch.Tensor, i: int) -> torch.Tensor:
        """The gradient through layer i's activation, from its output (whose sign is its input's), and
        through its normalisation when there is one (z: its normalised values)."""
        out = acts[i]
        if slope:
            grad = torch.ops.aten.leaky_relu_backward(grad, out, slope, True)
        else:
            grad = torch.ops.aten.threshold_backward(grad, out, 0)
        if norm_rec is None:
            return grad
        z, r = norm_rec[i]
        return r * (grad - grad.mean(dim=-1, keepdim=True) - z * (grad * z).mean(dim=-1, keepdim=True))
    gw_out = torch.bmm(acts[-1].transpose(1, 2), g) if need_w else None
    gb_out = g.sum(dim=1, keepdim=True) if need_w else None
    g = gate(torch.bmm(g, w_out.transpose(1, 2)), len(acts) - 1)
    grads: list[torch.Tensor] = [g] * len(w_t)  # at each hidden layer's pre-activation
    for i in range(len(w_t) - 1, -1, -1):
        grads[i] = g
        g = gate(torch.bmm(g, w_t[i]), i)
    gx = torch.bmm(g, w_in.transpose(1, 2)) if need_x else None
    if not need_w:  # a frozen stack (the critic in the actor's step): only the input's gradient
        return gx, None, None, None, None, None, None
    G = torch.stack(grads)
    gw_h = torch.matmul(torch.stack(acts[:-1]).transpose(-1, -2), G)
    gb_h = G.sum(dim=2, keepdim=True)
    gw_in = torch.bmm(x.transpose(1, 2), g)
    gb_in = g.sum(dim=1, keepdim=True)
    return gx, gw_in, gb_in, gw_h, gb_h, gw_out, gb_out


def cpu_setup(threads: int = 1) -> None:
    """For a process that trains the networks: ``threads`` CPU threads, and subnormal floats flushed
    to zero. The Adam moments of units whose gradient is zero (dead ReLUs: two thirds of a hidden
    layer's weight gradients here) decay geometrically into the subnormal range, which x86 cores
    compute slowly: a third of the critic's first moments after 1,200 steps, and Adam's share of an
    update's time 23.5 % against 14.2 % flushed (docs/benchmarks.md, "Learner update"). Values below
    1.2e-38 become 0."""
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    trouble = numerics.problem()
    if trouble:
        log.warning(trouble)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """θ' ← τ θ + (1 − τ) θ'."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
