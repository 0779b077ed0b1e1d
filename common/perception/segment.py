"""The cloth's mask from what a real cell has: the table plane from depth, the table's colours, and
heights above that plane.

Running the paper's edge chain (Canny → largest contour → Douglas–Peucker → MMDVS) on the whole image
finds a table's wood grain or plank seams as readily as the cloth, and an arm or a block over a corner
becomes part of the outline. Here the chain runs on the cloth's mask instead:

1. **The table plane**: RANSAC over the frame's depth returns (a deterministic sample), refined by a
   least-squares fit on its inliers; the residuals' robust spread σ is the depth noise at the table.
2. **Heights**: every pixel's return as height above that plane (flying pixels at depth edges, whose
   3×3 neighbourhood spans more than `SegmentConfig.flying_m`, are dropped as no return).
3. **Colour**: the table's colours are learnt from the image's border ring (the cloth lies inside the
   workspace), as a few clusters in CIE Lab with their spreads; a pixel far from every cluster differs
   from the table. A shadow or an exposure change moves lightness more than colour, so lightness has
   a wider floor.
4. **The cloth** is what differs from the table by colour or stands above it by more than the noise,
   and is not higher than the cloth's layers reach; its largest connected region, holes filled.
   Anything higher (an arm, a hand, a block) is an **occluder**; where one touches the cloth's outline
   the outline there is not the cloth's, and the frame is refused by name.

Lifting then uses the plane too: an image point's height is the robust height of the top layer
around it (the median of the pixels within 3σ of the window's upper decile), and its base-frame point
is where its ray meets the plane raised by that height. The nearest return in a window, as before,
pulled a flat cloth about 2σ towards the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from common.perception.camera import CameraModel
from common.perception.endpoints import NoCloth


@dataclass
class SegmentConfig:
    ransac_iterations: int = 48
    ransac_threshold_m: float = 0.006
    """Inlier distance for the plane hypotheses (m): a few σ of a depth camera at a metre, above a
    flat cloth's thickness so that the cloth does not tilt the table."""
    sample: int = 2500
    """Depth returns the plane is fitted on (evenly spaced over the frame)."""
    min_returns: float = 0.2
    """Smallest share of pixels with a depth return for a frame to be measured."""
    max_tilt_deg: float = 5.0
    """Largest angle between the fitted table and the calibrated one (the base frame's xy plane)."""
    max_offset_m: float = 0.02
    """Largest distance between them below the camera's centre of view (m)."""
    flying_m: float = 0.05
    """A return whose 3×3 neighbourhood spans more depth than this is a flying pixel (m): more than a
    fold's layers can step (a cloth's corner curled up 3–4 cm is a real step, not flying pixels)."""
    raised_sigmas: float = 4.0
    raised_min_m: float = 0.004
    """A pixel stands above the table when higher than max(raised_sigmas·σ, raised_min_m)."""
    ring: float = 0.06
    """Width of the border ring the table's colours are learnt from, as a share of the image's side."""
    clusters: int = 3
    colour_sigmas: float = 4.5
    """A pixel differs from the table when farther than this from every colour cluster (Mahalanobis)."""
    lightness_floor: float = 25.0
    chroma_floor: float = 3.0
    """Smallest spread of a cluster in L and in a, b (Lab units): shadows, exposure, sensor noise."""
    min_area_px: float = 500.0
    touch_px: int = 4
    """An occluder within this many pixels of the cloth's outline touches it."""
    window: int = 9
    """Side of the window (pixels) an image point's height is taken from."""
    min_depth_share: float = 0.3
    """Smallest share of the window around an endpoint with a return on the cloth."""
    seed: int = 0


