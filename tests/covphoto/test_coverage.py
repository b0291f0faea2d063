import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from covphoto import Coverage, GaussianMixture, InputError, Region, random_configuration
from covphoto.cost import beta, sensor_g, sensor_h
from covphoto.voronoi2 import delaunay_neighbours, second_order_cells


SQUARE = Region.rectangle(0.0, 0.0, 1.5, 1.5)
PHI = {name: GaussianMixture.preset(name) for name in ("phi1", "phi2")}
COV = {(name, r): Coverage(SQUARE, PHI[name], r) for name in PHI for r in (0.5,)}

configs = st.integers(2, 14).flatmap(
    lambda n: st.lists(
        st.tuples(st.floats(0, 1.5, allow_nan=False), st.floats(0, 1.5, allow_nan=False)), min_size=n, max_size=n
    )
).map(np.array)


def test_sensor_models_pointwise():
    # Inside both FOVs h = g, outside the penalty; the paper's bracket holds pointwise.
    d = 1.5 * np.sqrt(2)
    x, y = np.array([0.1, 0.4, 0.6]), np.array([0.2, 0.5, 0.1])
    np.testing.assert_allclose(sensor_h(x, y, 0.5, d), [0.05, 0.41, 2 * d * d])
    b = beta(0.5, d)
    assert np.all(sensor_g(x, y) <= sensor_h(x, y, 0.5, d))
    assert np.all(sensor_h(x, y, 0.5, d) < sensor_g(x, y) / b**2)


@settings(max_examples=80, deadline=None)
@given(configs, st.sampled_from(["phi1", "phi2"]), st.floats(0.05, 2.0))
def test_lemma2_holds_for_every_configuration(P, name, r):
    cov = Coverage(SQUARE, PHI[name], r, resolution=60)
    ev = cov.evaluate(P)
    assert ev.H_g <= ev.H_h < ev.upper
    assert 0.0 <= ev.covered <= 1.0 + 1e-12


@settings(max_examples=40, deadline=None)
@given(configs)
# found by hypothesis: two coincident agents and a third 6e-8 m away (the clip's tolerance was not a distance)
@example(np.array([(0.0, 0.0), (0.0, 0.0), (0.0, 5.960464477539063e-08)]))
def test_exact_cells_partition_q(P):
    cells = second_order_cells(P, SQUARE)
    assert sum(c.area for c in cells) == pytest.approx(SQUARE.area, rel=1e-9)
    # Each cell's points have its pair as their two nearest agents.
    for c in cells:
        centre = c.vertices.mean(axis=0)
        d = np.linalg.norm(P - centre, axis=1)
        two = set(np.argsort(d, kind="stable")[:2].tolist())
        dd = np.sort(d)
        if len(P) == 2 or dd[1] < dd[2] - 1e-9:  # not a tie at the centre
            assert two == set(c.pair)


@settings(max_examples=30, deadline=None)
@given(configs)
def test_raster_cell_masses_match_exact_polygons(P):
    assume(np.linalg.norm(P[:, None] - P[None], axis=2)[np.triu_indices(len(P), 1)].min() > 1e-6)
    # With a constant density the mass of a cell is its area: the raster's pair masses
    # must agree with the exact polygons to within the boundary pixels.
    flat = GaussianMixture([], np.zeros((0, 2)), [], floor=1.0)
    cov = Coverage(SQUARE, flat, 0.5, resolution=150)
    ev = cov.evaluate(P)
    h = 1.5 / 150
    for c in second_order_cells(P, SQUARE):
        perimeter = np.linalg.norm(np.diff(np.vstack([c.vertices, c.vertices[:1]]), axis=0), axis=1).sum()
        assert abs(ev.pair_masses.get(c.pair, 0.0) - c.area) <= perimeter * h


def test_controller_is_a_descent_direction_of_hg():
    cov = COV[("phi2", 0.5)]
    P = random_configuration(SQUARE, 12, seed=4)
    ev = cov.evaluate(P)
    # dH_g/dp_i = 2 M_i (p_i - C_i): compare with central differences.
    eps = 1e-4
    for i in range(len(P)):
        for k in range(2):
            Pp, Pm = P.copy(), P.copy()
            Pp[i, k] += eps
            Pm[i, k] -= eps
            fd = (cov.evaluate(Pp).H_g - cov.evaluate(Pm).H_g) / (2 * eps)
            an = 2 * ev.masses[i] * (P[i, k] - ev.centroids[i, k])
            assert fd == pytest.approx(an, rel=0.02, abs=1e-4)
    U = cov.control(P, gain=1.0)
    assert cov.evaluate(P + 0.05 * U).H_g < ev.H_g


def test_velocity_limit():
    cov = COV[("phi1", 0.5)]
    P = np.array([[0.05, 0.05], [0.1, 0.05], [1.45, 1.45]])
    U = cov.control(P, gain=1.0, max_speed=0.1)
    assert np.linalg.norm(U, axis=1).max() <= 0.1 + 1e-12
    free = cov.control(P, gain=1.0)
    np.testing.assert_allclose(U / np.linalg.norm(U, axis=1)[:, None], free / np.linalg.norm(free, axis=1)[:, None])


