"""Baseline imaging configurations the paper compares against: a uniform grid and a random set."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from covphoto.errors import InputError
from covphoto.region import Region


def _grid_shape(n: int, aspect: float) -> tuple[int, int]:
    """Columns and rows with cols * rows >= n, cells closest to square, least waste."""
    best = None
    for rows in range(1, n + 1):
        cols = int(np.ceil(n / rows))
        waste = cols * rows - n
        squareness = abs(np.log((aspect / cols) / (1.0 / rows)))
        key = (waste > 0, squareness, waste)
        if best is None or key < best[0]:
            best = (key, cols, rows)
    return best[1], best[2]


def grid_configuration(region: Region, n: int) -> NDArray[np.float64]:
    """A uniform grid of ``n`` agents over Q: the classic survey pattern.

    For a rectangle the agents sit at the centres of a cols x rows tiling chosen so
    that the tiles are as square as possible (an exact factorisation of n is preferred:
    9 -> 3 x 3, 16 -> 4 x 4, 20 -> 5 x 4); a partial last row is spread evenly.  For
    another convex Q the same is done on its bounding box with the spacing shrunk
    until n centres fall inside Q, keeping the n nearest Q's centroid.
    """
    if n < 1:
        raise InputError(f"number of agents must be >= 1, got {n}")
    xmin, ymin, xmax, ymax = region.bounds
    W, H = xmax - xmin, ymax - ymin

    def lattice(cols: int, rows: int) -> NDArray[np.float64]:
        pts = []
        for r in range(rows):
            k = cols if r < rows - 1 else n - cols * (rows - 1)
            k = min(k, cols)
            y = ymin + (r + 0.5) * H / rows
            pts += [[xmin + (c + 0.5) * W / k, y] for c in range(k)]
        return np.array(pts)

    cols, rows = _grid_shape(n, W / H)
    if abs(region.area - W * H) <= 1e-9 * W * H:
        return lattice(cols, rows)[:n]
    centroid = np.array(region.polygon.centroid.coords[0])
    for scale in np.linspace(1.0, 0.1, 200):
        s = np.sqrt(W * H / n) * scale
        xs = np.arange(xmin + s / 2, xmax, s)
        ys = np.arange(ymin + s / 2, ymax, s)
        X, Y = np.meshgrid(xs, ys)
        C = np.c_[X.ravel(), Y.ravel()]
        C = C[region.contains(C)]
        if len(C) >= n:
            order = np.argsort(((C - centroid) ** 2).sum(1), kind="stable")
            return C[np.sort(order[:n])]
    raise InputError(f"could not place a grid of {n} agents in the region")


def random_configuration(region: Region, n: int, seed: int | None = 0) -> NDArray[np.float64]:
    """``n`` agents drawn uniformly from Q with a seeded generator (the paper's random baseline)."""
    if n < 1:
        raise InputError(f"number of agents must be >= 1, got {n}")
    return region.sample(n, np.random.default_rng(seed))
