"""The compiled stack kernel against the PyTorch ops it replaces, its build and its fallback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from common import numerics
from common.algo import stack_kernel
from common.algo.networks import EnsembleMLP

ROOT = Path(__file__).resolve().parents[1]

needs_kernel = pytest.mark.skipif(stack_kernel.load() is None, reason="no C compiler for the stack kernel")


def _grads(net: EnsembleMLP, x: torch.Tensor, g: torch.Tensor, kernel: bool, monkeypatch) -> list[torch.Tensor]:
    monkeypatch.setenv("HGCR_STACK_KERNEL", "auto" if kernel else "off")
    net.zero_grad(set_to_none=True)
    x = x.detach().clone().requires_grad_(True)
    y = net(x)
    y.backward(g)
    grads = [x.grad, *(p.grad for p in net.parameters())]
    assert all(g is not None for g in grads)
    return [y.detach(), *(g for g in grads if g is not None)]


@needs_kernel
@pytest.mark.parametrize("norm", [False, True])
@pytest.mark.parametrize("slope", [0.0, 0.01])
@pytest.mark.parametrize("members, rows, n_in, width, n_out, shared", [
    (2, 128, 40, 16, 1, False),   # the twin critics on (s, a) and (s, w)
    (2, 64, 40, 16, 1, True),     # the critics on one input (targets, the actor's step)
    (1, 37, 34, 16, 6, False),    # μ at an odd batch (rows not a multiple of four)
    (3, 9, 5, 16, 3, False),      # three members, a small batch
    (1, 37, 34, 16, 6, True),     # one member reading a 2-D input
])
def test_the_kernel_computes_what_the_pytorch_ops_compute(monkeypatch, members, rows, n_in, width, n_out, shared,
                                                         slope, norm):
    torch.manual_seed(0)
    net = EnsembleMLP(members, n_in, n_out, width, depth=12, negative_slope=slope, layer_norm=norm)
    x = torch.randn(rows, n_in) if shared else torch.randn(members, rows, n_in)
    g = torch.randn(members, rows, n_out)
    ref = _grads(net, x, g, kernel=False, monkeypatch=monkeypatch)
    got = _grads(net, x, g, kernel=True, monkeypatch=monkeypatch)
    names = ["y", "x", "w_in", "b_in", "w_h", "b_h", "w_out", "b_out"]
    for name, a, b in zip(names, ref, got):
        assert a.shape == b.shape, name
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * float(a.abs().max())), name


def test_the_kernel_takes_float32_16_unit_stacks_on_the_cpu_only():
    x = torch.zeros(2, 3, 5)
    assert stack_kernel.usable(x, EnsembleMLP(2, 5, 1, 16, 2).w_h)
    assert not stack_kernel.usable(x, EnsembleMLP(2, 5, 1, 32, 2).w_h)  # PyTorch's products are faster there
    assert not stack_kernel.usable(x.double(), EnsembleMLP(2, 5, 1, 16, 2).double().w_h)


@needs_kernel
def test_a_call_with_a_wrong_shape_raises_naming_the_tensor_instead_of_reading_past_it():
    """The kernel reads raw pointers: a caller's mistake must be a ValueError, not a segfault."""
    lib = stack_kernel.load()
    net = EnsembleMLP(2, 5, 1, 16, 3)
    w_in, b_in, w_h, b_h, w_out, b_out = (p.detach() for p in net.parameters())
    y, acts, _ = stack_kernel.forward(lib, torch.zeros(2, 4, 5), w_in, b_in, w_h, b_h, w_out, b_out, keep_acts=True)
    assert y.shape == (2, 4, 1)
    with pytest.raises(ValueError, match="input \\(2, 4, 6\\) for 2 members of 5 inputs"):
        stack_kernel.forward(lib, torch.zeros(2, 4, 6), w_in, b_in, w_h, b_h, w_out, b_out, keep_acts=False)
    with pytest.raises(ValueError, match="are not of one stack"):
        stack_kernel.forward(lib, torch.zeros(4, 5), w_in, b_in, w_h, b_h, w_out[:1], b_out, keep_acts=False)
    with pytest.raises(ValueError, match="3 members asked of a stack of 2"):
        stack_kernel.forward(lib, torch.zeros(4, 5), w_in, b_in, w_h, b_h, w_out, b_out, keep_acts=False, members=3)
    with pytest.raises(ValueError, match="`g` is torch.float32 \\(2, 4, 2\\)"):
        stack_kernel.backward(lib, torch.zeros(2, 4, 2), torch.zeros(2, 4, 5), w_in, w_h, w_out, acts, True, True)
    with pytest.raises(ValueError, match="`x` is torch.float64"):
        stack_kernel.backward(lib, torch.zeros(2, 4, 1), torch.zeros(2, 4, 5).double(), w_in, w_h, w_out, acts,
                              True, True)
    with pytest.raises(ValueError, match="`acts` is torch.float32 \\(3, 2, 4, 16\\)"):  # a layer short
        stack_kernel.backward(lib, torch.zeros(2, 4, 1), torch.zeros(2, 4, 5), w_in, w_h, w_out, acts[1:], True, True)


