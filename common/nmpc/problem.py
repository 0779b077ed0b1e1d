"""The NMPC problem of Section III.B (eq. nmpc_optimization_problem), solved with Ipopt via CasADi.

    minimise_U   J = Σ_{k=t+1}^{t+H_p} Σ_{(i,j)∈P} w_ij (l^{ij}_{k|t} − l^{ij}_ref)²  (+ ρ Σ ‖u/u_max‖²)
    subject to   X_{k+1|t} = f(X_{k|t}, U_k),  X_{t|t} = X_t,  |u^i_{k,·}| ≤ 10 N,  x^i_{k|t} ∈ X_workspace

For flattening the default target (`NMPCConfig.flatten_target = "square"`) replaces the pair sum by
Σ_i ‖x^i_{k|t} − (c + R(θ) q_i)‖², the particles' distances to a flat square whose pose (θ, c) is
solved for too: zero exactly where all pair distances are the flat ones, with a sparse Hessian
(docs/nmpc.md measures it against the 630-pair "shape" target).

Production formulation (`NMPC`): built once as an SX `nlpsol` with X_t, V_t as parameters; multiple
shooting (states are variables, the dynamics are equality constraints) so that Ipopt sees a sparse,
banded problem with exact sparse derivatives; forces scaled to ũ = u/u_max ∈ [−1, 1]; the cost scaled
by 1/l_s²; the initial guess is the model's own rollout (of zero forces, or with ``warm_start`` of the
previous solution shifted by one step), so it satisfies the dynamics. The small force
penalty ρ is not in the paper: distance costs leave whole families of forces (moving the cloth
rigidly, pushing particles that no pair involves) equally good, and Ipopt then wanders; ρ picks the
least-effort one and makes the force-to-action mapping's "largest force" meaningful.

`naive_solve` is the same problem written the straightforward way (a fresh `casadi.Opti` on MX, single
shooting, cold start) for `hgcr bench nmpc`.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal, cast, get_args

import casadi as ca
import numpy as np

from common.nmpc.model import CASADI, NUMPY, SpringMass, flat_grid, lengths

log = logging.getLogger(__name__)

SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


FlattenTarget = Literal["diagonals", "shape", "square"]
"""The cost P of flattening (`NMPCConfig.flatten_target`)."""
FLATTEN_TARGETS: tuple[str, ...] = get_args(FlattenTarget)


def as_flatten_target(name: str) -> FlattenTarget:
    """``name`` as a `FlattenTarget`; ValueError naming the choices otherwise."""
    if name not in FLATTEN_TARGETS:
        raise ValueError(f"{name!r} is not one of {', '.join(FLATTEN_TARGETS)}")
    return cast(FlattenTarget, name)


@dataclass(frozen=True)
class NMPCConfig:
    """Controller settings; docs/nmpc.md has the measurements behind the defaults."""

    horizon: int = 3
    """H_p: predicted model steps."""
    u_max: float = 10.0
    """Force bound per axis (N), the paper's ±10 N."""
    force_weight: float = 3e-3
    """ρ on Σ ‖u/u_max‖² (see the module docstring)."""
    z_floor: float = -0.01
    """Lowest particle height the workspace allows (m): a little below the table, whose support
    is a stiff force rather than a wall."""
    max_iter: int = 150
    tol: float = 1e-4
    acceptable_tol: float = 1e-3
    warm_start: bool = False
    """Start Ipopt from the previous solution shifted by one step. Off by default: in the closed
    loop PyBullet moves the cloth far from the prediction between solves, and from the same start
    state the shifted guess led Ipopt to a worse local optimum (flattening: cost 0.050 after 68
    iterations vs 0.0058 cold, tests/test_nmpc.py)."""
    weight_power: float = 0.0
    """w_ij of the fold pairs (`task_pairs`); 0 weighs every pair 1."""
    place_step: int = 1
    """Which predicted state gives p_p = x*^{i_max}_{t+place_step}: 1 is the paper's X*_{t+1}."""
    flatten_target: FlattenTarget = "square"
    """P for flattening: "shape", every pair of particles at its flat distance, or "diagonals", the
    paper's two corner pairs at √2 l_s, which say nothing of a crumpled middle, or "square", every
    particle at its place on a flat square whose pose the solve chooses (docs/nmpc.md)."""
    square_weight: float = 6.0
    """Weight of the "square" target's Σ_i ‖x_i − (c + R(θ) q_i)‖² / l_s² against ρ's force penalty
    (2, 6, 18 and 60 measured over NMPC episodes, docs/nmpc.md)."""


