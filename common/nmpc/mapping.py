"""The force-to-action mapping of Section III.B (eq. action_nmpc).

    X*_{t+1} = f(X_t, U*_t)
    P_particle = ∪_i (the 10 particles nearest endpoint p_vertex^i, and their neighbours N_j)
    i_max = argmax_{j ∈ P_particle} ‖u*^j_t‖
    p_g = the endpoint nearest particle i_max,   δ = x^{i_max}_t − p_vertex^{p_g},   p_p = x*^{i_max}_{t+1}

One restriction the paper does not need: the action space bounds each component of δ by
``delta_max`` (0.06 m in the env), so particles that no endpoint reaches within that bound are not
candidates. Without it i_max can be a particle the robot's policy could never grasp, and the
demonstration would carry an action outside the policy's range.

One tie-break the paper leaves open: the fold costs are mirror-symmetric, so the first solve of a fold
gives p1 and p3 the same force to the third digit (4.958 N against 4.959 N) and the argmax picks
either by rounding noise; half the dataset then folds one way and half the other, which a policy
learning from it by behaviour cloning has to split. Candidates within ``tie_tol`` (1 %) of the
largest force count as tied, and the tie goes to the one nearest the lowest-numbered endpoint.

``endpoint`` fixes p_g beforehand (`DemoConfig.grasp`, "deficit"): P_particle is then that
endpoint's particles alone, and the forces choose only which of them moves and where.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

K_NEAREST = 10
TIE_TOL = 0.01


@dataclass(frozen=True)
class MappedAction:
    p_g: int
    delta: np.ndarray
    p_p: np.ndarray
    i_max: int
    """The model particle the action moves."""
    candidates: np.ndarray
    """P_particle after the δ restriction, sorted."""

    def as_action(self) -> dict:
        return {"p_g": self.p_g, "delta": self.delta.astype(np.float32), "p_p": self.p_p.astype(np.float32)}


def particle_candidates(x_t: np.ndarray, endpoints: np.ndarray, neighbours: list[list[int]],
                        k_nearest: int = K_NEAREST) -> np.ndarray:
    """P_particle: for each endpoint its ``k_nearest`` particles and their neighbours, all endpoints
    together (sorted particle indices)."""
    chosen: set[int] = set()
    for p in endpoints:
        nearest = np.argsort(np.linalg.norm(x_t - p, axis=1), kind="stable")[:k_nearest]
        for j in nearest:
            chosen.add(int(j))
            chosen.update(neighbours[int(j)])
    return np.array(sorted(chosen), dtype=int)


def map_action(x_t: np.ndarray, u_t: np.ndarray, x_next: np.ndarray, endpoints: np.ndarray,
               neighbours: list[list[int]], delta_max: float | None = None,
               k_nearest: int = K_NEAREST, tie_tol: float = TIE_TOL, endpoint: int | None = None,
               graspable: np.ndarray | None = None) -> MappedAction:
    """(p_g, δ, p_p) from U*_t by the paper's rule; see the module docstring.

    ``x_t`` (N, 3) particles now, ``u_t`` (N, 3) the first optimal forces, ``x_next`` (N, 3) the
    predicted X*_{t+1}, ``endpoints`` (k, 3) the state's p_vertex. With ``endpoint`` given, p_g is
    that endpoint and only its own particles (its ``k_nearest`` and their neighbours) are candidates:
    the forces then choose the particle and the placement, not the endpoint. ``graspable`` (N,) bool:
    the particles a gripper descending on them would close on (on a cloth with layers, not those under
    another layer); where any candidate is graspable, only those stay. Raises ValueError when no
    particle is a candidate."""
    x_t, u_t, x_next, endpoints = (np.asarray(a, np.float64) for a in (x_t, u_t, x_next, endpoints))
    if endpoint is None:
        candidates = particle_candidates(x_t, endpoints, neighbours, k_nearest)
        dist = np.linalg.norm(x_t[candidates, None, :] - endpoints[None, :, :], axis=2)
        nearest_end = np.argmin(dist, axis=1)
    else:
        if not 0 <= endpoint < len(endpoints):
            raise ValueError(f"endpoint {endpoint} is not one of the state's {len(endpoints)} endpoints")
        candidates = particle_candidates(x_t, endpoints[endpoint:endpoint + 1], neighbours, k_nearest)
        nearest_end = np.full(len(candidates), endpoint)
    if graspable is not None and np.asarray(graspable)[candidates].any():
        keep = np.asarray(graspable)[candidates]
        candidates, nearest_end = candidates[keep], nearest_end[keep]
    if delta_max is not None:
        offsets = x_t[candidates] - endpoints[nearest_end]
        keep = (np.abs(offsets) <= delta_max + 1e-9).all(axis=1)
        candidates, nearest_end = candidates[keep], nearest_end[keep]
    if len(candidates) == 0:
        raise ValueError("no model particle lies within reach of an endpoint")
    force = np.linalg.norm(u_t[candidates], axis=1)
    tied = np.flatnonzero(force >= (1.0 - tie_tol) * force.max())
    best = int(min(tied, key=lambda j: (nearest_end[j], -force[j])))
    i_max, p_g = int(candidates[best]), int(nearest_end[best])
    return MappedAction(p_g=p_g, delta=x_t[i_max] - endpoints[p_g], p_p=x_next[i_max].copy(),
                        i_max=i_max, candidates=candidates)