@needs_kernel
def test_a_frozen_stack_gives_only_its_input_gradient_and_no_grad_passes_keep_nothing(monkeypatch):
    monkeypatch.setenv("HGCR_STACK_KERNEL", "auto")
    torch.manual_seed(1)
    net = EnsembleMLP(2, 10, 1, 16, depth=6)
    for p in net.parameters():
        p.requires_grad_(False)
    x = torch.randn(2, 8, 10, requires_grad=True)
    net(x).sum().backward()
    assert x.grad is not None and all(p.grad is None for p in net.parameters())
    with torch.no_grad():
        y = net(x)
    assert y.grad_fn is None
    monkeypatch.setenv("HGCR_STACK_KERNEL", "off")
    with torch.no_grad():
        assert torch.allclose(y, net(x), atol=1e-6)


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env})


@needs_kernel
def test_the_kernel_is_built_once_into_its_cache(tmp_path):
    probe = ("import torch; from common.algo import stack_kernel; from common.algo.networks import EnsembleMLP\n"
             "print('kernel', stack_kernel.load() is not None)\n"
             "print('y', float(EnsembleMLP(2, 5, 1, 16, 4)(torch.ones(2, 3, 5)).sum()))")
    first = _python(probe, HGCR_CACHE_DIR=str(tmp_path))
    assert "kernel True" in first.stdout, first.stderr
    built = sorted(tmp_path.glob("stack_kernel-*.so"))
    assert len(built) == 1 and not list(tmp_path.glob("*.tmp*"))
    stamp = built[0].stat().st_mtime_ns
    again = _python(probe, HGCR_CACHE_DIR=str(tmp_path))
    assert "kernel True" in again.stdout and built[0].stat().st_mtime_ns == stamp  # loaded, not rebuilt


def _fresh_load(monkeypatch, caplog, **env: str):
    """`load()` as a new process would run it, with ``env`` (the module's memo reset)."""
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setattr(stack_kernel, "_tried", False)
    monkeypatch.setattr(stack_kernel, "_lib", None)
    with caplog.at_level("INFO", logger=stack_kernel.__name__):
        return stack_kernel.load()


def test_without_a_compiler_or_switched_off_the_networks_run_on_pytorch_ops(tmp_path, monkeypatch, caplog):
    assert _fresh_load(monkeypatch, caplog, HGCR_CACHE_DIR=str(tmp_path / "other"), CC="/nonexistent/cc") is None
    assert "stack kernel unavailable" in caplog.text and "/nonexistent/cc" in caplog.text
    assert torch.isfinite(EnsembleMLP(2, 5, 1, 16, 4)(torch.ones(2, 3, 5))).all()
    caplog.clear()
    assert _fresh_load(monkeypatch, caplog, HGCR_STACK_KERNEL="off", HGCR_CACHE_DIR=str(tmp_path / "off")) is None
    assert "stack kernel off" in caplog.text and not (tmp_path / "off").exists()


