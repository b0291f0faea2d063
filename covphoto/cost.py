"""The paper's sensor models and cost constants (Section III), one function each.

These act pointwise on arrays; :class:`covphoto.coverage.Coverage` integrates them
over the second-order Voronoi partition.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def penalty(diameter: float) -> float:
    """The uncovered-point penalty 2 (diam Q)^2 of eq. (1): the largest g for p_i, p_j, q in Q."""
    return 2.0 * float(diameter) ** 2


def sensor_g(x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
    """Auxiliary sensor model g(x, y) = x^2 + y^2 (Section III-C)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    return x * x + y * y


def sensor_h(x: ArrayLike, y: ArrayLike, radius: float, diameter: float) -> NDArray[np.float64]:
    """Photogrammetry sensor model h of eq. (1).

    h(x, y) = g(x, y) where ||[x, y]||_inf <= r (the point is in both agents' field
    of view), else the constant penalty 2 (diam Q)^2.
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    return np.where(np.maximum(x, y) <= radius, sensor_g(x, y), penalty(diameter))


def beta(radius: float, diameter: float) -> float:
    """Scale factor beta = r / (sqrt(2) diam Q) of Lemma 2: H_g <= H_h < H_g / beta^2."""
    return float(radius) / (np.sqrt(2.0) * float(diameter))


def additive_centroid(masses: ArrayLike, centroids: ArrayLike) -> NDArray[np.float64]:
    """Additive centroid of eq. (3): the mass-weighted mean of an agent's cell centroids.

    Parameters
    ----------
    masses : array_like, shape (c,)
        Masses M of the second-order cells that contain the agent.
    centroids : array_like, shape (c, 2)
        Centroids C of those cells.
    """
    M = np.asarray(masses, dtype=float)
    C = np.asarray(centroids, dtype=float).reshape(-1, 2)
    return (M[:, None] * C).sum(0) / M.sum()
