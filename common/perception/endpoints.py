"""Endpoint detection as the paper describes it (supplementary perception section).

grayscale → Gaussian blur → Canny → largest contour → Douglas–Peucker polygon → MMDVS: the k polygon
vertices whose smallest pairwise distance is largest (k = 4 for the folds, 8 for flattening). When the
polygon has fewer than k vertices, the Douglas–Peucker tolerance is relaxed (halved) until it has enough.

MMDVS is the max–min (p-dispersion) problem. The paper enumerates every k-subset; that is exponential,
so here the exhaustive search runs only while the number of subsets is at most `MMDVS_EXHAUSTIVE`
(e.g. any k = 4 polygon up to 53 vertices, k = 8 up to 21), and a bounded greedy farthest-point start
with pairwise swaps takes over beyond: O(n·k) per pass, at most `MMDVS_SWAP_PASSES` passes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

import cv2
import numpy as np

MMDVS_EXHAUSTIVE = 300_000
"""Largest number of k-subsets searched exhaustively."""
MMDVS_SWAP_PASSES = 20


class NoCloth(ValueError):
    """No contour large enough to be the cloth was found in the frame."""


@dataclass
class Detection:
    contour: np.ndarray
    """The largest contour, (N, 2) pixel coordinates (x, y)."""
    polygon: np.ndarray
    """Its Douglas–Peucker simplification, (M, 2), M ≥ k."""
    endpoints: np.ndarray
    """The k MMDVS vertices, (k, 2) float pixels, in polygon order."""
    epsilon: float
    """The Douglas–Peucker tolerance that gave at least k vertices (pixels)."""
    corners: int = 0
    """Vertices at the first tolerance: the outline's corners (a folded cloth may have fewer than k)."""


def _min_pair_distance(points: np.ndarray, subsets: np.ndarray) -> np.ndarray:
    """The smallest pairwise distance inside each subset (rows of indices into ``points``)."""
    p = points[subsets]  # (S, k, 2)
    d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1)
    k = subsets.shape[1]
    iu = np.triu_indices(k, 1)
    return d[:, iu[0], iu[1]].min(axis=1)


def mmdvs(points: np.ndarray, k: int) -> np.ndarray:
    """Indices (sorted) of the k points whose minimum pairwise distance is largest.

    Exhaustive while C(n, k) ≤ `MMDVS_EXHAUSTIVE`, otherwise farthest-point greedy plus swaps (the
    result is then a local optimum, in bounded time)."""
    points = np.asarray(points, np.float64)
    n = len(points)
    if n < k:
        raise ValueError(f"MMDVS needs at least {k} points, got {n}")
    if n == k:
        return np.arange(n)
    if math.comb(n, k) <= MMDVS_EXHAUSTIVE:
        best, best_d = None, -1.0
        it = combinations(range(n), k)
        while True:
            chunk = np.array(list(_take(it, 20_000)), dtype=np.int64)
            if not len(chunk):
                break
            d = _min_pair_distance(points, chunk)
            i = int(np.argmax(d))
            if d[i] > best_d:
                best, best_d = chunk[i], float(d[i])
        assert best is not None  # some chunk had a pair farther apart than -1
        return np.sort(best)
    return np.sort(_greedy_swap(points, k))


def _take(it, n: int):
    for _, x in zip(range(n), it):
        yield x


def _greedy_swap(points: np.ndarray, k: int) -> np.ndarray:
    dist = np.linalg.norm(points[:, None] - points[None], axis=-1)
    i, j = np.unravel_index(np.argmax(dist), dist.shape)
    chosen = [int(i), int(j)]
    while len(chosen) < k:  # farthest point from the chosen set
        chosen.append(int(np.argmax(dist[:, chosen].min(axis=1))))
    chosen_arr = np.array(chosen)

    def score(idx: np.ndarray) -> float:
        sub = dist[np.ix_(idx, idx)]
        return float(sub[np.triu_indices(len(idx), 1)].min())

    current = score(chosen_arr)
    for _ in range(MMDVS_SWAP_PASSES):
        improved = False
        for pos in range(k):
            rest = np.delete(chosen_arr, pos)
            rest_min = score(rest) if len(rest) > 1 else np.inf
            # the best replacement for position pos: the candidate farthest from the rest
            cand = dist[:, rest].min(axis=1)
            cand[chosen_arr] = -1
            c = int(np.argmax(cand))
            new = min(rest_min, float(cand[c]))
            if new > current + 1e-12:
                chosen_arr[pos], current, improved = c, new, True
        if not improved:
            break
    return chosen_arr