@dataclass(frozen=True)
class Pairs:
    """P of the cost: particle pairs, their target distances l_ref (m) and weights w_ij."""

    index: np.ndarray
    """(|P|, 2) 0-based particle indices."""
    l_ref: np.ndarray
    weight: np.ndarray



def task_pairs(task: str, n: int, side: float, weight_power: float = 0.0,
               flatten_target: str = "diagonals") -> Pairs:
    """The paper's targets (eqs. l_folding_diagonal, l_folding_central_axis, l_flattening).

    Particles are row-major (row r along +y, column c along +x), so particle 0 is corner p1 (−,−),
    n−1 is p2, n²−1 is p3 and n(n−1) is p4, as in the cloth env. Diagonal fold: p1 onto p3, so the
    pairs are mirror images across the diagonal through p2 and p4, (r, c) ↔ (n−1−c, n−1−r), to 0.
    Axis fold: p1 onto p2 and p4 onto p3, pairs mirrored across x = centre, (r, c) ↔ (r, n−1−c), to 0.
    Flattening: the two diagonals' end pairs (p1, p3) and (p2, p4) to √2 l_s, or with
    ``flatten_target="shape"`` all n²(n²−1)/2 pairs to their distances on the flat cloth.
    Fold weights: w_ij = (flat distance of the pair / the largest one)^weight_power, so that with a
    positive power the far pairs, the corners that e_t measures, count most.
    """
    pairs: set[tuple[int, int]] = set()
    if task == "diagonal-fold":
        mirror = lambda r, c: (n - 1 - c, n - 1 - r)  # noqa: E731
    elif task == "axis-fold":
        mirror = lambda r, c: (r, n - 1 - c)  # noqa: E731
    elif task == "flatten":
        if flatten_target == "diagonals":
            idx = np.array([(0, n * n - 1), (n - 1, n * (n - 1))])
            return Pairs(idx, np.full(2, math.sqrt(2) * side), np.ones(2))
        if flatten_target == "square":  # no pairs: the cost is `_square_cost`
            return Pairs(np.zeros((0, 2), int), np.zeros(0), np.zeros(0))
        if flatten_target != "shape":
            raise ValueError(f"unknown flatten target {flatten_target!r} (one of {', '.join(FLATTEN_TARGETS)})")
        idx = np.array(list(itertools.combinations(range(n * n), 2)))
        flat = np.array([(i % n, i // n) for i in range(n * n)], np.float64) * side / (n - 1)
        return Pairs(idx, np.linalg.norm(flat[idx[:, 0]] - flat[idx[:, 1]], axis=1), np.ones(len(idx)))
    else:
        raise ValueError(f"unknown task {task!r}")
    for r in range(n):
        for c in range(n):
            mr, mc = mirror(r, c)
            i, j = r * n + c, mr * n + mc
            if i != j:
                pairs.add((min(i, j), max(i, j)))
    idx = np.array(sorted(pairs))
    flat = np.array([(i % n, i // n) for i in range(n * n)], np.float64)
    span = np.linalg.norm(flat[idx[:, 0]] - flat[idx[:, 1]], axis=1)
    return Pairs(idx, np.zeros(len(idx)), (span / span.max()) ** weight_power)


@dataclass
class Solution:
    """One solve: U*_list, the predicted X*_{k|t} (H_p + 1 states, the first being X_t), Ipopt's
    status, iterations, wall time and cost."""

    u: np.ndarray
    x: np.ndarray
    status: str
    iterations: int
    seconds: float
    cost: float

    @property
    def success(self) -> bool:
        return self.status in SOLVED and bool(np.isfinite(self.u).all())


class SolveError(RuntimeError):
    """Ipopt did not solve the problem (infeasible, iteration limit, NaN); ``status`` says which."""

    def __init__(self, status: str, solution: Solution | None = None) -> None:
        super().__init__(f"Ipopt failed: {status}")
        self.status, self.solution = status, solution


def _cost(x, pairs: Pairs, side: float):
    """Σ_{(i,j)∈P} w_ij (l^{ij} − l_ref)² / l_s² for one (N, 3) state (numpy or CasADi)."""
    a = np.zeros((len(pairs.index), x.shape[0]))
    a[np.arange(len(a)), pairs.index[:, 0]] = 1.0
    a[np.arange(len(a)), pairs.index[:, 1]] = -1.0
    ops: Any
    if isinstance(x, np.ndarray):
        ops = NUMPY
        d = a @ x
    else:
        ops = CASADI
        d = ca.mtimes(ca.sparsify(ca.DM(a)), x)
    err = lengths(ops, d) - pairs.l_ref.reshape(-1, 1)
    w = pairs.weight.reshape(-1, 1)
    if ops is CASADI:
        return ca.sum1(ca.DM(w) * err * err) / side ** 2
    return float((w * err * err).sum() / side ** 2)


def _square_cost(x, pose, flat: np.ndarray, side: float):
    """Σ_i ‖x_i − (c + R(θ) q_i)‖² / l_s² for one (N, 3) state (numpy or CasADi), pose = (θ, c_x, c_y, c_z):
    zero only for the flat square (q_i its particles centred on the origin) at that pose. Unlike the
    630 pair distances of "shape", each particle couples only with the four pose variables, so the
    Hessian stays sparse."""
    if isinstance(x, np.ndarray):
        th, cx, cy, cz = (float(v) for v in pose)
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        d = x - np.column_stack([flat[:, :2] @ rot.T + [cx, cy], np.full(len(flat), cz)])
        return float((d * d).sum() / side ** 2)
    cos, sin = ca.cos(pose[0]), ca.sin(pose[0])
    q = ca.DM(flat)
    tx = pose[1] + cos * q[:, 0] - sin * q[:, 1]
    ty = pose[2] + sin * q[:, 0] + cos * q[:, 1]
    d = ca.horzcat(x[:, 0] - tx, x[:, 1] - ty, x[:, 2] - pose[3])
    return ca.sumsqr(d) / side ** 2


def square_pose(x: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """(θ, c_x, c_y, c_z) of the flat square best matching ``x`` (Kabsch in x, y; mean height):
    the initial guess of the "square" target's pose."""
    cx, cq = x[:, :2].mean(axis=0), flat[:, :2].mean(axis=0)
    m = (flat[:, :2] - cq).T @ (x[:, :2] - cx)
    theta = math.atan2(m[0, 1] - m[1, 0], m[0, 0] + m[1, 1])
    return np.array([theta, cx[0], cx[1], float(x[:, 2].mean())])


def stage_cost(x: np.ndarray, pairs: Pairs, side: float) -> float:
    """L(X) of the paper for a numpy state (scaled by 1/l_s² as in the solver)."""
    return _cost(np.asarray(x, np.float64), pairs, side)


def _ipopt_options(cfg: NMPCConfig) -> dict[str, Any]:
    return {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
            "ipopt.max_iter": cfg.max_iter, "ipopt.tol": cfg.tol,
            "ipopt.acceptable_tol": cfg.acceptable_tol, "ipopt.acceptable_iter": 5}


@dataclass
class NMPC:
    """The production controller for one task on one model; build once, solve many times."""

    model: SpringMass
    task: str
    workspace: tuple[np.ndarray, np.ndarray]
    """(low, high) corners of X_workspace (m); z's low bound is `NMPCConfig.z_floor`."""
    config: NMPCConfig = field(default_factory=NMPCConfig)
    side: float = 0.24

    def __post_init__(self) -> None:
        cfg, n2 = self.config, self.model.params.n ** 2
        self.pairs = task_pairs(self.task, self.model.params.n, self.side, cfg.weight_power, cfg.flatten_target)
        h = cfg.horizon
        x0, v0 = ca.SX.sym("x0", n2, 3), ca.SX.sym("v0", n2, 3)
        rho = ca.SX.sym("rho", n2, 1)
        us = [ca.SX.sym(f"u{k}", n2, 3) for k in range(h)]
        xs = [ca.SX.sym(f"x{k + 1}", n2, 3) for k in range(h)]
        vs = [ca.SX.sym(f"v{k + 1}", n2, 3) for k in range(h)]
        self._square = self.task == "flatten" and cfg.flatten_target == "square"
        self._flat = flat_grid(self.model.params.n, self.side)
        pose = ca.SX.sym("pose", 4 if self._square else 0)
        g, cost = [], 0
        x, v = x0, v0
        for k in range(h):
            nx, nv = self.model.casadi_step(x, v, cfg.u_max * us[k])
            g += [ca.vec(xs[k] - nx), ca.vec(vs[k] - nv)]
            target = (cfg.square_weight * _square_cost(xs[k], pose, self._flat, self.side) if self._square
                      else _cost(xs[k], self.pairs, self.side))
            cost += target + ca.sum1(rho * ca.sum2(us[k] * us[k]))
            x, v = xs[k], vs[k]
        w = ca.vertcat(*[ca.vertcat(ca.vec(us[k]), ca.vec(xs[k]), ca.vec(vs[k])) for k in range(h)], pose)
        nlp: dict[str, Any] = {"x": w, "p": ca.vertcat(ca.vec(x0), ca.vec(v0), rho), "f": cost, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, _ipopt_options(cfg))
        lo, hi = (np.asarray(b, np.float64) for b in self.workspace)
        x_lo = np.repeat([[lo[0], lo[1], cfg.z_floor]], n2, axis=0)
        x_hi = np.repeat([[hi[0], hi[1], hi[2]]], n2, axis=0)
        big = np.full((n2, 3), np.inf)
        step_lo = np.concatenate([np.full(3 * n2, -1.0), x_lo.ravel("F"), -big.ravel("F")])
        step_hi = np.concatenate([np.full(3 * n2, 1.0), x_hi.ravel("F"), big.ravel("F")])
        free = np.full(pose.numel(), np.inf)
        self._lbw = np.concatenate([np.tile(step_lo, h), -free])
        self._ubw = np.concatenate([np.tile(step_hi, h), free])
        self._n2, self._h = n2, h
        self._prev_u: np.ndarray | None = None

    def target_cost(self, x: np.ndarray) -> float:
        """L(X) of the controller's target for a numpy state (scaled as in the solver; the "square"
        target at its best-fitting pose, which `square_pose` gives exactly)."""
        x = np.asarray(x, np.float64)
        if self._square:
            return self.config.square_weight * _square_cost(x, square_pose(x, self._flat), self._flat, self.side)
        return _cost(x, self.pairs, self.side)

    def reset(self) -> None:
        """Forget the warm start (a new episode)."""
        self._prev_u = None

    def _initial_guess(self, x_t: np.ndarray, v_t: np.ndarray) -> np.ndarray:
        """Shifted previous forces (or zeros), with the states they give from X_t under the model,
        so that the guess satisfies the dynamics."""
        h, n2 = self._h, self._n2
        if self.config.warm_start and self._prev_u is not None:
            u = np.concatenate([self._prev_u[1:], self._prev_u[-1:]])
        else:
            u = np.zeros((h, n2, 3))
        xs, vs = self.model.simulate(x_t, v_t, self.config.u_max * u)
        m = 9 * n2 * h
        lo, hi = self._lbw[:m].reshape(h, -1), self._ubw[:m].reshape(h, -1)
        parts = [np.concatenate([u[k].ravel("F"), xs[k + 1].ravel("F"), vs[k + 1].ravel("F")]) for k in range(h)]
        pose = square_pose(x_t, self._flat) if self._square else np.zeros(0)
        return np.concatenate([np.clip(np.stack(parts), lo, hi).ravel(), pose])

    def solve(self, x_t: np.ndarray, v_t: np.ndarray | None = None,
              force_weights: np.ndarray | None = None) -> Solution:
        """U*_list and the predicted states from X_t (V_t defaults to rest). ``force_weights`` (N,)
        are per-particle ρ_i (default: all `NMPCConfig.force_weight`). Raises SolveError when Ipopt
        fails; the warm start is kept only from successful solves."""
        x_t = np.asarray(x_t, np.float64)
        v_t = np.zeros_like(x_t) if v_t is None else np.asarray(v_t, np.float64)
        rho = (np.full(self._n2, self.config.force_weight) if force_weights is None
               else np.asarray(force_weights, np.float64).reshape(self._n2))
        if x_t.shape != (self._n2, 3) or not np.isfinite(x_t).all() or not np.isfinite(v_t).all():
            raise SolveError(f"invalid start state (shape {x_t.shape}, finite {np.isfinite(x_t).all()})")
        start = time.perf_counter()
        res = self.solver(x0=self._initial_guess(x_t, v_t), p=np.concatenate([x_t.ravel("F"), v_t.ravel("F"), rho]),
                          lbx=self._lbw, ubx=self._ubw, lbg=0.0, ubg=0.0)
        seconds = time.perf_counter() - start
        stats = self.solver.stats()
        h, n2 = self._h, self._n2
        w = np.asarray(res["x"]).ravel()[: 9 * n2 * h].reshape(h, 9 * n2)
        u = np.stack([w[k, : 3 * n2].reshape(n2, 3, order="F") for k in range(h)]) * self.config.u_max
        x = np.stack([x_t] + [w[k, 3 * n2: 6 * n2].reshape(n2, 3, order="F") for k in range(h)])
        sol = Solution(u, x, stats["return_status"], int(stats["iter_count"]), seconds, float(res["f"]))
        if not sol.success:
            raise SolveError(sol.status, sol)
        self._prev_u = u / self.config.u_max
        return sol


def naive_solve(model: SpringMass, task: str, workspace: tuple[np.ndarray, np.ndarray], x_t: np.ndarray,
                config: NMPCConfig = NMPCConfig(), side: float = 0.24,
                force_weights: np.ndarray | None = None) -> Solution:
    """The same problem as `NMPC`, written the straightforward way: a new `casadi.Opti` on MX,
    single shooting (states are expressions of U), forces in newtons, cold start."""
    cfg, n2 = config, model.params.n ** 2
    pairs = task_pairs(task, model.params.n, side, cfg.weight_power, cfg.flatten_target)
    lo, hi = (np.asarray(b, np.float64) for b in workspace)
    rho = np.full(n2, cfg.force_weight) if force_weights is None else np.asarray(force_weights, np.float64)
    opti = ca.Opti()
    us = [opti.variable(n2, 3) for _ in range(cfg.horizon)]
    square = task == "flatten" and cfg.flatten_target == "square"
    flat = flat_grid(model.params.n, side)
    if square:
        pose = opti.variable(4)
        opti.set_initial(pose, square_pose(np.asarray(x_t, np.float64), flat))
    x, v = ca.MX(ca.DM(x_t)), ca.MX(ca.DM(np.zeros_like(x_t)))
    cost = 0
    for u in us:
        x, v = model.step(CASADI, x, v, u)
        target = cfg.square_weight * _square_cost(x, pose, flat, side) if square else _cost(x, pairs, side)
        cost += target + ca.sum1(ca.DM(rho) * ca.sum2((u / cfg.u_max) ** 2))
        opti.subject_to(opti.bounded(-cfg.u_max, ca.vec(u), cfg.u_max))
        opti.subject_to(opti.bounded(lo[0], x[:, 0], hi[0]))
        opti.subject_to(opti.bounded(lo[1], x[:, 1], hi[1]))
        opti.subject_to(opti.bounded(cfg.z_floor, x[:, 2], hi[2]))
    opti.minimize(cost)
    opti.solver("ipopt", _ipopt_options(cfg))
    start = time.perf_counter()
    try:
        sol = opti.solve()
        status, get = sol.stats()["return_status"], sol.value
    except RuntimeError:
        status, get = opti.stats()["return_status"], opti.debug.value
    seconds = time.perf_counter() - start
    forces = np.stack([np.asarray(get(u)).reshape(n2, 3) for u in us])
    xs, _ = model.simulate(x_t, np.zeros_like(x_t), forces)
    return Solution(forces, xs, status, int(opti.stats()["iter_count"]), seconds, float(get(cost)))
