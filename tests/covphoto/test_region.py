import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from covphoto import InputError, Region


def test_rectangle_basics(square):
    assert square.diameter == pytest.approx(1.5 * np.sqrt(2))
    assert square.area == pytest.approx(2.25)
    assert square.bounds == (0.0, 0.0, 1.5, 1.5)
    assert square.contains([[0.0, 0.0], [0.75, 0.75], [1.5, 1.6]]).tolist() == [True, True, False]


def test_clockwise_input_is_stored_ccw():
    R = Region([[0, 0], [0, 1], [1, 1], [1, 0]])
    assert R.polygon.exterior.is_ccw
    assert R.area == pytest.approx(1.0)


@pytest.mark.parametrize(
    "verts, words",
    [
        ([[0, 0], [2, 0], [1, 0.2], [2, 2], [0, 2]], "not convex"),
        ([[0, 0], [2, 2], [2, 0], [0, 1]], "not simple"),
        ([[0, 0], [1, 0], [2, 0]], "degenerate"),
        ([[0, 0], [1, 0]], "at least three"),
        ([[0, 0], [1, 0], [np.nan, 1]], "non-finite"),
    ],
)
def test_bad_polygons_are_refused(verts, words):
    with pytest.raises(InputError, match=words):
        Region(verts)


def test_bad_rectangle():
    with pytest.raises(InputError, match="xmin < xmax"):
        Region.rectangle(1, 0, 0, 1)


convex_polygons = st.lists(
    st.tuples(st.floats(-5, 5, allow_nan=False), st.floats(-5, 5, allow_nan=False)), min_size=3, max_size=12
).map(np.array)


def _hull(points):
    try:
        R = Region.from_points(points)
    except InputError:
        return None
    return R if R.area > 1e-3 else None


@settings(max_examples=60, deadline=None)
@given(convex_polygons, st.integers(0, 2**31 - 1))
def test_sample_and_project_properties(points, seed):
    R = _hull(points)
    if R is None:
        return
    S = R.sample(50, np.random.default_rng(seed))
    assert S.shape == (50, 2) and R.contains(S).all()
    # Projection is the identity inside and lands on Q (within tolerance) from outside.
    np.testing.assert_allclose(R.project(S), S)
    far = S * 3.0 + 20.0
    proj = R.project(far)
    assert R.contains(proj, tol=1e-7).all()
    # Nothing in Q is closer to the far point than its projection.
    d_proj = np.linalg.norm(far - proj, axis=1)
    d_samples = np.linalg.norm(far[:, None, :] - S[None, :, :], axis=2).min(axis=1)
    assert (d_proj <= d_samples + 1e-9).all()
    # The diameter is attained by two corners and bounds every pairwise distance.
    assert np.linalg.norm(S[:, None] - S[None], axis=2).max() <= R.diameter + 1e-9