@settings(max_examples=40, deadline=None)
@given(configs.filter(lambda P: len(P) >= 3), st.sampled_from(["phi1", "phi2"]))
def test_per_agent_controller_equals_centralised(P, name):
    cov = Coverage(SQUARE, PHI[name], 0.5, resolution=80)
    # Coincident agents make "the two nearest" ambiguous; the paper assumes distinct positions.
    assume(np.linalg.norm(P[:, None] - P[None], axis=2)[np.triu_indices(len(P), 1)].min() > 1e-6)
    U = cov.control(P, gain=0.7)
    nbrs = cov.neighbours(P)
    for i in range(len(P)):
        u_i = cov.control_agent(P[i], P[nbrs[i]], gain=0.7)
        np.testing.assert_array_equal(u_i, U[i])


@settings(max_examples=40, deadline=None)
@given(configs.filter(lambda P: len(P) >= 3), st.sampled_from(["phi1", "phi2"]), st.sampled_from([0.02, 0.05, 0.2]))
def test_per_agent_refinement_gradient_equals_the_centralised_rows(P, name, softness):
    cov = Coverage(SQUARE, PHI[name], 0.5, resolution=80)
    assume(np.linalg.norm(P[:, None] - P[None], axis=2)[np.triu_indices(len(P), 1)].min() > 1e-6)
    _, G = cov.smoothed_h_gradient(P, softness)
    nbrs = cov.neighbours(P)
    for i in range(len(P)):
        # from the second-order neighbours only, and from everyone (what an agent hears over MAVProxy)
        np.testing.assert_array_equal(cov.smoothed_h_gradient_agent(P[i], P[nbrs[i]], softness), G[i])
        np.testing.assert_array_equal(cov.smoothed_h_gradient_agent(P[i], np.delete(P, i, axis=0), softness), G[i])


def test_per_agent_refinement_gradient_needs_its_neighbours():
    cov = COV[("phi2", 0.5)]
    P = random_configuration(SQUARE, 12, seed=3)
    _, G = cov.smoothed_h_gradient(P, 0.05)
    nbrs = cov.neighbours(P)
    changed = 0
    for i in range(len(P)):
        keep = np.setdiff1d(nbrs[i], [nbrs[i][np.argmin(np.linalg.norm(P[nbrs[i]] - P[i], axis=1))]])
        changed += not np.allclose(cov.smoothed_h_gradient_agent(P[i], P[keep], 0.05), G[i])
    assert changed == len(P)
    with pytest.raises(InputError):
        cov.smoothed_h_gradient_agent(P[0], P[1:], 0.0)


def test_neighbours_are_needed_and_local():
    cov = COV[("phi2", 0.5)]
    P = random_configuration(SQUARE, 20, seed=7)
    nbrs = cov.neighbours(P)
    ring = delaunay_neighbours(P)
    U = cov.control(P)
    changed = 0
    for i in range(len(P)):
        # Second-order neighbours lie within the Delaunay 2-ring ...
        two_ring = set(ring[i]).union(*(set(ring[j]) for j in ring[i])) - {i}
        assert set(nbrs[i].tolist()) <= two_ring
        # ... are fewer than everyone ...
        assert len(nbrs[i]) < len(P) - 1
        # ... and dropping the nearest one changes the agent's input.
        keep = np.setdiff1d(nbrs[i], [nbrs[i][np.argmin(np.linalg.norm(P[nbrs[i]] - P[i], axis=1))]])
        changed += not np.allclose(cov.control_agent(P[i], P[keep]), U[i])
    assert changed == len(P)


@pytest.mark.parametrize("name, n", [("phi1", 9), ("phi1", 16), ("phi2", 16), ("phi2", 20)])
def test_default_resolution_agrees_with_brute_force(name, n, brute_force):
    P = random_configuration(SQUARE, n, seed=11)
    ev = COV[(name, 0.5)].evaluate(P)
    Hh, Hg = brute_force(SQUARE, PHI[name], 0.5, P, G=900)
    assert ev.H_h == pytest.approx(Hh, rel=0.002)
    assert ev.H_g == pytest.approx(Hg, rel=0.002)


def test_non_rectangular_region_integrates_exactly(brute_force):
    # A hexagon: the cut boundary pixels are integrated exactly, so with a flat density
    # the total mass equals the polygon area.
    ang = np.linspace(0, 2 * np.pi, 7)[:-1]
    hexagon = Region(np.c_[np.cos(ang), np.sin(ang)] + 1.0)
    flat = GaussianMixture([], np.zeros((0, 2)), [], floor=1.0)
    cov = Coverage(hexagon, flat, 0.6, resolution=40)
    assert cov.total_mass == pytest.approx(hexagon.area, rel=1e-9)
    P = random_configuration(hexagon, 7, seed=1)
    Hh, Hg = brute_force(hexagon, flat, 0.6, P, G=900)
    ev = Coverage(hexagon, flat, 0.6).evaluate(P)
    assert ev.H_h == pytest.approx(Hh, rel=0.005) and ev.H_g == pytest.approx(Hg, rel=0.005)


def test_bad_input():
    cov = COV[("phi1", 0.5)]
    with pytest.raises(InputError, match="at least 2"):
        cov.evaluate([[0.1, 0.1]])
    with pytest.raises(InputError, match="shape"):
        cov.evaluate(np.zeros((3, 3)))
    with pytest.raises(InputError, match="radius"):
        Coverage(SQUARE, PHI["phi1"], 0.0)
    with pytest.raises(InputError, match="gain"):
        cov.control([[0.1, 0.1], [1, 1]], gain=0)
