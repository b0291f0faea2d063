import numpy as np
import pytest

from covphoto import GaussianMixture, Region
from covphoto.cost import sensor_h


def brute_force_costs(region: Region, phi: GaussianMixture, radius: float, P: np.ndarray, G: int = 600):
    """Independent reference: midpoint rule on a G x G grid over Q's bounding box, distances to
    every agent, the two smallest, the paper's h and g at each point (no shared code with Coverage
    beyond the density and the sensor-model formula)."""
    xmin, ymin, xmax, ymax = region.bounds
    hx, hy = (xmax - xmin) / G, (ymax - ymin) / G
    xs = xmin + (np.arange(G) + 0.5) * hx
    Hh = Hg = 0.0
    for start in range(0, G, 64):
        ys = ymin + (np.arange(start, min(G, start + 64)) + 0.5) * hy
        X, Y = np.meshgrid(xs, ys)
        Q = np.c_[X.ravel(), Y.ravel()]
        Q = Q[region.contains(Q)]
        d = np.sqrt(((Q[:, None, :] - P[None, :, :]) ** 2).sum(-1))
        d.sort(axis=1)
        f = phi(Q) * hx * hy
        Hh += float(f @ sensor_h(d[:, 0], d[:, 1], radius, region.diameter))
        Hg += float(f @ (d[:, 0] ** 2 + d[:, 1] ** 2))
    return Hh, Hg


@pytest.fixture
def brute_force():
    return brute_force_costs


@pytest.fixture
def square() -> Region:
    return Region.rectangle(0.0, 0.0, 1.5, 1.5)
