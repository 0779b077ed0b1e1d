"""The spring-mass cloth model of Section II.C (eqs. for s^{ij}, d^{ij}, F^i, a^i, v and x updates).

An n x n grid of particles numbered row by row (index = row * n + column, 0-based here; the paper
counts from 1), each of mass m, joined by structural and shear springs of stiffness k with natural
lengths taken from the rest shape, damped by c on the neighbours' relative velocity:

    s^{ij} = k (l^{ij} − l) (x^i − x^j) / l^{ij}         d^{ij} = −c (v^i − v^j)
    F^i = Σ_j (−s^{ij} + d^{ij}) + G + u^i + T^i        a^i = F^i / m
    v_{t+1} = v_t + Δt a_t                              x_{t+1} = x_t + Δt v_t + ½ Δt² a_t

(s^{ij} as written points from j to i, so it enters F^i with a minus sign: a stretched spring pulls i
towards j.) T^i is the table, which the paper's model lacks: without it gravity pulls a resting cloth
through z = 0 and the workspace constraint can only forbid that, not hold the cloth up. T^i is a smooth
support m g · softplus(−z/ε)/ln 2 that exactly cancels gravity at z = 0, grows like a stiff spring
below it and fades within a few ε above it, plus a contact damping on v_z with the same profile.

One implementation serves numpy (simulation) and CasADi SX (prediction inside the NMPC): every
expression below goes through a tiny backend (`NUMPY` or `CASADI`), so the two cannot disagree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

GRAVITY = 9.81


class _Numpy:
    """Array backend: (N, 3) float arrays."""

    @staticmethod
    def mtimes(a, b):
        return a @ b

    @staticmethod
    def sum2(x):
        return x.sum(axis=1, keepdims=True)

    @staticmethod
    def cols(x, k: int):
        return np.repeat(x, k, axis=1)

    sqrt = staticmethod(np.sqrt)
    exp = staticmethod(np.exp)
    log = staticmethod(np.log)
    fmin = staticmethod(np.minimum)

    @staticmethod
    def hcat(parts):
        return np.hstack(parts)


class _Casadi:
    """Symbolic backend: (N, 3) SX/MX matrices."""

    @staticmethod
    def mtimes(a, b):
        return ca.mtimes(a, b)

    sum2 = staticmethod(ca.sum2)

    @staticmethod
    def cols(x, k: int):
        return ca.repmat(x, 1, k)

    sqrt = staticmethod(ca.sqrt)
    exp = staticmethod(ca.exp)
    log = staticmethod(ca.log)
    fmin = staticmethod(ca.fmin)

    @staticmethod
    def hcat(parts):
        return ca.horzcat(*parts)


NUMPY, CASADI = _Numpy(), _Casadi()

LENGTH_EPS = 1e-6
"""Smooths ‖·‖ at 0 (l = sqrt(d·d + ε²)) so that pairs with target distance 0 stay differentiable."""


def lengths(ops: Any, d, eps: float = LENGTH_EPS):
    """Row-wise smoothed norms sqrt(d·d + ε²) of the (M, 3) difference vectors ``d``, as an (M, 1)
    column."""
    return ops.sqrt(ops.sum2(d * d) + eps ** 2)


def softplus(ops: Any, x):
    return ops.log(1.0 + ops.exp(ops.fmin(x, 50.0)))


def grid_springs(n: int) -> list[tuple[int, int]]:
    """Structural (row, column) and shear (both diagonals) springs of the n x n grid."""
    springs = []
    for r in range(n):
        for c in range(n):
            i = r * n + c
            if c + 1 < n:
                springs.append((i, i + 1))
            if r + 1 < n:
                springs.append((i, i + n))
            if r + 1 < n and c + 1 < n:
                springs.append((i, i + n + 1))
            if r + 1 < n and c >= 1:
                springs.append((i, i + n - 1))
    return springs


def flat_grid(n: int, side: float) -> np.ndarray:
    """Particle positions (n², 3) of the flat cloth centred on the origin, rows along +y."""
    xs = np.linspace(-side / 2, side / 2, n)
    gx, gy = np.meshgrid(xs, xs)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], axis=1)


@dataclass(frozen=True)
class ModelParams:
    """Physical constants of the model (SI). Defaults: docs/nmpc.md explains each."""

    n: int = 6
    mass: float = 0.1
    """Total cloth mass (kg): m = mass / n²."""
    k: float = 2.0
    c: float = 0.018
    dt: float = 0.012
    """Δt (s). This update is stable only while h k / 2 < c < 2 m / (h λ_max) per spring mode, and
    while the table's contact damping h · table_c / m stays well below 2 (docs/nmpc.md): at h = 0.012
    with k = 2, c = 0.018, table_c = 0.35 the spectral radius at rest is 1.0; h = 0.015 needs table_c 0.25."""
    spring_eps: float = 0.01
    """Smoothing ε (m) of the spring length sqrt(d·d + ε²): the direction (x^i − x^j)/l^{ij} of a
    spring crushed to zero length is undefined, and the fold targets crush some springs (mirror
    particles joined by a shear spring meet); without it Ipopt stalls there (docs/nmpc.md)."""
    table_z: float = 0.0
    """Height (m) at which the table holds a particle: where the cloth's nodes rest on it."""
    table_eps: float = 0.002
    table_c: float = 0.35
    gravity: float = GRAVITY

    @property
    def m(self) -> float:
        return self.mass / self.n ** 2