def cloth_contour(rgb: np.ndarray, blur: int = 5, canny: tuple[int, int] = (40, 120),
                  min_area_px: float = 500.0) -> np.ndarray:
    """The largest external contour of the edge image, (N, 2) pixels; `NoCloth` if none is large enough."""
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB image (H, W, 3), got shape {rgb.shape}")
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    gray = cv2.GaussianBlur(gray, (blur, blur), 0)
    edges = cv2.Canny(gray, *canny)
    edges = cv2.dilate(edges, np.ones((3, 3), np.uint8))  # close one-pixel gaps in the outline
    contours, _ = cv2.findContours(edges, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise NoCloth("no edges in the frame: is the cloth in view?")
    best = max(contours, key=cv2.contourArea)
    if cv2.contourArea(best) < min_area_px:
        raise NoCloth(f"largest contour covers {cv2.contourArea(best):.0f} px², less than {min_area_px:.0f}")
    # the outer contour of dilated edges runs about a pixel outside the cloth: take the filled
    # region back by that much, so that areas are not overestimated
    filled = np.zeros(edges.shape, np.uint8)
    cv2.drawContours(filled, [best], -1, 1, cv2.FILLED)
    mask = cv2.erode(filled, np.ones((3, 3), np.uint8), iterations=1)
    inner, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if inner:
        best = max(inner, key=cv2.contourArea)
    return best[:, 0, :]


def detect(rgb: np.ndarray, k: int, epsilon_frac: float = 0.02, **contour_args) -> Detection:
    """Endpoints of the cloth in ``rgb`` (see the module docstring). ``epsilon_frac``: the first
    Douglas–Peucker tolerance as a fraction of the contour's perimeter."""
    contour = cloth_contour(rgb, **contour_args)
    c = contour.reshape(-1, 1, 2).astype(np.int32)
    eps = epsilon_frac * cv2.arcLength(c, True)
    poly = cv2.approxPolyDP(c, eps, True)[:, 0, :]
    corners = len(poly)
    while len(poly) < k and eps > 0.25:
        eps /= 2
        poly = cv2.approxPolyDP(c, eps, True)[:, 0, :]
    if len(poly) < k:
        raise NoCloth(f"the cloth outline has only {len(poly)} distinct vertices, {k} are needed")
    idx = mmdvs(poly, k)
    return Detection(contour=contour, polygon=poly, endpoints=poly[idx].astype(np.float64), epsilon=eps,
                     corners=corners)


def refine_corners(contour: np.ndarray, polygon: np.ndarray, corners: np.ndarray, max_shift_px: float = 8.0,
                   trim: float = 0.15, min_side_px: float = 12.0) -> np.ndarray:
    """Sub-pixel corners of a cloth whose sides are straight (the folds): each corner (a vertex of
    ``polygon``) moved to where lines fitted to the outline on either side of it meet. Closing and
    blur round a mask's corners by a few pixels, which the Douglas–Peucker vertex keeps; the sides
    are not rounded. A side is the contour between this vertex and its polygon neighbour, less
    ``trim`` of it at each end; a corner whose intersection lies farther than ``max_shift_px`` (its
    sides are not straight) stays where it was."""
    c = np.asarray(contour, np.float64)
    n = len(c)
    poly = np.asarray(polygon, np.float64)
    at = [int(np.argmin(np.linalg.norm(c - p, axis=1))) for p in poly]
    out = np.asarray(corners, np.float64).copy()
    m = len(poly)
    for i, p in enumerate(out):
        j = int(np.argmin(np.linalg.norm(poly - p, axis=1)))
        lines = []
        # the neighbours: the nearest polygon vertices either side more than `min_side_px` away (a
        # rounded corner can leave a second vertex a few pixels from the first)
        before = next((at[(j - s) % m] for s in range(1, m) if np.linalg.norm(poly[(j - s) % m] - p) > min_side_px),
                      at[(j - 1) % m])
        after = next((at[(j + s) % m] for s in range(1, m) if np.linalg.norm(poly[(j + s) % m] - p) > min_side_px),
                     at[(j + 1) % m])
        for a, b in ((before, at[j]), (at[j], after)):
            span = (b - a) % n
            lo, hi = int(round(trim * span)), int(round((1 - trim) * span))
            if hi - lo < 5:
                break
            seg = c[(a + np.arange(lo, hi)) % n].astype(np.float32)
            for _ in range(3):  # refit on the points within a pixel of the line: a ragged stretch drops out
                vx, vy, x0, y0 = cv2.fitLine(seg, cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
                res = np.abs((seg[:, 0] - x0) * vy - (seg[:, 1] - y0) * vx)
                if (res <= 1.0).sum() < 5 or (res <= 1.0).all():
                    break
                seg = seg[res <= 1.0]
            lines.append((np.array([x0, y0], np.float64), np.array([vx, vy], np.float64)))
        if len(lines) < 2:
            continue
        (p1, d1), (p2, d2) = lines
        A = np.column_stack([d1, -d2])
        if abs(np.linalg.det(A)) < 0.2:  # nearly parallel sides: no corner to refine
            continue
        s = np.linalg.solve(A, p2 - p1)
        q = p1 + s[0] * d1
        if np.linalg.norm(q - p) <= max_shift_px:
            out[i] = q
    return out
