"""The same float results on every x86-64 CPU generation: the networks' arithmetic pinned to AVX2.

Training is chaotic: a last-bit difference in one update changes every test after it. Two things pick
their float code by the CPU that runs them: the stack kernel (compiled with ``-march=native``, 16-float
vectors that AVX-512 keeps whole and AVX2 splits, with other fused multiply-adds) and PyTorch's
vectorised ops (ATen dispatches AVX-512 or AVX2 kernels). On an AVX-512 AMD EPYC the axis fold's
`hgcr train` cell gave −13.71 at its test after 5 rounds where the same commit gave 23.68 on an AVX2
one; with both pinned it gives the AVX2 machine's tests to the digit
(docs/results/paper-114fc5c/reproduced/axis-fold-simple-nmpc100-a1-s0-avx512.json). So on an x86-64 CPU
that runs x86-64-v3 (AVX2, FMA), the kernel is built for x86-64-v3 (as the prebuilt library of the
image is) and ATen is held at AVX2 unless ``ATEN_CPU_CAPABILITY`` says otherwise; ``HGCR_NUMERICS=native``
trades that for the CPU's own fastest code. Elsewhere (ARM, older x86) nothing is pinned and results
are that machine's own.
"""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

LEVEL = "x86-64-v3"
"""The x86-64 level the networks' arithmetic is pinned to."""
LEVEL_NEEDS = frozenset({"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave", "cx16",
                         "lahf_lm", "popcnt", "sse4_1", "sse4_2", "ssse3"})
"""The CPU flags x86-64-v3 needs, as /proc/cpuinfo names them."""
ATEN = "avx2"
"""ATen's CPU capability on such a CPU (``ATEN_CPU_CAPABILITY``; read once, at PyTorch's first vectorised op)."""


@functools.cache
def cpu_flags() -> frozenset[str]:
    """This CPU's flags (/proc/cpuinfo, read once; empty where it cannot be read)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def runs_level() -> bool:
    """Whether this CPU runs the pinned level (an x86-64 CPU with every x86-64-v3 flag)."""
    return platform.machine() in ("x86_64", "AMD64") and LEVEL_NEEDS <= cpu_flags()


def pinned() -> bool:
    """Whether this process pins its numerics: a CPU that runs the level, and ``HGCR_NUMERICS`` not
    ``native`` (this CPU's fastest code instead: on an AVX-512 CPU the learner's update is faster,
    docs/benchmarks.md, "Numerics", and its results are that machine's own)."""
    chosen = os.environ.get("HGCR_NUMERICS", "pinned").strip().lower()
    if chosen not in ("pinned", "native"):
        raise ValueError(f"HGCR_NUMERICS={chosen!r}: expected pinned (the default) or native")
    return chosen == "pinned" and runs_level()


def pin_aten() -> None:
    """Hold ATen at AVX2 on a pinned CPU, unless the user chose (``ATEN_CPU_CAPABILITY`` set). Must run
    before PyTorch's first vectorised op: `common` calls it when it is imported."""
    if "ATEN_CPU_CAPABILITY" not in os.environ and pinned():
        os.environ["ATEN_CPU_CAPABILITY"] = ATEN


def problem() -> str | None:
    """Why this process's ATen does not run the pinned capability though it should (PyTorch ran a
    vectorised op before `common` was imported), or None."""
    import torch

    chosen = torch.backends.cpu.get_cpu_capability()
    if os.environ.get("ATEN_CPU_CAPABILITY") == ATEN and chosen != ATEN.upper():
        return (f"PyTorch runs its {chosen} kernels, not {ATEN.upper()}: it chose before `common` was imported, "
                "so results differ in the last bits from other machines' (import common first, or set "
                f"ATEN_CPU_CAPABILITY={ATEN} in the environment)")
    return None


def describe() -> str:
    """The numerics this process runs, for a result's provenance: the kernel's target and ATen's
    capability (nothing is compiled to answer: a process that has not loaded the kernel, such as
    `hgcr up`'s supervisor, reports what it would build)."""
    import torch

    from common.algo import stack_kernel

    return f"stack kernel {stack_kernel.target()}, ATen {torch.backends.cpu.get_cpu_capability()}"
