"""Colour + depth frames of a cloth on a table, made independently of the project's renderer
(common/sim/camera.py) to test perception on what a real cell shows: a tilted eye-to-hand camera, wood
grain and plank seams, checkered tables, patterned cloth, shadows, an arm, a hand or a block over a
corner, under- and over-exposure, sensor noise, JPEG, depth noise that grows with distance, holes and
flying pixels.

The scene is a set of planar polygons over an infinite table plane, ray-cast exactly per pixel: each
polygon's pixels from its projected outline (a pinhole without distortion maps a planar polygon to a
polygon), its depth from the ray–plane intersection, a z-buffer between them. Every frame comes with
its truth: the cloth's corners in the base frame, its outline on the table, and which corners an
occluder hides from the camera.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

SIDE = 0.24
"""The cloth's side (m), as common/tasks' l_s."""
LIGHT = np.array([0.3, -0.4, 1.0]) / np.linalg.norm([0.3, -0.4, 1.0])

Colour = Callable[[np.ndarray], np.ndarray]
"""Base-frame points (M, 3) → RGB (M, 3) floats 0–255."""


def solid(rgb: tuple[float, float, float]) -> Colour:
    c = np.asarray(rgb, np.float64)
    return lambda p: np.broadcast_to(c, (len(p), 3)).copy()


def wood(seam_every: float = 0.14, seed: int = 0) -> Colour:
    """Brown planks along y with a wavy grain and dark seams every ``seam_every`` metres in x."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * math.pi, 8)
    tones = rng.uniform(0.85, 1.1, 8)

    def f(p: np.ndarray) -> np.ndarray:
        x, y = p[:, 0], p[:, 1]
        plank = np.floor(x / seam_every).astype(int) % 8
        wave = 0.004 * np.sin(2 * math.pi * y / 0.09 + phase[plank])
        grain = 0.5 + 0.5 * np.sin(2 * math.pi * (x + wave) / 0.0045 + 3 * phase[plank])
        k = tones[plank] * (0.78 + 0.3 * grain ** 3)
        rgb = np.array([158.0, 112.0, 70.0])[None] * k[:, None]
        seam = np.abs(((x + seam_every / 2) % seam_every) - seam_every / 2) < 0.0015
        rgb[seam] = (55.0, 38.0, 25.0)
        return rgb

    return f


def checker(size: float = 0.04, a=(205.0, 205.0, 200.0), b=(95.0, 95.0, 100.0)) -> Colour:
    ca, cb = np.asarray(a), np.asarray(b)

    def f(p: np.ndarray) -> np.ndarray:
        odd = (np.floor(p[:, 0] / size) + np.floor(p[:, 1] / size)).astype(int) % 2 == 1
        return np.where(odd[:, None], cb[None], ca[None])

    return f


def stripes(origin: np.ndarray, direction: np.ndarray, width: float, a, b) -> Colour:
    """Stripes of ``width`` across ``direction`` (a unit xy vector in the cloth's frame)."""
    ca, cb = np.asarray(a, np.float64), np.asarray(b, np.float64)

    def f(p: np.ndarray) -> np.ndarray:
        s = (p[:, :2] - origin[:2]) @ direction
        odd = np.floor(s / width).astype(int) % 2 == 1
        return np.where(odd[:, None], cb[None], ca[None])

    return f


@dataclass
class Polygon:
    vertices: np.ndarray
    """(N, 3) base frame, coplanar, in order."""
    colour: Colour
    kind: str
    """"cloth" or "occluder"."""


