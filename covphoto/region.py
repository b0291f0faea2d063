"""The region Q: a convex polygon in the region frame (east-north metres)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import ConvexHull

from covphoto.errors import InputError

_EPS = 1e-9


def _as_points(P: ArrayLike, name: str = "P") -> NDArray[np.float64]:
    arr = np.asarray(P, dtype=float)
    if arr.ndim == 1 and arr.shape == (2,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(f"{name} must have shape (n, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} has non-finite coordinates")
    return arr


@dataclass(frozen=True, eq=False)
class Region:
    """A closed convex polygon Q in the plane.

    Parameters
    ----------
    vertices : array_like, shape (m, 2)
        The polygon's corners in order (clockwise or counter-clockwise; the
        closing vertex may be repeated).  Stored counter-clockwise.

    Raises
    ------
    InputError
        If the polygon has fewer than three distinct corners, zero area,
        crosses itself, or is not convex.

    Examples
    --------
    >>> Q = Region.rectangle(0.0, 0.0, 1.5, 1.5)
    >>> round(Q.diameter, 6)
    2.12132
    >>> Q.contains([[0.2, 0.3], [2.0, 0.0]]).tolist()
    [True, False]
    """

    vertices: NDArray[np.float64]
    _polygon: shapely.Polygon = field(init=False, repr=False)
    _normals: NDArray[np.float64] = field(init=False, repr=False)
    _offsets: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        V = _as_points(self.vertices, "vertices")
        if len(V) > 1 and np.allclose(V[0], V[-1]):
            V = V[:-1]
        # Drop consecutive duplicates so that a repeated corner is not a "degenerate edge".
        keep = np.ones(len(V), dtype=bool)
        keep[1:] = np.any(np.abs(np.diff(V, axis=0)) > _EPS, axis=1)
        V = V[keep]
        if len(V) < 3:
            raise InputError("region needs at least three distinct vertices")
        x, y = V[:, 0], V[:, 1]
        if abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) <= 2 * _EPS:
            raise InputError("region polygon is degenerate (zero area)")
        poly = shapely.Polygon(V)
        if not poly.is_valid:
            raise InputError(f"region polygon is not simple: {shapely.is_valid_reason(poly)}")
        if poly.exterior.is_ccw is False:
            V = V[::-1]
            poly = shapely.Polygon(V)
        # Convex iff every turn is to the left (collinear corners are tolerated and removed).
        nxt = np.roll(V, -1, axis=0)
        prv = np.roll(V, 1, axis=0)
        cross = (V[:, 0] - prv[:, 0]) * (nxt[:, 1] - V[:, 1]) - (V[:, 1] - prv[:, 1]) * (nxt[:, 0] - V[:, 0])
        scale = max(poly.length, 1.0) ** 2
        if np.any(cross < -1e-12 * scale):
            raise InputError("region polygon is not convex (the paper's Q must be convex)")
        V = V[cross > 1e-12 * scale]
        poly = shapely.Polygon(V)
        E = np.roll(V, -1, axis=0) - V
        normals = np.c_[E[:, 1], -E[:, 0]] / np.linalg.norm(E, axis=1)[:, None]  # outward for CCW
        object.__setattr__(self, "vertices", V)
        object.__setattr__(self, "_polygon", poly)
        object.__setattr__(self, "_normals", normals)
        object.__setattr__(self, "_offsets", np.einsum("ij,ij->i", normals, V))
        self.vertices.setflags(write=False)

    @classmethod
    def rectangle(cls, xmin: float, ymin: float, xmax: float, ymax: float) -> Region:
        """The axis-aligned rectangle ``[xmin, xmax] x [ymin, ymax]``."""
        if not (xmax > xmin and ymax > ymin):
            raise InputError(f"rectangle needs xmin < xmax and ymin < ymax, got {(xmin, ymin, xmax, ymax)}")
        return cls(np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]], dtype=float))

    @property
    def polygon(self) -> shapely.Polygon:
        """The region as a shapely polygon."""
        return self._polygon

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)``."""
        return tuple(float(b) for b in self._polygon.bounds)  # type: ignore[return-value]

    @property
    def area(self) -> float:
        """Area of Q in square metres."""
        return float(self._polygon.area)

    @property
    def diameter(self) -> float:
        """diam Q = max distance between two points of Q (attained at two corners)."""
        V = self.vertices
        return float(np.sqrt(((V[:, None, :] - V[None, :, :]) ** 2).sum(-1).max()))

    @property
    def halfplanes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Outward unit normals ``A`` (m, 2) and offsets ``b`` (m,) with Q = {q : A q <= b}."""
        return self._normals, self._offsets

    def signed_distance(self, P: ArrayLike) -> NDArray[np.float64]:
        """Signed distance to the boundary of Q (negative inside) for points P (n, 2).

        Exact inside; outside it is the largest edge-line distance, a lower bound
        of the true distance that is exact in the edges' normal slabs.
        """
        P = _as_points(P)
        return (P @ self._normals.T - self._offsets).max(axis=1)

    def contains(self, P: ArrayLike, tol: float = 1e-9) -> NDArray[np.bool_]:
        """Whether each point of P (n, 2) lies in Q (the boundary counts as inside)."""
        return self.signed_distance(P) <= tol

    def project(self, P: ArrayLike) -> NDArray[np.float64]:
        """The nearest point of Q to each point of P (identity inside Q)."""
        P = _as_points(P)
        out = P.copy()
        outside = ~self.contains(P, tol=0.0)
        if np.any(outside):
            ring = self._polygon.exterior
            pts = shapely.points(P[outside])
            nearest = shapely.line_interpolate_point(ring, shapely.line_locate_point(ring, pts))
            out[outside] = shapely.get_coordinates(nearest)
        return out

    def sample(self, n: int, rng: np.random.Generator) -> NDArray[np.float64]:
        """``n`` points drawn uniformly from Q by rejection from its bounding box."""
        if n < 0:
            raise InputError(f"sample size must be >= 0, got {n}")
        xmin, ymin, xmax, ymax = self.bounds
        out = np.empty((0, 2))
        while len(out) < n:
            cand = rng.uniform((xmin, ymin), (xmax, ymax), size=(max(2 * (n - len(out)), 8), 2))
            out = np.vstack([out, cand[self.contains(cand, tol=0.0)]])
        return out[:n]

    def to_list(self) -> list[list[float]]:
        """Vertices as a JSON-friendly list of ``[x, y]``."""
        return self.vertices.tolist()

    @classmethod
    def from_points(cls, points: ArrayLike) -> Region:
        """The convex hull of ``points`` as a region (for survey polygons given as point sets)."""
        P = _as_points(points, "points")
        try:
            hull = ConvexHull(P)
        except Exception as exc:  # scipy raises QhullError for degenerate input
            raise InputError(f"points do not span a region: {exc.__class__.__name__}") from None
        return cls(P[hull.vertices])

    def __repr__(self) -> str:
        return f"Region(vertices={self.vertices.tolist()!r})"