@dataclass
class TablePlane:
    normal: np.ndarray
    """Unit normal in the base frame, pointing up."""
    offset: float
    """normal · x = offset on the plane."""
    sigma: float
    """Robust spread of the table's returns about the plane (m): the depth noise there."""
    inliers: float
    """Share of the sampled returns on the plane."""

    def height(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal - self.offset


@dataclass
class Segmentation:
    mask: np.ndarray
    """The cloth (H, W) uint8 0/1."""
    heights: np.ndarray
    """Height above the table plane of every pixel (H, W) float32 m; NaN: no return."""
    occluder: np.ndarray
    """Pixels higher than the cloth's layers reach (H, W) bool."""
    plane: TablePlane
    reasons: list[str] = field(default_factory=list)
    """Why what was segmented cannot be trusted (an occluder on the outline, the table moved)."""
    returns: float = 1.0
    """Share of the frame with a depth return after dropping flying pixels."""


def fit_plane(points: np.ndarray, cfg: SegmentConfig, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> TablePlane:
    """The dominant plane of ``points`` (N, 3) whose normal is within 30° of ``up``: RANSAC, then two
    least-squares refits on the inliers."""
    n_pts = len(points)
    if n_pts < 3:
        raise NoCloth(f"depth: {n_pts} returns, a table plane needs at least 3")
    rng = np.random.default_rng(cfg.seed)
    idx = rng.integers(0, n_pts, size=(cfg.ransac_iterations, 3))
    a, b, c = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-9
    normals[ok] /= norm[ok, None]
    normals *= np.sign(normals @ up)[:, None]
    ok &= normals @ up > math.cos(math.radians(30.0))
    if not ok.any():
        raise NoCloth("depth: no plane near horizontal among the returns: is the table in view?")
    normals, a = normals[ok], a[ok]
    offsets = np.einsum("ij,ij->i", normals, a)
    counts = (np.abs(points @ normals.T - offsets) < cfg.ransac_threshold_m).sum(axis=0)
    best = int(np.argmax(counts))
    normal, offset = normals[best], float(offsets[best])
    for _ in range(2):
        inl = np.abs(points @ normal - offset) < cfg.ransac_threshold_m
        if inl.sum() < 3:
            break
        p = points[inl]
        centre = p.mean(axis=0)
        _, _, vt = np.linalg.svd(p - centre, full_matrices=False)
        normal = vt[-1] * np.sign(vt[-1] @ up)
        offset = float(normal @ centre)
    res = points @ normal - offset
    inl = np.abs(res) < cfg.ransac_threshold_m
    r = res[inl]
    sigma = float(1.4826 * np.median(np.abs(r - np.median(r)))) if r.size else cfg.ransac_threshold_m
    return TablePlane(normal=normal, offset=offset, sigma=max(sigma, 1e-4), inliers=float(inl.mean()))


class Rays:
    """Per pixel of one camera, the base-frame ray whose optical-axis depth is 1 (H, W, 3): a pixel's
    point is ``origin + depth · ray``. Made once per camera (undistortion is the costly part)."""

    def __init__(self, camera: CameraModel) -> None:
        h, w = camera.height, camera.width
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        xy = camera.normalised(np.column_stack([u.ravel(), v.ravel()])).reshape(h, w, 2)
        rays = np.concatenate([xy, np.ones((h, w, 1))], axis=-1) @ camera.T_base_cam[:3, :3].T
        self.rays = rays.astype(np.float32)
        self.origin = camera.T_base_cam[:3, 3].copy()
        self.key = (camera.K.tobytes(), camera.D.tobytes(), camera.T_base_cam.tobytes(), w, h)


def usable_returns(depth_m: np.ndarray, flying_m: float) -> np.ndarray:
    """A return, and not a flying pixel (its 3×3 neighbourhood spans more than ``flying_m``)."""
    valid = depth_m > 0
    big, small = depth_m.copy(), depth_m.copy()
    small[~valid] = np.inf
    span = cv2.dilate(big, np.ones((3, 3), np.uint8)) - cv2.erode(small, np.ones((3, 3), np.uint8))
    return valid & (span <= flying_m)


def _lab(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)


def _clusters(samples: np.ndarray, k: int, cfg: SegmentConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre, inverse covariance) of up to k Lab clusters (`_centres`); a cluster of a few stray
    pixels (a corner of cloth in the border ring) is dropped."""
    cs = _centres(samples, k)
    lab = np.argmin(np.linalg.norm(samples[:, None] - cs[None], axis=2), axis=1)
    floor = np.diag([cfg.lightness_floor ** 2, cfg.chroma_floor ** 2, cfg.chroma_floor ** 2])
    out = []
    for j in range(len(cs)):
        s = samples[lab == j]
        if len(s) < max(10, 0.02 * len(samples)):
            continue
        out.append((cs[j], np.linalg.inv(np.cov(s.T) + floor)))
    return out


def table_colours(lab: np.ndarray, table: np.ndarray, cfg: SegmentConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """The table's colour clusters from the border ring's pixels that lie on the table plane."""
    h, w = table.shape
    r = max(2, int(round(cfg.ring * min(h, w))))
    ring = np.zeros((h, w), bool)
    ring[:r], ring[-r:], ring[:, :r], ring[:, -r:] = True, True, True, True
    pick = ring & table
    if pick.sum() < 50:
        raise NoCloth("table: fewer than 50 pixels of the image's border lie on the table plane: "
                      "the table must fill the view's border")
    samples = lab[pick]
    samples = samples[::max(1, len(samples) // 2000)]
    return _clusters(samples.astype(np.float64), cfg.clusters, cfg)


ONES3 = np.ones((1, 3), np.float32)
"""cv2.transform with this sums a pixel's three channels (ten times numpy's strided sum)."""


def colour_distance(lab: np.ndarray, clusters: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Per pixel, the Mahalanobis distance to the nearest table colour cluster."""
    img = np.ascontiguousarray(lab, np.float32)
    best = np.full(lab.shape[:2], np.inf, np.float32)
    for centre, inv in clusters:
        lt = np.linalg.cholesky(inv).T  # |Lᵀ d|² = dᵀ Σ⁻¹ d, one affine map per pixel
        w = cv2.transform(img, np.column_stack([lt, -lt @ centre]).astype(np.float32))
        best = np.minimum(best, cv2.transform(cv2.multiply(w, w), ONES3))
    return np.sqrt(best)


def _fill_largest(mask: np.ndarray) -> np.ndarray | None:
    """The largest external region of ``mask``, its holes filled; None if there is none."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    out = np.zeros_like(mask)
    cv2.drawContours(out, [max(contours, key=cv2.contourArea)], -1, 1, cv2.FILLED)
    return out


class Segmenter:
    """The cloth's mask in a colour + depth frame (see the module docstring), for one camera, keeping its
    `Rays` between frames. ``height_max``: the highest the cloth's layers reach above the table for
    this task (m). Raises `NoCloth` when there is no table or no cloth to segment."""

    def __init__(self, camera: CameraModel, height_max: float, cfg: SegmentConfig | None = None,
                 table_z: float = 0.0) -> None:
        self.camera, self.height_max, self.cfg, self.table_z = camera, height_max, cfg or SegmentConfig(), table_z
        self.rays: Rays | None = None

    def __call__(self, rgb: np.ndarray, depth: np.ndarray) -> Segmentation:
        cam, cfg = self.camera, self.cfg
        if rgb.shape[:2] != depth.shape:
            raise ValueError(f"colour {rgb.shape[1]}×{rgb.shape[0]} and depth {depth.shape[1]}×{depth.shape[0]} differ")
        if depth.shape != (cam.height, cam.width):
            raise ValueError(f"the frame is {depth.shape[1]}×{depth.shape[0]}, the camera {cam.width}×{cam.height}")
        if self.rays is None or self.rays.key != (cam.K.tobytes(), cam.D.tobytes(), cam.T_base_cam.tobytes(),
                                                  cam.width, cam.height):
            self.rays = Rays(cam)
        rays, origin = self.rays.rays, self.rays.origin
        d = depth.astype(np.float32) * np.float32(cam.depth_scale)
        valid = usable_returns(d, cfg.flying_m)
        returns = float(valid.mean())
        if returns < cfg.min_returns:
            raise NoCloth(f"depth: {100 * returns:.0f} % of the frame has a return (at least "
                          f"{100 * cfg.min_returns:.0f} % needed): is the depth stream on and the table in view?")
        # 1. the table plane, on a fixed sample of the returns
        idx = np.flatnonzero(valid.ravel())
        pick = idx[np.linspace(0, len(idx) - 1, min(cfg.sample, len(idx))).astype(int)]
        sample = origin + rays.reshape(-1, 3)[pick].astype(np.float64) * d.ravel()[pick, None]
        plane = fit_plane(sample, cfg)
        reasons: list[str] = []
        tilt = math.degrees(math.acos(min(1.0, float(plane.normal[2]))))
        centre_ray = cam.plane_point(np.array([[cam.width / 2, cam.height / 2]]), self.table_z)[0]
        off = float(plane.height(centre_ray[None])[0]) if np.isfinite(centre_ray).all() else 0.0
        if tilt > cfg.max_tilt_deg or abs(off) > cfg.max_offset_m:
            reasons.append(f"table: the table plane seen in depth is {tilt:.1f}° and {100 * -off:+.1f} cm from the "
                           f"calibrated one (at most {cfg.max_tilt_deg:g}° and {100 * cfg.max_offset_m:g} cm): "
                           "has the camera or the table moved since calibration?")
        # 2. heights: origin + d·ray on the plane's normal, for every pixel at once
        n32 = plane.normal.astype(np.float32)
        heights = d * (rays @ n32) + np.float32(origin @ plane.normal - plane.offset)
        heights[~valid] = np.nan
        h = np.where(valid, heights, 0.0)
        occluder = valid & (h > self.height_max)
        raised = valid & (h > max(cfg.raised_sigmas * plane.sigma, cfg.raised_min_m)) & ~occluder
        on_table = valid & (np.abs(h) < max(3 * plane.sigma, cfg.raised_min_m))
        # 3–4. colour at half resolution: what differs from the table's colours, or stands above it
        small = cv2.resize(rgb, (cam.width // 2, cam.height // 2), interpolation=cv2.INTER_AREA)
        lab = _lab(small)
        dist_s = colour_distance(lab, table_colours(lab, on_table[::2, ::2], cfg))
        differs_s = dist_s > cfg.colour_sigmas
        cloth_s = ((differs_s | raised[::2, ::2]) & ~occluder[::2, ::2]).astype(np.uint8)
        cloth_s = cv2.morphologyEx(cloth_s, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))  # speckle
        cloth_s = cv2.morphologyEx(cloth_s, cv2.MORPH_CLOSE, np.ones((4, 4), np.uint8))  # thin gaps: a stripe, a seam
        cloth_s = cloth_s & (~occluder[::2, ::2]).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(cloth_s, connectivity=8)
        if n <= 1:
            raise NoCloth("nothing on the table differs from it in colour or height: is the cloth in view?")
        j = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        if 4 * stats[j, cv2.CC_STAT_AREA] < cfg.min_area_px:
            raise NoCloth(f"the largest region unlike the table covers {4 * stats[j, cv2.CC_STAT_AREA]} px², "
                          f"less than {cfg.min_area_px:.0f}")
        region = _fill_largest((labels == j).astype(np.uint8))
        evidence_s = differs_s | raised[::2, ::2]
        # full resolution, in the region's box: the edge by nearer colour, the occluders on it
        x, y, bw, bh = (int(v) for v in stats[j, :4])
        m = 48  # the edge's rounds reach 16 px out, the table's colours 13 px beyond
        x0, y0 = max(0, 2 * x - m), max(0, 2 * y - m)
        x1, y1 = min(cam.width, 2 * (x + bw) + m), min(cam.height, 2 * (y + bh) + m)
        box = (slice(y0, y1), slice(x0, x1))
        up = lambda a: cv2.resize(a.astype(np.uint8), (cam.width, cam.height),  # noqa: E731
                                  interpolation=cv2.INTER_NEAREST)[box]
        crop = up(region) & (~occluder[box]).astype(np.uint8)
        table_like = on_table[box] & up(dist_s < cfg.colour_sigmas / 2).astype(bool)
        crop = _edge_by_nearer_colour(rgb[box], crop, table_like, raised[box], occluder[box],
                                      up(evidence_s).astype(bool), cfg)
        mask = np.zeros(depth.shape, np.uint8)
        mask[box] = crop
        if occluder[box].any():
            k = 2 * cfg.touch_px + 1
            edge = cv2.morphologyEx(crop, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)).astype(bool)
            near = cv2.dilate(occluder[box].astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
            touch = edge & near
            if touch.any():
                top = float(np.nanmax(np.where(near & occluder[box], heights[box], np.nan)))
                ys, xs = np.nonzero(touch)
                reasons.append(f"occluded: something {top:.2f} m above the table (higher than the cloth's layers "
                               f"reach, {self.height_max:g} m) covers the cloth's outline at {len(xs)} pixels around "
                               f"({x0 + int(np.median(xs))}, {y0 + int(np.median(ys))}): a corner may be under it")
        return Segmentation(mask=mask, heights=heights, occluder=occluder, plane=plane, reasons=reasons,
                            returns=returns)


def _centres(samples: np.ndarray, k: int, most: int = 500, min_share: float = 0.0) -> np.ndarray:
    """Up to k colour centres of ``samples`` (N, 3): at most ``most`` of them, evenly spaced, from a
    farthest-point start (deterministic: no random restarts), ten k-means steps (OpenCV's); a cluster
    with fewer than ``min_share`` of the samples (a few strays) has no centre."""
    x = np.ascontiguousarray(samples, np.float32)
    if len(x) > most:
        x = x[np.linspace(0, len(x) - 1, most).astype(int)]
    if len(x) <= k:
        return x.astype(np.float64)
    start = [0]
    d = np.linalg.norm(x - x[0], axis=1)
    for _ in range(1, k):
        start.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(x - x[start[-1]], axis=1))
    labels = np.argmin(np.linalg.norm(x[:, None] - x[start][None], axis=2), axis=1).astype(np.int32)
    criteria = (cv2.TERM_CRITERIA_MAX_ITER + cv2.TERM_CRITERIA_EPS, 10, 0.01)
    _, labels, centres = cv2.kmeans(x, k, labels.reshape(-1, 1), criteria, 1, cv2.KMEANS_USE_INITIAL_LABELS)
    used = np.bincount(labels.ravel(), minlength=k) >= max(1, int(min_share * len(x)))  # strays: no centre
    return centres[used].astype(np.float64)


def _edge_by_nearer_colour(rgb: np.ndarray, mask: np.ndarray, on_table: np.ndarray, raised: np.ndarray,
                           occluder: np.ndarray, evidence: np.ndarray, cfg: SegmentConfig, band: int = 4,
                           rounds: int = 4) -> np.ndarray:
    """The mask's edge decided by which colours its pixels are nearer: the cloth's own (from its
    interior) or the table's (from the table just outside), a band of ``band`` pixels either side at a
    time, for up to ``rounds`` rounds. "Differs from the table" alone takes a pixel the edge cuts for
    cloth as soon as it is a little unlike the table (the mask grows by about a pixel), and misses a
    stretch of cloth whose colour is only somewhat unlike the table (a white stripe along the edge of a
    striped cloth on wood); nearer-of-two puts the edge where the mix is half and half and grows the
    mask over such a stretch. The cloth's colours come only from pixels that are cloth by colour or
    height (``evidence``), not from the table seen through a hole the mask's filling closed; the
    table's only from pixels on the table plane well within its colours (``on_table``), not from a
    stretch of cloth the first mask missed."""
    img = rgb.astype(np.float32)
    k = 2 * band + 1
    for _ in range(rounds):  # the colours either side from each round's mask: the table's change along it
        inner = cv2.erode(mask, np.ones((k, k), np.uint8)).astype(bool)
        grown = cv2.dilate(mask, np.ones((k, k), np.uint8)).astype(bool)
        samples = cv2.erode(mask, np.ones((k + 6, k + 6), np.uint8)).astype(bool) & evidence  # well inside
        table_near = cv2.dilate(mask, np.ones((3 * k, 3 * k), np.uint8)).astype(bool) & ~grown & on_table & ~evidence
        if np.count_nonzero(samples) < 50 or np.count_nonzero(table_near) < 50:
            return mask
        cloth_c = _centres(img[samples], 3, min_share=0.02).astype(np.float32)
        table_c = _centres(img[table_near], cfg.clusters, min_share=0.02).astype(np.float32)
        edge = grown & ~inner
        px = img[edge]
        d_c = (np.square(px[:, None] - cloth_c[None])).sum(axis=2).min(axis=1)
        d_t = (np.square(px[:, None] - table_c[None])).sum(axis=2).min(axis=1)
        new = mask.copy()
        new[edge] = ((d_c < d_t) | raised[edge]) & ~occluder[edge]
        new = cv2.morphologyEx(new, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))  # no spurs along a dark seam
        filled = _fill_largest(new)
        if filled is None:
            return mask
        changed = int(np.count_nonzero(filled != mask))
        mask = filled
        if changed <= 0.005 * np.count_nonzero(mask):  # settled: what flips now is noise on the edge
            break
    return mask


def lift(seg: Segmentation, camera: CameraModel, uv: np.ndarray, window: int,
         height_at: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(base-frame points (N, 3), share of the cloth's pixels in each window with a return (N,)) of pixels
    ``uv`` (N, 2): each at the robust height of the top layer around it (see the module docstring),
    or around ``height_at`` (N, 2) where given (a sub-pixel corner just outside the mask takes the
    height of the mask's vertex it came from); on the table plane where no return is near."""
    on = seg.mask.astype(bool)
    hgt = np.where(on, seg.heights, np.nan)
    pad = window // 2
    hh, ww = hgt.shape
    at = np.asarray(uv if height_at is None else height_at, np.float64)
    ij = np.clip(np.round(at).astype(int), 0, [ww - 1, hh - 1])
    off = np.arange(-pad, pad + 1)
    rows = (ij[:, 1, None, None] + pad + off[None, :, None])
    cols = (ij[:, 0, None, None] + pad + off[None, None, :])
    win = np.pad(hgt, pad, constant_values=np.nan)[rows, cols].reshape(len(ij), -1)
    cloth = np.pad(on, pad)[rows, cols].reshape(len(ij), -1).sum(axis=1)
    share = np.isfinite(win).sum(axis=1) / np.maximum(cloth, 1)
    z = np.zeros(len(ij))
    have = share > 0
    if have.any():
        z[have] = _top_layer(win[have], 3 * seg.plane.sigma)
    return ray_on_plane(camera, seg.plane, uv, z), share


def _row_quantile(sorted_rows: np.ndarray, count: np.ndarray, q: float) -> np.ndarray:
    """Per row, the q-quantile (linear) of its first ``count`` values (rows sorted, NaN last)."""
    pos = q * (count - 1)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, count - 1)
    r = np.arange(len(sorted_rows))
    return sorted_rows[r, lo] + (pos - lo) * (sorted_rows[r, hi] - sorted_rows[r, lo])


def _top_layer(win: np.ndarray, band: float) -> np.ndarray:
    """Per row of heights (NaN: none), the median of those within ``band`` of its upper decile."""
    srt = np.sort(win, axis=1)  # NaN sort last
    count = np.isfinite(srt).sum(axis=1)
    top = _row_quantile(srt, count, 0.9)
    kept = np.where(srt >= (top - band)[:, None], srt, np.nan)
    kept = np.sort(kept, axis=1)
    return _row_quantile(kept, np.isfinite(kept).sum(axis=1), 0.5)


def ray_on_plane(camera: CameraModel, plane: TablePlane, uv: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """Where the rays of pixels ``uv`` (N, 2) meet the plane raised by ``heights`` (N,)."""
    xy = camera.normalised(uv)
    rays = np.column_stack([xy, np.ones(len(xy))]) @ camera.T_base_cam[:3, :3].T
    origin = camera.T_base_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (plane.offset + np.asarray(heights, np.float64) - origin @ plane.normal) / (rays @ plane.normal)
    return origin + rays * s[:, None]