@needs_kernel
@pytest.mark.skipif(not numerics.runs_level(), reason="not an x86-64-v3 CPU")
def test_without_a_compiler_the_prebuilt_library_for_this_cpu_computes_what_pytorch_computes(tmp_path, monkeypatch,
                                                                                             caplog):
    """The image's case: the kernel built at image-build time (`python -m common.algo.stack_kernel`),
    loaded where no compiler is; a folder without a library of this source is refused by name."""
    built = stack_kernel.prebuild(tmp_path / "prebuilt")
    assert built.name.endswith("-x86-64-v3.so")
    assert _fresh_load(monkeypatch, caplog, HGCR_CACHE_DIR=str(tmp_path / "cache"), CC="/nonexistent/cc",
                       HGCR_STACK_KERNEL_DIR=str(tmp_path / "prebuilt")) is not None
    assert "prebuilt stack_kernel-" in caplog.text and not (tmp_path / "cache").exists()
    torch.manual_seed(4)
    net = EnsembleMLP(2, 9, 1, 16, depth=8)
    x, g = torch.randn(2, 11, 9), torch.randn(2, 11, 1)
    got = _grads(net, x, g, kernel=True, monkeypatch=monkeypatch)
    ref = _grads(net, x, g, kernel=False, monkeypatch=monkeypatch)
    for a, b in zip(ref, got):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * float(a.abs().max()))
    caplog.clear()
    (tmp_path / "empty").mkdir()
    assert _fresh_load(monkeypatch, caplog, CC="/nonexistent/cc", HGCR_STACK_KERNEL="auto",
                       HGCR_STACK_KERNEL_DIR=str(tmp_path / "empty")) is None
    assert "no prebuilt kernel for this source in " + str(tmp_path / "empty") in caplog.text