@dataclass
class SpringMass:
    """The model for one rest shape. ``rest`` (n², 3) gives the springs' natural lengths."""

    rest: np.ndarray
    params: ModelParams = field(default_factory=ModelParams)

    def __post_init__(self) -> None:
        self.rest = np.asarray(self.rest, np.float64)
        n = self.params.n
        if self.rest.shape != (n * n, 3):
            raise ValueError(f"rest shape must be ({n * n}, 3) for n = {n}, got {self.rest.shape}")
        self.springs = grid_springs(n)
        a = np.zeros((len(self.springs), n * n))
        for s, (i, j) in enumerate(self.springs):
            a[s, i], a[s, j] = 1.0, -1.0
        self.incidence = a
        """A (M, N): row s is e_i − e_j of spring s, so A X gives x^i − x^j for every spring."""
        self.natural = lengths(NUMPY, a @ self.rest, self.params.spring_eps)
        self.neighbours = [sorted({j for s in self.springs if i in s for j in s if j != i})
                           for i in range(n * n)]
        """N_i: particles joined to i by a spring."""

    @cached_property
    def _casadi_incidence(self) -> ca.DM:
        return ca.sparsify(ca.DM(self.incidence))

    def forces(self, ops: Any, x, v, u):
        """F (N, 3): springs, damping, gravity, table and the external forces u."""
        p = self.params
        a = self._casadi_incidence if ops is CASADI else self.incidence
        d = ops.mtimes(a, x)
        l_t = lengths(ops, d, p.spring_eps)
        s = ops.cols(p.k * (l_t - self.natural) / l_t, 3) * d          # s^{ij} per spring
        damp = -p.c * ops.mtimes(a, v)                                    # d^{ij} per spring
        f = ops.mtimes(a.T, -s + damp)                                   # Σ_j over N_i, signed
        z, vz = x[:, 2:3], v[:, 2:3]
        profile = softplus(ops, (p.table_z - z) / p.table_eps)
        support = p.m * p.gravity * profile / math.log(2.0) - p.table_c * profile * vz
        zeros = 0.0 * z
        return f + ops.hcat([zeros, zeros, support - p.m * p.gravity]) + u

    def step(self, ops: Any, x, v, u):
        """(x_{t+1}, v_{t+1}) of the paper's update from (x_t, v_t) under external forces u."""
        dt = self.params.dt
        acc = self.forces(ops, x, v, u) / self.params.m
        return x + dt * v + 0.5 * dt * dt * acc, v + dt * acc

    def simulate(self, x: np.ndarray, v: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Roll the numpy model through forces ``us`` (H, N, 3); returns positions and velocities
        (H + 1, N, 3), the first being the start."""
        xs, vs = [np.asarray(x, np.float64)], [np.asarray(v, np.float64)]
        for u in np.asarray(us, np.float64):
            nx, nv = self.step(NUMPY, xs[-1], vs[-1], u)
            xs.append(nx)
            vs.append(nv)
        return np.stack(xs), np.stack(vs)

    @cached_property
    def casadi_step(self) -> ca.Function:
        """f(x, v, u) -> (x', v') as a CasADi Function on (N, 3) matrices."""
        n2 = self.params.n ** 2
        x, v, u = (ca.SX.sym(name, n2, 3) for name in "xvu")
        nx, nv = self.step(CASADI, x, v, u)
        return ca.Function("spring_mass_step", [x, v, u], [nx, nv], ["x", "v", "u"], ["x_next", "v_next"])
