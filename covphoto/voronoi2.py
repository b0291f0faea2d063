"""The second-order Voronoi partition V(P)^2 of a convex region (paper, Section III-B).

Two representations, for two jobs:

* **Raster labels** (:mod:`covphoto.raster`): for the quadrature nodes of Q, the
  indices of their two nearest agents and the distances, from one compiled pass
  over tiles of nodes.  This is what the costs, masses and centroids are
  integrated with.
* **Exact cells** (:func:`second_order_cells`): each non-empty cell V_ij as a convex
  polygon, for display, logging and for finding each agent's neighbours.

Why exact cells are convex and cheap: V_ij is the set of q in Q with
|q - p_i| <= |q - p_w| and |q - p_j| <= |q - p_w| for every other agent w, an
intersection of half-planes with Q.  Only Delaunay-adjacent pairs (i, j) have a
non-empty cell, and only the Delaunay neighbours w of i or j can bound it: the k-th
nearest agent of any point is Delaunay-adjacent to one of the k - 1 nearer ones, so
a farther agent closer than i or j would imply a nearer one among those neighbours.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import Delaunay, QhullError

from covphoto.region import Region

_TOL = 1e-10


def delaunay_neighbours(P: NDArray[np.float64]) -> list[NDArray[np.intp]] | None:
    """Delaunay neighbours of each agent, or ``None`` where the triangulation is degenerate.

    Degenerate: fewer than three agents, all collinear, or coincident agents (Qhull
    leaves them out of the triangulation).
    """
    n = len(P)
    if n < 3:
        return None
    try:
        tri = Delaunay(P)
    except (QhullError, ValueError):
        return None
    if len(tri.coplanar):
        return None
    indptr, indices = tri.vertex_neighbor_vertices
    return [np.sort(indices[indptr[i]:indptr[i + 1]]) for i in range(n)]


def clip_halfplane(V: NDArray[np.float64], a: NDArray[np.float64], b: float) -> NDArray[np.float64]:
    """Clip the convex polygon V (m, 2) to {q : a . q <= b} (Sutherland-Hodgman, one edge)."""
    if len(V) == 0:
        return V
    s = V @ a - b
    inside = s <= _TOL
    if inside.all():
        return V
    if not inside.any():
        return V[:0]
    out = []
    m = len(V)
    for k in range(m):
        cur, nxt = V[k], V[(k + 1) % m]
        sc, sn = s[k], s[(k + 1) % m]
        if sc <= _TOL:
            out.append(cur)
        if (sc <= _TOL) != (sn <= _TOL):
            t = sc / (sc - sn)
            out.append(cur + t * (nxt - cur))
    return np.array(out) if out else V[:0]


@dataclass(frozen=True)
class Cell:
    """One non-empty second-order Voronoi cell V_ij clipped to Q.

    Attributes
    ----------
    pair : tuple[int, int]
        The agents (i, j), i < j.
    vertices : ndarray, shape (m, 2)
        The convex polygon, counter-clockwise.
    bounded_by : tuple[int, ...]
        Agents w whose bisector with i or j carries an edge of the cell: the cells
        of the pairs (w, j) or (i, w) across those edges are adjacent to this one.
    """

    pair: tuple[int, int]
    vertices: NDArray[np.float64]
    bounded_by: tuple[int, ...]

    @property
    def area(self) -> float:
        """Area of the cell (shoelace formula)."""
        x, y = self.vertices[:, 0], self.vertices[:, 1]
        return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def second_order_cells(P: NDArray[np.float64], region: Region) -> list[Cell]:
    """All non-empty second-order Voronoi cells of agents P (n, 2) in ``region``.

    Each cell is computed exactly by clipping Q with the bisector half-planes of its
    pair against the Delaunay neighbours of the pair (all other agents when the
    triangulation is degenerate).  Cells of zero area are left out.
    """
    P = np.asarray(P, dtype=float)
    n = len(P)
    if n < 2:
        raise ValueError("the second-order partition needs at least two agents")
    nbrs = delaunay_neighbours(P)
    if nbrs is None:
        pairs = list(itertools.combinations(range(n), 2))
        others = lambda i, j: [w for w in range(n) if w != i and w != j]  # noqa: E731
    else:
        pairs = sorted({(min(i, j), max(i, j)) for i in range(n) for j in nbrs[i]})
        others = lambda i, j: sorted((set(nbrs[i]) | set(nbrs[j])) - {i, j})  # noqa: E731
    sq = (P * P).sum(1)
    cells: list[Cell] = []
    scale = max(region.diameter, 1e-9)
    for i, j in pairs:
        V = region.vertices.copy()
        planes = []
        for w in others(i, j):
            for v in (i, j):
                a = 2.0 * (P[w] - P[v])
                if np.abs(a).max() <= 1e-12 * scale:
                    # Coincident agents tie everywhere; the lower index counts as nearer,
                    # so the cells still partition Q.
                    if w < v:
                        V = V[:0]
                        break
                    continue
                # unit normal: the clip's tolerance is then a distance, whatever the agents' spacing (with
                # agents 6e-8 m apart the raw a . q - b stayed within it across all of Q)
                na = float(np.hypot(a[0], a[1]))
                a, b = a / na, (sq[w] - sq[v]) / na
                planes.append((w, a, b))
                V = clip_halfplane(V, a, b)
                if len(V) < 3:
                    break
            if len(V) < 3:
                break
        if len(V) < 3:
            continue
        cell = Cell((i, j), V, ())
        if cell.area <= 1e-12 * scale * scale:
            continue
        # A bisector bounds the cell when two consecutive vertices lie on its line.
        active = set()
        for w, a, b in planes:
            on = np.abs(V @ a - b) <= 1e-9 * max(np.linalg.norm(a), 1.0) * scale
            if np.any(on & np.roll(on, -1)):
                active.add(int(w))
        cells.append(Cell((i, j), V, tuple(sorted(active))))
    return cells


def neighbours_from_cells(cells: list[Cell], n: int) -> list[NDArray[np.intp]]:
    """Each agent's second-order Voronoi neighbours: its cell partners and the agents of adjacent cells.

    This is the set an agent must know the positions of to compute its own cells and
    hence its own control input (paper, Section III-C).
    """
    sets: list[set[int]] = [set() for _ in range(n)]
    for c in cells:
        i, j = c.pair
        for a, b in ((i, j), (j, i)):
            sets[a].add(b)
            sets[a].update(w for w in c.bounded_by if w != a)
    return [np.array(sorted(s), dtype=np.intp) for s in sets]
