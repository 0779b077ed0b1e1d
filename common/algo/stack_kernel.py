"""The ReLU stack as one compiled call (``stack_kernel.c``), built on first use, with a fallback.

A 16-unit layer is less arithmetic than one PyTorch op's dispatch, so the learner's update was
bound by op count, not by work (docs/benchmarks.md, "Learner update"). The C loop does a stack's
forward or backward for every member in one call: the source is compiled with the machine's C
compiler (``$CC``, else ``cc``) into a cache folder keyed by the source, the flags and the CPU, and
loaded with ctypes. On an x86-64-v3 CPU it is built for x86-64-v3, not for the CPU itself, so that an
AVX-512 machine computes the AVX2 machines' bits (`common.numerics`). A machine without a compiler (the project's image has none) loads a library
built ahead of time for x86-64-v3 (:func:`prebuild`, ``python -m common.algo.stack_kernel FOLDER``)
from ``$HGCR_STACK_KERNEL_DIR``. Where neither works or
``HGCR_STACK_KERNEL=off``, :func:`load` returns None once with a log line and the PyTorch ops are
used instead (same results to float32 rounding; a test checks both).
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

from common import numerics

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("stack_kernel.c")
PORTABLE_FLAGS = ("-O3", "-std=gnu11", "-shared", "-fPIC")  # compilers without -march=native
PINNED_FLAGS = (*PORTABLE_FLAGS, f"-march={numerics.LEVEL}", "-mtune=generic")
"""An x86-64-v3 CPU's build, the prebuilt library's too: the same code, so the same bits, on every such CPU."""
NATIVE_FLAGS = ("-O3", "-march=native", "-std=gnu11", "-shared", "-fPIC")
"""Other CPUs' build (ARM, older x86): the machine's own results."""
# Built for v2 or the baseline the kernel's 16-float vectors are emulated and about 20× slower than v3
# (5.7 ms against 0.27 ms for a 50-layer critic pair's pass on a batch of 64, AMD EPYC, where
# -march=native took 0.32 ms): there PyTorch's ops are the faster fallback.
PREBUILT_LEVEL = numerics.LEVEL

_lib: ctypes.CDLL | None = None
_tried = False
_target: str | None = None


def target() -> str:
    """What the kernel was built for (x86-64-v3, native, portable), or ``off`` (PyTorch ops); before
    the process has loaded it, what it will build for (nothing is compiled to answer)."""
    if not enabled():
        return "off"
    if _tried:
        return _target if _lib is not None and _target else "off"
    return numerics.LEVEL if numerics.pinned() else "native"


def enabled() -> bool:
    """False when ``HGCR_STACK_KERNEL`` is off / 0 / false (the PyTorch path everywhere)."""
    return os.environ.get("HGCR_STACK_KERNEL", "auto").strip().lower() not in ("off", "0", "false", "no")


def cache_dir() -> Path:
    """``$HGCR_CACHE_DIR``, else ``$XDG_CACHE_HOME/hgcr``, else ``~/.cache/hgcr``."""
    if os.environ.get("HGCR_CACHE_DIR"):
        return Path(os.environ["HGCR_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "hgcr"


def _cpu_identity() -> str:
    """What -march=native depends on: a library built for one CPU may not run on another."""
    ident = platform.machine() + platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features", "model name")):
                ident += line
    except OSError:
        pass
    return ident


def _source_key() -> str:
    return hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:16]


def _prebuilt_name() -> str:
    return f"stack_kernel-{_source_key()}-{PREBUILT_LEVEL}.so"


def prebuild(folder: Path, cc: str | None = None) -> Path:
    """Build the kernel for :data:`PREBUILT_LEVEL` into ``folder`` (an image's build stage), so that
    a machine without a compiler but with that CPU level loads it."""
    if platform.machine() not in ("x86_64", "AMD64"):
        raise RuntimeError(f"a prebuilt kernel targets {PREBUILT_LEVEL}; this is {platform.machine()}")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / _prebuilt_name()
    _build(cc or os.environ.get("CC", "cc"), PINNED_FLAGS, path)
    return path


def _prebuilt() -> Path:
    """The prebuilt library in ``$HGCR_STACK_KERNEL_DIR``, for this source, if this CPU runs it."""
    folder = os.environ.get("HGCR_STACK_KERNEL_DIR")
    if not folder:
        raise RuntimeError("no prebuilt kernel either (HGCR_STACK_KERNEL_DIR is not set)")
    missing = numerics.LEVEL_NEEDS - numerics.cpu_flags()
    if platform.machine() not in ("x86_64", "AMD64") or missing:
        raise RuntimeError(f"the prebuilt kernel needs an {PREBUILT_LEVEL} CPU (missing: "
                           f"{', '.join(sorted(missing)) or platform.machine()})")
    path = Path(folder) / _prebuilt_name()
    if not path.exists():
        raise RuntimeError(f"no prebuilt kernel for this source in {folder} (expected {path.name})")
    return path


def _bind(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    i, p = ctypes.c_int, ctypes.c_void_p
    lib.stack_forward.argtypes = [i] * 7 + [ctypes.c_long] + [p] * 10 + [ctypes.c_float, i, p]
    lib.stack_forward.restype = None
    lib.stack_backward.argtypes = [i] * 7 + [ctypes.c_long] + [p] * 6 + [i, i] + [p] * 8 + [ctypes.c_float, i, p]
    lib.stack_backward.restype = None
    return lib


def _kernel_dir() -> Path:
    """The cache folder, else this user's folder in the temporary directory; either must belong to
    this user and be writable by no one else, since code is loaded from it."""
    for folder in (cache_dir(), Path(tempfile.gettempdir()) / f"hgcr-cache-{os.getuid()}"):
        try:
            folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError:
            continue
        st = folder.stat()
        if st.st_uid != os.getuid() or st.st_mode & 0o022:
            raise RuntimeError(f"{folder} is not this user's alone (owner uid {st.st_uid}, mode "
                               f"{oct(st.st_mode & 0o777)}): no code is loaded from it")
        if os.access(folder, os.W_OK):
            return folder
    raise RuntimeError(f"no writable cache folder ({cache_dir()} or the temporary directory)")


def _build(cc: str, flags: tuple[str, ...], out: Path) -> None:
    """Compile into a temporary file beside ``out`` and rename it: processes building at the same
    time never load a half-written library."""
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        subprocess.run([cc, *flags, "-o", tmp, str(SOURCE)], check=True, capture_output=True, text=True,
                       timeout=120)
        os.chmod(tmp, 0o755)  # mkstemp's 0600 would keep an image's other users from loading it
        os.replace(tmp, out)
    finally:
        Path(tmp).unlink(missing_ok=True)


def _compile() -> ctypes.CDLL:
    global _target
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        try:
            path = _prebuilt()
        except RuntimeError as e:
            raise RuntimeError(f"no C compiler `{cc}` on PATH (set CC, or install gcc), and {e}") from None
        log.info("stack kernel: prebuilt %s (no compiler here)", path.name)
        _target = PREBUILT_LEVEL
        return _bind(path)
    source = SOURCE.read_bytes()
    folder = _kernel_dir()
    errors = []
    for flags in ((PINNED_FLAGS,) if numerics.pinned() else ()) + (NATIVE_FLAGS, PORTABLE_FLAGS):
        key = hashlib.sha256(source + " ".join((cc, *flags)).encode() + _cpu_identity().encode()).hexdigest()[:16]
        path = folder / f"stack_kernel-{key}.so"
        if not path.exists():
            try:
                _build(cc, flags, path)
            except subprocess.CalledProcessError as e:
                errors.append(f"{' '.join(flags)}: {e.stderr.strip()[-300:]}")
                continue
        _target = numerics.LEVEL if flags is PINNED_FLAGS else "native" if flags is NATIVE_FLAGS else "portable"
        if numerics.pinned() and flags is not PINNED_FLAGS:
            log.warning("stack kernel built for this CPU, not %s (%s): results are this machine's own",
                        numerics.LEVEL, errors[0] if errors else "")
        return _bind(path)
    raise RuntimeError("the C compiler failed: " + " | ".join(errors))


def load() -> ctypes.CDLL | None:
    """The compiled kernel, or None (logged once) where it cannot be built or is switched off."""
    global _lib, _tried
    if not _tried:
        _tried = True
        if not enabled():
            log.info("stack kernel off (HGCR_STACK_KERNEL): PyTorch ops for the networks")
        else:
            try:
                _lib = _compile()
            except (OSError, RuntimeError, subprocess.SubprocessError) as e:
                log.warning("stack kernel unavailable, using PyTorch ops (slower updates): %s", e)
    return _lib if enabled() else None


def usable(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether the kernel takes this input and stack: float32 on the CPU, 16-unit layers (the paper's;
    at 32 and 64 units PyTorch's products are faster: 347 against 315 and 231 against 140 updates/s
    for 10 hidden layers, `hgcr bench learner --depth 10 --width W`)."""
    return (x.dtype == weight.dtype == torch.float32 and x.device.type == weight.device.type == "cpu"
            and weight.shape[-1] == 16)


def _check(**tensors: tuple[torch.Tensor, tuple[int, ...]]) -> None:
    """ValueError naming the first tensor that is not float32, contiguous, on the CPU and of its shape:
    the C kernel reads raw pointers, so a mistake would read or write past a buffer instead of raising."""
    for name, (t, shape) in tensors.items():
        if t.dtype is not torch.float32 or t.shape != shape or not t.is_contiguous() or t.is_cuda:
            raise ValueError(f"stack kernel: `{name}` is {t.dtype} {tuple(t.shape)} on {t.device.type}"
                             f"{'' if t.is_contiguous() else ', not contiguous'}; expected float32 {shape} on "
                             "the CPU, contiguous")


def _check_stack(x: torch.Tensor, w_in: torch.Tensor, w_h: torch.Tensor, w_out: torch.Tensor,
                 e: int) -> tuple[int, int, int, int, int]:
    """(depth, stored, width, n_in, n_out) of a stack whose weights and input agree, else ValueError.
    (Shapes only: dtypes and layout of the weights are `usable`'s and the stack module's.)"""
    if w_h.dim() != 4 or w_in.dim() != 3 or w_out.dim() != 3:
        raise ValueError(f"stack kernel: weights of ranks {w_in.dim()}, {w_h.dim()}, {w_out.dim()}; expected 3, 4, 3")
    depth, stored, width = w_h.shape[0], w_h.shape[1], w_h.shape[-1]
    n_in, n_out = w_in.shape[1], w_out.shape[2]
    if not 0 < e <= stored:
        raise ValueError(f"stack kernel: {e} members asked of a stack of {stored}")
    if x.dim() not in (2, 3) or x.shape[-1] != n_in or (x.dim() == 3 and x.shape[0] < e):
        raise ValueError(f"stack kernel: input {tuple(x.shape)} for {e} members of {n_in} inputs")
    if w_in.shape[0] != stored or w_in.shape[2] != width or w_out.shape[:2] != (stored, width):
        raise ValueError(f"stack kernel: weights {tuple(w_in.shape)}, {tuple(w_h.shape)}, {tuple(w_out.shape)} "
                         "are not of one stack")
    return depth, stored, width, n_in, n_out


def forward(lib: ctypes.CDLL, x: torch.Tensor, w_in: torch.Tensor, b_in: torch.Tensor, w_h: torch.Tensor,
            b_h: torch.Tensor, w_out: torch.Tensor, b_out: torch.Tensor, keep_acts: bool,
            members: int | None = None, acts_buffer: torch.Tensor | None = None,
            slope: float = 0.0, norm: bool = False) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """(y, acts, norm_rec) of the stack (fused storage, contiguous) for x (E, B, n_in), or (B, n_in) read
    by every member; acts (L + 1, E, B, W) is what backward needs, None unless ``keep_acts`` (written
    into ``acts_buffer`` when it has that shape). With ``members`` only the first that many members
    are computed. ``slope``: the hidden layers' negative slope (0: ReLU); ``norm``: layer normalisation
    before each activation, whose record norm_rec (L + 1, E, B, W + 1: each row's normalised values and
    1 / sqrt(var + eps)), backward needs too (None without ``norm`` or ``keep_acts``)."""
    e = w_h.shape[1] if members is None else members
    x = x.detach().contiguous()
    depth, stored, width, n_in, n_out = _check_stack(x, w_in, w_h, w_out, e)
    b = x.shape[-2]
    _check(x=(x, x.shape))  # (the weights are the stack's own parameters, of its shapes by construction)
    shape = (depth + 1, e, b, width)
    acts = None
    if keep_acts:
        acts = acts_buffer if acts_buffer is not None and acts_buffer.shape == shape else torch.empty(shape)
    y = torch.empty(e, b, n_out)
    scratch = None if keep_acts else torch.empty(2 * b * width)
    norm_rec = torch.empty(depth + 1, e, b, width + 1) if norm and keep_acts else None
    lib.stack_forward(e, stored, b, n_in, width, depth, n_out, b * n_in if x.dim() == 3 else 0, x.data_ptr(),
                      w_in.data_ptr(), b_in.data_ptr(), w_h.data_ptr(), b_h.data_ptr(), w_out.data_ptr(),
                      b_out.data_ptr(), 0 if acts is None else acts.data_ptr(), y.data_ptr(),
                      0 if scratch is None else scratch.data_ptr(), slope, int(norm),
                      0 if norm_rec is None else norm_rec.data_ptr())
    return y, acts, norm_rec


def backward(lib: ctypes.CDLL, g: torch.Tensor, x: torch.Tensor, w_in: torch.Tensor, w_h: torch.Tensor,
             w_out: torch.Tensor, acts: torch.Tensor, need_x: bool, need_w: bool,
             grads_out: tuple[torch.Tensor, ...] | None = None, slope: float = 0.0,
             norm_rec: torch.Tensor | None = None) -> tuple[torch.Tensor | None, ...]:
    """(gx, gw_in, gb_in, gw_h, gb_h, gw_out, gb_out) for the output gradient g (E, B, n_out) of
    :func:`forward`'s x and acts, E the members it computed; entries not asked for are None (gx
    summed over members when they shared x). The weight gradients go into ``grads_out`` when given
    (float32, contiguous, of the right shapes; the caller checks); ``slope`` as the forward's, and
    ``norm_rec`` the forward's when it normalised (None: it did not)."""
    e = acts.shape[1]
    depth, stored, width, n_in, n_out = _check_stack(x, w_in, w_h, w_out, e)
    b = x.shape[-2]
    g = g.contiguous()
    _check(x=(x, x.shape), acts=(acts, (depth + 1, e, b, width)), g=(g, (e, b, n_out)))
    if norm_rec is not None:
        _check(norm_rec=(norm_rec, (depth + 1, e, b, width + 1)))
    gx = torch.empty(e, b, n_in) if need_x else None
    if need_w and grads_out is not None:
        grads = tuple(grads_out)
    elif need_w:
        grads = (torch.empty(e, n_in, width), torch.empty(e, 1, width), torch.empty(depth, e, width, width),
                 torch.empty(depth, e, 1, width), torch.empty(e, width, n_out), torch.empty(e, 1, n_out))
    else:
        grads = (None,) * 6  # type: ignore[assignment]  # entries not asked for are None (docstring)
    if need_w and grads_out is not None:
        _check(**{f"grads_out[{i}]": (t, shape) for i, (t, shape) in enumerate(zip(grads, (
            (e, n_in, width), (e, 1, width), (depth, e, width, width), (depth, e, 1, width), (e, width, n_out),
            (e, 1, n_out))))})
    scratch = torch.empty(2 * b * width)
    ptrs = [0 if t is None else t.data_ptr() for t in (gx, *grads)]
    lib.stack_backward(e, stored, b, n_in, width, depth, n_out, b * n_in if x.dim() == 3 else 0, x.data_ptr(),
                       w_in.data_ptr(), w_h.data_ptr(), w_out.data_ptr(), acts.data_ptr(), g.data_ptr(),
                       int(need_x), int(need_w), *ptrs, scratch.data_ptr(), slope, int(norm_rec is not None),
                       0 if norm_rec is None else norm_rec.data_ptr())
    if gx is not None and x.dim() == 2:
        gx = gx.sum(dim=0)
    return (gx, *grads)


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 2:
        sys.exit("usage: python -m common.algo.stack_kernel FOLDER   (prebuild the kernel for a machine without a compiler)")
    print(prebuild(Path(sys.argv[1])))
