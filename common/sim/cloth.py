"""The cloth as a triangle mesh: a regular n x n vertex grid over a square of side l_s.

Cell diagonals alternate cell by cell, and n is odd, so that both of the square's diagonals and both
central axes run along mesh edges: the paper's folds then crease along edges instead of zig-zagging
across cells (an even n folds ten times worse here: docs/sim.md).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np


def grid_faces(n: int) -> np.ndarray:
    """Triangles (F, 3) of the n x n grid; vertex index = row * n + column, rows along +y."""
    faces = []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            b, c, d = a + 1, a + n, a + n + 1
            if (i + j) % 2 == 0:
                faces += [(a, b, d), (a, d, c)]
            else:
                faces += [(a, b, c), (b, d, c)]
    return np.asarray(faces, dtype=np.int32)


def grid_vertices(n: int, side: float) -> np.ndarray:
    """Vertices (n*n, 3) of the flat grid centred on the origin, z = 0."""
    xs = np.linspace(-side / 2, side / 2, n)
    gx, gy = np.meshgrid(xs, xs)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], axis=1)


def corner_nodes(n: int) -> tuple[int, int, int, int]:
    """p1..p4 going round the square: (-,-), (+,-), (+,+), (-,+). PyBullet keeps OBJ vertex order."""
    return (0, n - 1, n * n - 1, n * (n - 1))


def boundary_nodes(n: int) -> np.ndarray:
    """Vertex indices of the cloth's outer edge, in order around it."""
    bottom = [i for i in range(n)]
    right = [j * n + n - 1 for j in range(1, n)]
    top = [(n - 1) * n + i for i in range(n - 2, -1, -1)]
    left = [j * n for j in range(n - 2, 0, -1)]
    return np.asarray(bottom + right + top + left, dtype=np.int32)


@lru_cache(maxsize=8)
def write_obj(n: int, side: float, folder: str) -> Path:
    """Write the mesh as an OBJ file in ``folder`` (cached per size) and return its path."""
    path = Path(folder) / f"cloth_{n}x{n}_{side:.4f}.obj"
    v = grid_vertices(n, side)
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in grid_faces(n)]
    path.write_text("\n".join(lines) + "\n")
    return path
