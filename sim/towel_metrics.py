"""How folded a grid towel is, from its vertex positions alone (no MuJoCo).

Vertices are an (n*n, 3) array in world coordinates [m], row-major over the
towel's material grid: vertex `k = i*n + j` sits at grid row i, column j. A fold
"in half" maps every vertex onto its mirror across the fold line, so the tests
here are in grid indices and independent of where the towel lies:

- mirror distance: the mean distance [m] between each vertex and its mirror
  across one of the four fold lines (the two diagonals, the two midlines); a towel
  folded in half along that line has it near zero, a flat one near L/2;
- projected area: the xy area [m^2] the towel's triangles cover, by rasterising
  them on a square grid of cells; folded in half it is about half the flat area,
  crumpled well under that (FACTS.md: flat 1.0, folded 0.41-0.45, crumpled
  0.25-0.33), which catches the crumpled states that corner distance alone passes.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# Fold lines by name, as grid-index maps (i, j) -> mirror (i', j') for an n x n grid.
FOLDS = ("diagonal", "antidiagonal", "rows", "columns")


@lru_cache(maxsize=8)
def mirror_permutations(n: int) -> dict[str, IntArray]:
    """Fold name -> permutation p of the n*n vertices: vertex k's mirror is vertex p[k]."""
    i, j = np.divmod(np.arange(n * n), n)
    last = n - 1
    maps = {
        "diagonal": j * n + i,  # fold line through corners (0, 0) and (n-1, n-1)
        "antidiagonal": (last - j) * n + (last - i),  # through (0, n-1) and (n-1, 0)
        "rows": (last - i) * n + j,  # fold line between the middle rows
        "columns": i * n + (last - j),
    }
    for p in maps.values():
        p.setflags(write=False)
    return maps


def corner_indices(n: int) -> dict[str, int]:
    """Vertex index of each grid corner, named by (row, column) end: '00', '0n', 'n0', 'nn'."""
    last = n - 1
    return {"00": 0, "0n": last, "n0": last * n, "nn": last * n + last}


def corner_pairs(n: int, fold: str) -> list[tuple[int, int]]:
    """The corner pairs that a fold along `fold` brings together (vertex indices)."""
    p = mirror_permutations(n)[fold]
    corners = corner_indices(n).values()
    return sorted({(min(c, int(p[c])), max(c, int(p[c]))) for c in corners if p[c] != c})


def mirror_distances(verts: FloatArray, n: int) -> dict[str, float]:
    """Fold name -> mean distance [m] between each vertex and its mirror across that fold."""
    v = np.asarray(verts, dtype=np.float64).reshape(n * n, 3)
    return {name: float(np.linalg.norm(v - v[p], axis=1).mean())
            for name, p in mirror_permutations(n).items()}


@lru_cache(maxsize=8)
def grid_triangles(n: int) -> IntArray:
    """(2 (n-1)^2, 3) vertex indices of the grid's triangles (two per cell)."""
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    b, c, d = a + 1, a + n, a + n + 1
    tris = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    tris.setflags(write=False)
    return tris


@lru_cache(maxsize=8)
def _barycentric_samples(per_edge: int) -> FloatArray:
    """Barycentric weights (m, 3) of a triangular lattice with `per_edge` steps per edge."""
    k = per_edge
    w = [(a / k, b / k, (k - a - b) / k) for a in range(k + 1) for b in range(k + 1 - a)]
    return np.asarray(w, dtype=np.float64)


def projected_area(verts: FloatArray, n: int, cell: float) -> float:
    """Area [m^2] of the xy cells (side `cell` [m]) that the towel's triangles cover.

    Each triangle is sampled on a lattice finer than the cells (so no covered cell is
    skipped for triangles up to the rest size) and the distinct cells are counted: a
    union, so layers lying on each other count once.
    """
    v = np.asarray(verts, dtype=np.float64).reshape(n * n, 3)[:, :2]
    tris = v[grid_triangles(n)]  # (T, 3, 2)
    edge = float(np.max(np.linalg.norm(tris - np.roll(tris, 1, axis=1), axis=2)))
    w = _barycentric_samples(max(2, int(np.ceil(2.0 * edge / cell))))
    pts = np.einsum("mk,tkd->tmd", w, tris).reshape(-1, 2)
    cells = np.floor(pts / cell).astype(np.int64)
    cells -= cells.min(axis=0)
    key = cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1]
    return float(np.unique(key).size) * cell * cell


def flat_grid(n: int, spacing: float, *, center: tuple[float, float] = (0.0, 0.0),
              yaw: float = 0.0, z: float = 0.0) -> FloatArray:
    """Vertices (n*n, 3) [m] of a flat towel: row i along the rotated x axis, column j along y."""
    i, j = np.divmod(np.arange(n * n), n)
    local = np.stack([i - (n - 1) / 2, j - (n - 1) / 2], axis=1) * spacing
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + np.asarray(center)
    return np.column_stack([xy, np.full(n * n, z)])


def flat_area(n: int, spacing: float, cell: float) -> float:
    """`projected_area` of the flat, axis-aligned towel: the reference the area ratio uses."""
    return projected_area(flat_grid(n, spacing), n, cell)