@needs_kernel
@pytest.mark.skipif(not numerics.runs_level(), reason="not an x86-64-v3 CPU")
def test_the_numerics_are_pinned_to_x86_64_v3_unless_told_native(tmp_path):
    """A result must not depend on which x86-64 generation ran it (an AVX-512 CPU's own code rounds
    otherwise: common/numerics.py): a process of the project builds the kernel for x86-64-v3, the
    prebuilt library's target, and runs ATen at AVX2; ``HGCR_NUMERICS=native`` gives the CPU's own."""
    probe = ("import common, torch; from common.algo import stack_kernel; from common.algo.networks import "
             "EnsembleMLP; torch.manual_seed(4); x = torch.randn(2, 11, 9); net = EnsembleMLP(2, 9, 1, 16, "
             "depth=8); y = net(x); print(stack_kernel.target(), torch.backends.cpu.get_cpu_capability()); "
             f"torch.save(y, {str(tmp_path)!r} + '/' + stack_kernel.target() + '.pt')")
    env = {k: v for k, v in os.environ.items() if k not in ("ATEN_CPU_CAPABILITY", "HGCR_NUMERICS")}

    def run(**extra: str) -> list[str]:
        return subprocess.run([sys.executable, "-c", probe], env=env | extra, capture_output=True, text=True,
                              check=True, cwd=Path(__file__).parents[1]).stdout.split()

    assert run(HGCR_CACHE_DIR=str(tmp_path / "cache")) == ["x86-64-v3", "AVX2"]
    y = torch.load(tmp_path / "x86-64-v3.pt")
    # the image's prebuilt library (no compiler) computes the bits the compiled one does
    stack_kernel.prebuild(tmp_path / "prebuilt")
    assert run(HGCR_CACHE_DIR=str(tmp_path / "none"), CC="/nonexistent/cc",
               HGCR_STACK_KERNEL_DIR=str(tmp_path / "prebuilt")) == ["x86-64-v3", "AVX2"]
    assert torch.equal(torch.load(tmp_path / "x86-64-v3.pt"), y)
    native = run(HGCR_CACHE_DIR=str(tmp_path / "cache"), HGCR_NUMERICS="native")
    assert native[0] == "native" and (native[1] == "AVX512") == ("avx512f" in numerics.cpu_flags())
    assert run(HGCR_CACHE_DIR=str(tmp_path / "cache"), ATEN_CPU_CAPABILITY="default")[1] == "DEFAULT"  # the user's
    bad = subprocess.run([sys.executable, "-c", "import common"], env=env | {"HGCR_NUMERICS": "fast"},
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "HGCR_NUMERICS='fast': expected pinned (the default) or native" in bad.stderr


@pytest.mark.parametrize("kernel", [pytest.param(True, marks=needs_kernel), False])
@pytest.mark.parametrize("shared, norm", [(False, False), (True, False), (False, True)])
def test_a_recorded_pass_back_propagates_what_autograd_computes(monkeypatch, kernel, shared, norm):
    """`record` + `backprop` (the update's path, outside autograd) against autograd through
    `forward`, on both backends; a pass of the first member alone gives that member's input gradient."""
    monkeypatch.setenv("HGCR_STACK_KERNEL", "auto" if kernel else "off")
    torch.manual_seed(2)
    net = EnsembleMLP(2, 9, 3, 16, depth=5, layer_norm=norm)
    x = torch.randn(12, 9) if shared else torch.randn(2, 12, 9)
    g = torch.randn(2, 12, 3)
    xa = x.clone().requires_grad_(True)
    y = net(xa)
    y.backward(g)
    y_rec, rec = net.record(x)
    gx, grads = net.backprop(rec, g, need_x=True, need_w=True)
    assert torch.allclose(y_rec, y.detach(), atol=1e-6) and torch.allclose(gx, xa.grad, atol=1e-5)
    for p, grad in zip(net.parameters(), grads):
        assert torch.allclose(grad, p.grad, rtol=1e-4, atol=1e-6)
    xa.grad = None
    (net(xa)[0] * g[0]).sum().backward()
    y1, rec1 = net.record(x, members=1)
    gx1, none = net.backprop(rec1, g[:1], need_x=True, need_w=False)
    assert y1.shape == (1, 12, 3) and torch.allclose(y1[0], y[0].detach(), atol=1e-6) and none is None
    assert torch.allclose(gx1 if shared else gx1[0], xa.grad if shared else xa.grad[0], atol=1e-5)
    with pytest.raises(ValueError, match="every member"):
        net.backprop(rec1, g[:1], need_x=False, need_w=True)


def test_no_code_is_loaded_from_a_cache_folder_others_can_write(tmp_path, monkeypatch, caplog):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    assert _fresh_load(monkeypatch, caplog, HGCR_CACHE_DIR=str(shared)) is None
    assert "not this user's alone" in caplog.text and not list(shared.glob("*.so"))


@pytest.mark.parametrize("kernel", [pytest.param(True, marks=needs_kernel), False])
def test_gradients_into_grad_and_released_passes(monkeypatch, kernel):
    """The update's memory reuse: weight gradients written into ``.grad`` equal the returned ones and
    keep their storage from step to step; a released pass cannot be back-propagated, and the next
    pass of its shape takes its buffer."""
    monkeypatch.setenv("HGCR_STACK_KERNEL", "auto" if kernel else "off")
    torch.manual_seed(3)
    net = EnsembleMLP(2, 7, 1, 16, depth=4)
    x, g = torch.randn(2, 10, 7), torch.randn(2, 10, 1)
    _, rec = net.record(x)
    _, grads = net.backprop(rec, g, need_x=False, need_w=True)
    _, into = net.backprop(rec, g, need_x=False, need_w=True, into_grad=True)
    storage = [p.grad.data_ptr() for p in net.parameters()]
    for p, a, b in zip(net.parameters(), grads, into):
        assert b is p.grad and torch.allclose(a, b)
    net.backprop(rec, 2 * g, need_x=False, need_w=True, into_grad=True)
    assert [p.grad.data_ptr() for p in net.parameters()] == storage
    assert torch.allclose(net.w_h.grad, 2 * grads[2], rtol=1e-5, atol=1e-7)
    acts = rec.acts
    net.release(rec)
    with pytest.raises(ValueError, match="released"):
        net.backprop(rec, g, need_x=False, need_w=True)
    _, again = net.record(x)
    if kernel:
        assert again.acts is acts  # the released buffer, refilled


@pytest.mark.parametrize("kernel", [pytest.param(True, marks=needs_kernel), False])
def test_a_leaky_stack_is_its_members_as_pytorch_layers_and_keeps_gradients_where_relu_has_none(monkeypatch, kernel):
    """The negative slope against PyTorch's own nn.LeakyReLU (`member` builds the layers): the same
    outputs and input gradients; at slope 0 it is the ReLU stack to the bit, and units that a ReLU
    stack has dead still pass gradient."""
    monkeypatch.setenv("HGCR_STACK_KERNEL", "auto" if kernel else "off")
    torch.manual_seed(5)
    x = torch.randn(2, 13, 9)
    leaky = EnsembleMLP(2, 9, 1, 16, depth=10, negative_slope=0.05)
    relu = EnsembleMLP(2, 9, 1, 16, depth=10)
    relu.load_state_dict(leaky.state_dict())
    with torch.no_grad():
        relu.b_h.fill_(-5.0)  # every hidden unit below zero: a dead ReLU stack
        leaky.b_h.fill_(-5.0)
    for i in range(2):
        layers = leaky.member(i)
        assert any(isinstance(m, torch.nn.LeakyReLU) and m.negative_slope == 0.05 for m in layers)
        xi = x[i].clone().requires_grad_(True)
        ref = layers(xi)
        ref.sum().backward()
        xa = x.clone().requires_grad_(True)
        got = leaky(xa)
        got[i].sum().backward()
        assert torch.allclose(got[i].detach(), ref.detach(), rtol=1e-4, atol=1e-5)
        assert torch.allclose(xa.grad[i], xi.grad, rtol=1e-4, atol=1e-6 * float(xi.grad.abs().max()))
    xr = x.clone().requires_grad_(True)
    relu(xr).sum().backward()
    assert float(xr.grad.abs().max()) == 0.0 and float(xa.grad.abs().max()) > 0.0
    plain = EnsembleMLP(2, 9, 1, 16, depth=10, negative_slope=0.0)
    plain.load_state_dict(relu.state_dict())
    assert torch.equal(plain(x), relu(x))
    with pytest.raises(ValueError, match="negative_slope must be in \\[0, 1\\)"):
        EnsembleMLP(1, 3, 1, 16, depth=2, negative_slope=1.5)


@pytest.mark.parametrize("kernel", [pytest.param(True, marks=needs_kernel), False])
@pytest.mark.parametrize("slope", [0.0, 0.05])
def test_a_normalised_stack_is_its_members_with_pytorch_layer_norm_and_cannot_die_whole(monkeypatch, kernel, slope):
    """Layer normalisation against PyTorch's own nn.LayerNorm (`member` builds the layers): the same
    outputs, input and weight gradients; with biases that leave every ReLU of the plain stack dead,
    the normalised stack still passes gradient (each row is centred before the activation)."""
    monkeypatch.setenv("HGCR_STACK_KERNEL", "auto" if kernel else "off")
    torch.manual_seed(6)
    x = torch.randn(2, 13, 9)
    net = EnsembleMLP(2, 9, 1, 16, depth=10, negative_slope=slope, layer_norm=True)
    with torch.no_grad():
        net.b_h.add_(torch.randn_like(net.b_h))
    xa = x.clone().requires_grad_(True)
    got = net(xa)
    got.sum().backward()
    for i in range(2):
        layers = net.member(i)
        assert sum(isinstance(m, torch.nn.LayerNorm) for m in layers) == 11  # the input layer's and 10 hidden
        xi = x[i].clone().requires_grad_(True)
        ref = layers(xi)
        ref.sum().backward()
        assert torch.allclose(got[i].detach(), ref.detach(), rtol=1e-4, atol=1e-5)
        assert torch.allclose(xa.grad[i], xi.grad, rtol=1e-3, atol=1e-5 * float(xi.grad.abs().max()))
        linears = [m for m in layers if isinstance(m, torch.nn.Linear)]
        assert len(linears) == len(net.weights)
        for j, (gw, lin) in enumerate(zip((net.w_in.grad, *net.w_h.grad.unbind(0), net.w_out.grad), linears)):
            gw = gw[i]
            assert torch.allclose(gw, lin.weight.grad.T, rtol=1e-3, atol=1e-5 * float(lin.weight.grad.abs().max())), j
    dead = EnsembleMLP(2, 9, 1, 16, depth=10, negative_slope=slope)
    normed = EnsembleMLP(2, 9, 1, 16, depth=10, negative_slope=slope, layer_norm=True)
    normed.load_state_dict(dead.state_dict())  # no parameters of its own: the plain stack's layout
    with torch.no_grad():
        dead.b_h.fill_(-5.0)
        normed.b_h.fill_(-5.0)
    xd, xn = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    dead(xd).sum().backward()
    normed(xn).sum().backward()
    if slope == 0.0:
        assert float(xd.grad.abs().max()) == 0.0
    assert float(xn.grad.abs().max()) > 1e3 * float(xd.grad.abs().max()) + 1e-6