@dataclass
class Camera:
    K: np.ndarray
    T_base_cam: np.ndarray
    width: int = 640
    height: int = 480

    @classmethod
    def looking_at(cls, target, distance: float, elevation_deg: float, azimuth_deg: float,
                   hfov_deg: float = 58.0, width: int = 640, height: int = 480,
                   principal=(3.0, -2.0)) -> Camera:
        """An eye-to-hand camera ``distance`` from ``target``, looking down at ``elevation_deg`` from
        the horizontal, from the direction ``azimuth_deg`` (0: from −y)."""
        e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
        target = np.asarray(target, np.float64)
        back = np.array([math.sin(a) * math.cos(e), -math.cos(a) * math.cos(e), math.sin(e)])
        eye = target + distance * back
        z = (target - eye) / np.linalg.norm(target - eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, y, z])
        T[:3, 3] = eye
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        K = np.array([[f, 0, width / 2 - 0.5 + principal[0]], [0, f, height / 2 - 0.5 + principal[1]], [0, 0, 1.0]])
        return cls(K=K, T_base_cam=T, width=width, height=height)

    def rays(self) -> np.ndarray:
        """Per pixel, the base-frame ray (H, W, 3) whose optical-axis depth is 1."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        d = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], np.ones_like(u)], -1)
        return d @ self.T_base_cam[:3, :3].T

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pc = (np.asarray(points, np.float64) - self.T_base_cam[:3, 3]) @ self.T_base_cam[:3, :3]
        return pc[:, :2] / pc[:, 2:3] * np.diag(self.K)[:2] + self.K[:2, 2], pc[:, 2]


@dataclass
class Scene:
    camera: Camera
    table: Colour = field(default_factory=lambda: solid((172.0, 170.0, 162.0)))
    table_z: float = 0.0
    polygons: list[Polygon] = field(default_factory=list)
    corners: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """The cloth's true corners (base frame): the top layer's where layers stack."""
    outline: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """The cloth's true outline on the table (x, y)."""
    shadows: list[tuple[np.ndarray, np.ndarray, float]] = field(default_factory=list)
    """(centre xy, half-axes xy, darkening factor) of soft shadows cast on the table and the cloth."""

    # --- what a scene holds -----------------------------------------------------------------

    def cloth_square(self, centre, angle: float, colour: Colour, z: float = 0.002) -> Scene:
        c = _square(centre, angle)
        self.polygons.append(Polygon(np.column_stack([c, np.full(4, z)]), colour, "cloth"))
        self.corners = np.column_stack([c, np.full(4, z)])
        self.outline = c
        return self

    def diagonal_fold(self, centre, angle: float, colour: Colour, z: float = 0.002, layer: float = 0.004) -> Scene:
        """Folded along the diagonal p1–p3: two layers over one triangle, p4 on top of p2."""
        c = _square(centre, angle)
        tri = c[[0, 1, 2]]
        self.polygons.append(Polygon(np.column_stack([tri, np.full(3, z)]), colour, "cloth"))
        self.polygons.append(Polygon(np.column_stack([tri, np.full(3, z + layer)]), colour, "cloth"))
        self.corners = np.array([[*c[0], z + layer], [*c[1], z + layer], [*c[2], z + layer]])
        self.outline = tri
        return self

    def axis_fold(self, centre, angle: float, colour: Colour, z: float = 0.002, layer: float = 0.004) -> Scene:
        """Folded in half along an axis: a 2:1 rectangle of two layers."""
        c = _square(centre, angle)
        half = np.array([c[0], c[1], (c[1] + c[2]) / 2, (c[0] + c[3]) / 2])
        self.polygons.append(Polygon(np.column_stack([half, np.full(4, z)]), colour, "cloth"))
        self.polygons.append(Polygon(np.column_stack([half, np.full(4, z + layer)]), colour, "cloth"))
        self.corners = np.column_stack([half, np.full(4, z + layer)])
        self.outline = half
        return self

    def crumpled(self, centre, colour: Colour, seed: int, z: float = 0.003) -> Scene:
        """A crumpled cloth's footprint: a star-shaped, non-convex polygon of 10–14 lobes, flat."""
        rng = np.random.default_rng(seed)
        n = int(rng.integers(10, 15))
        ang = np.sort(rng.uniform(0, 2 * math.pi, n))
        rad = rng.uniform(0.06, 0.13, n)
        xy = np.asarray(centre)[None] + np.column_stack([np.cos(ang), np.sin(ang)]) * rad[:, None]
        self.polygons.append(Polygon(np.column_stack([xy, np.full(n, z)]), colour, "cloth"))
        self.corners = np.column_stack([xy, np.full(n, z)])
        self.outline = xy
        return self

    def box(self, centre, size, colour: Colour, bottom: float = 0.0) -> Scene:
        """An axis-aligned box (a block, a hand, a link of an arm); its five visible faces."""
        cx, cy = centre
        sx, sy, sz = size
        x0, x1, y0, y1, z0, z1 = cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2, bottom, bottom + sz
        faces = [[(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
                 [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],
                 [(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)],
                 [(x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1)],
                 [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)]]
        if bottom > 0:
            faces.append([(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)])
        for f in faces:
            self.polygons.append(Polygon(np.asarray(f, np.float64), colour, "occluder"))
        return self

    def shadow(self, centre, half_axes, factor: float) -> Scene:
        self.shadows.append((np.asarray(centre, np.float64), np.asarray(half_axes, np.float64), factor))
        return self

    def hidden(self) -> np.ndarray:
        """Per true corner, whether an occluder stands between it and the camera."""
        origin = self.camera.T_base_cam[:3, 3]
        out = np.zeros(len(self.corners), bool)
        for i, p in enumerate(self.corners):
            r = p - origin
            for poly in self.polygons:
                if poly.kind != "occluder":
                    continue
                s = _hit(poly, origin, r[None])[0]
                if 0 < s < 1 - 1e-6:
                    out[i] = True
        return out

    # --- the frame --------------------------------------------------------------------------

    def render(self, *, exposure: float = 1.0, noise: float = 2.0, jpeg: int | None = 85,
               depth_noise: float = 0.0015, holes: Sequence[tuple[tuple[float, float], float]] = (),
               dropout: float = 0.0, flying: float = 0.5, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(RGB uint8, depth uint16 mm). ``depth_noise``: σ = depth_noise · d² (m, d in m, as a
        structured-light or stereo camera); ``holes``: (pixel centre, radius px) with no return;
        ``dropout``: share of pixels with no return at random; ``flying``: share of the pixels at a
        depth edge (over 1 cm) that read a mix of both sides."""
        rng = np.random.default_rng(seed)
        cam = self.camera
        rays = cam.rays()
        origin = cam.T_base_cam[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (self.table_z - origin[2]) / rays[..., 2]
        zbuf = np.where(s > 0, s, np.inf)
        pts = origin + rays * np.where(np.isfinite(zbuf), zbuf, 0)[..., None]
        rgb = self.table(pts.reshape(-1, 3)).reshape(cam.height, cam.width, 3) * (0.55 + 0.45 * LIGHT[2])
        for poly in self.polygons:
            uv, zc = cam.project(poly.vertices)
            if (zc <= 0.05).any():
                continue
            mask = np.zeros((cam.height, cam.width), np.uint8)  # candidates, then each centre exactly
            cv2.fillPoly(mask, [np.round(uv * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
            ys, xs = np.nonzero(cv2.dilate(mask, np.ones((3, 3), np.uint8)))
            if not len(ys):
                continue
            d = _hit(poly, origin, rays[ys, xs])
            inside = _inside(poly, origin + rays[ys, xs] * np.where(np.isfinite(d), d, 0)[:, None])
            closer = inside & (d > 0) & (d < zbuf[ys, xs] - 1e-7)
            ys, xs, d = ys[closer], xs[closer], d[closer]
            zbuf[ys, xs] = d
            p = origin + rays[ys, xs] * d[:, None]
            n = _normal(poly)
            shade = 0.55 + 0.45 * abs(float(n @ LIGHT))
            rgb[ys, xs] = poly.colour(p) * shade
            pts[ys, xs] = p
        for c, ax, k in self.shadows:
            q = ((pts[..., :2] - c) / ax) ** 2
            r = np.sqrt(q.sum(-1))
            rgb *= (1 - (1 - k) * np.clip(1.5 - r, 0, 1))[..., None]  # soft edge
        rgb = rgb * exposure + rng.normal(0, noise, rgb.shape)
        rgb8 = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        if jpeg:
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg])
            rgb8 = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)  # type: ignore[arg-type]  # our own JPEG
        depth = np.where(np.isfinite(zbuf), zbuf, 0.0)
        depth = depth + rng.normal(0, 1, depth.shape) * depth_noise * depth ** 2
        if flying > 0:
            big = cv2.dilate(depth.astype(np.float32), np.ones((3, 3), np.uint8))
            small = cv2.erode(depth.astype(np.float32), np.ones((3, 3), np.uint8))
            edge = (big - small > 0.01) & (rng.random(depth.shape) < flying)
            w = rng.random(depth.shape)
            depth = np.where(edge, w * big + (1 - w) * small, depth)
        if dropout > 0:
            depth[rng.random(depth.shape) < dropout] = 0
        for (u, v), radius in holes:
            cv2.circle(depth, (int(round(u)), int(round(v))), int(radius), 0.0, -1)
        return rgb8, np.clip(np.round(depth * 1000), 0, 65535).astype(np.uint16)


def _square(centre, angle: float) -> np.ndarray:
    """The four corners (x, y) of the cloth, counter-clockwise from its (−x, −y) corner."""
    h = SIDE / 2
    local = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    c, s = math.cos(angle), math.sin(angle)
    return np.asarray(centre, np.float64)[None] + local @ np.array([[c, s], [-s, c]])


def _normal(poly: Polygon) -> np.ndarray:
    v = poly.vertices
    n = np.cross(v[1] - v[0], v[2] - v[0])
    return n / np.linalg.norm(n)


def _hit(poly: Polygon, origin: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Ray parameters where ``rays`` from ``origin`` meet the polygon's plane (inside or not)."""
    n = _normal(poly)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (n @ poly.vertices[0] - n @ origin) / (rays @ n)
    inside = np.ones(len(rays), bool)
    if len(rays) == 1:  # for `hidden`: also check that the hit lies inside the polygon
        p = origin + rays[0] * s[0]
        e1 = poly.vertices[1] - poly.vertices[0]
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        q = np.column_stack([(poly.vertices - poly.vertices[0]) @ e1, (poly.vertices - poly.vertices[0]) @ e2])
        pq = ((p - poly.vertices[0]) @ e1, (p - poly.vertices[0]) @ e2)
        inside[0] = cv2.pointPolygonTest(q.astype(np.float32).reshape(-1, 1, 2), pq, False) >= 0
    return np.where(inside, s, np.inf)


def _inside(poly: Polygon, points: np.ndarray) -> np.ndarray:
    """Whether ``points`` (M, 3), on the polygon's plane, lie inside it (even–odd crossings)."""
    v = poly.vertices
    n = _normal(poly)
    e1 = (v[1] - v[0]) / np.linalg.norm(v[1] - v[0])
    e2 = np.cross(n, e1)
    q = np.column_stack([(v - v[0]) @ e1, (v - v[0]) @ e2])
    x, y = (points - v[0]) @ e1, (points - v[0]) @ e2
    inside = np.zeros(len(points), bool)
    for (x0, y0), (x1, y1) in zip(q, np.roll(q, -1, axis=0)):
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < xc)
    return inside
