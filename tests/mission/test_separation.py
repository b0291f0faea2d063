"""The separation record: every breach of d_min or of the fence is found, once per episode, at its worst."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission.core.safety import fence_from_vertices
from mission.core.separation import SeparationRecord

SQUARE = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 6.0], [0.0, 6.0]])


def test_two_vehicles_passing_close_make_one_breach_at_their_closest():
    rec = SeparationRecord(d_min=1.0, fence=fence_from_vertices(SQUARE))
    began = []
    for k, gap in enumerate([2.0, 1.5, 0.9, 0.7, 0.8, 1.2, 2.0]):
        began += rec.sample(0.1 * k, "control", {"sys1": np.array([2.0, 3.0]), "sys2": np.array([2.0 + gap, 3.0])},
                            {"sys1", "sys2"})
    assert [b.distance for b in began] == [pytest.approx(0.9)]  # said once, as it began
    (b,) = rec.all_breaches()
    assert b.kind == "separation" and b.vehicles == ("sys1", "sys2")
    assert b.distance == pytest.approx(0.7) and b.time == pytest.approx(0.3) and b.phase == "control"
    assert rec.min_separation == pytest.approx(0.7)
    assert "sys1 and sys2 0.70 m apart (minimum 1.00 m) at t=0.3 s (control)" in rec.summary()


def test_two_episodes_are_two_breaches_and_a_vehicle_on_the_ground_is_no_obstacle():
    rec = SeparationRecord(d_min=1.0)
    close = {"sys1": np.zeros(2), "sys2": np.array([0.5, 0.0])}
    apart = {"sys1": np.zeros(2), "sys2": np.array([3.0, 0.0])}
    for k, (pos, up) in enumerate([(close, {"sys1", "sys2"}), (apart, {"sys1", "sys2"}), (close, {"sys1"}),
                                   (close, {"sys1", "sys2"})]):
        rec.sample(float(k), "landing" if k == 3 else "take-off", pos, up)
    found = rec.all_breaches()
    assert [(b.time, b.phase) for b in found] == [(0.0, "take-off"), (3.0, "landing")]
    assert "and 1 more" in rec.summary()


def test_a_vehicle_outside_the_fence_tolerance_is_a_breach_inside_it_is_not():
    rec = SeparationRecord(d_min=1.0, fence=fence_from_vertices(SQUARE), fence_tolerance=0.3)
    rec.sample(0.0, "control", {"sys1": np.array([6.2, 3.0])}, {"sys1"})
    assert not rec.breached and rec.max_outside == pytest.approx(0.2)
    rec.sample(1.0, "return", {"sys1": np.array([6.5, 3.0])}, {"sys1"})
    (b,) = rec.all_breaches()
    assert b.kind == "fence" and b.vehicles == ("sys1",) and b.distance == pytest.approx(0.5)
    assert "outside the region" in b.describe()


def test_an_agent_judges_only_pairs_with_its_own_vehicle():
    rec = SeparationRecord(d_min=1.0)
    pos = {"sys1": np.zeros(2), "sys2": np.array([5.0, 0.0]), "sys3": np.array([5.3, 0.0])}
    rec.sample(0.0, "control", pos, set(pos), among={"sys1"})
    assert not rec.breached  # sys2 and sys3 are close: their agents say so, not this one
    assert rec.min_separation == pytest.approx(5.0)


points = st.lists(st.tuples(st.floats(0, 6), st.floats(0, 6)), min_size=2, max_size=6)


@settings(max_examples=200, deadline=None)
@given(st.lists(points, min_size=1, max_size=8), st.floats(0.2, 2.0))
def test_a_breach_is_recorded_exactly_when_some_sample_has_a_pair_closer_than_d_min(frames, d_min):
    rec = SeparationRecord(d_min=d_min)
    closest = float("inf")
    for k, frame in enumerate(frames):
        pos = {f"sys{i}": np.array(p) for i, p in enumerate(frame)}
        rec.sample(float(k), "control", pos, set(pos))
        P = np.array(frame)
        D = np.linalg.norm(P[:, None] - P[None], axis=-1) + np.eye(len(P)) * 1e9
        closest = min(closest, float(D.min()))
    assert rec.min_separation == pytest.approx(closest)
    assert rec.breached == (closest < d_min)
    # each breach is the worst of its episode: never closer than the record's own smallest distance
    assert all(b.distance >= rec.min_separation - 1e-12 for b in rec.all_breaches())


def test_the_fence_is_q_and_the_take_off_points():
    """A launch beside Q is no breach of the fence; with every take-off point inside Q the fence is Q."""
    from mission.core.separation import flight_fence

    A, c = flight_fence(SQUARE, [np.array([3.0, -2.0])])  # a take-off point 2 m south of Q
    inside = lambda p: float(np.max(A @ np.asarray(p, float) - c))  # noqa: E731
    assert inside([3.0, -2.0]) == pytest.approx(0.0, abs=1e-9)  # on the fence's corner
    assert inside([3.0, -1.0]) < 0 and inside([0.0, -1.0]) > 0  # the way in, not the ground beside it
    A2, c2 = flight_fence(SQUARE, [np.array([1.0, 1.0]), np.array([5.0, 5.0])])
    rec = SeparationRecord(d_min=1.0, fence=(A2, c2), fence_tolerance=0.3)
    rec.sample(0.0, "control", {"sys1": np.array([6.2, 3.0]), "sys2": np.array([-0.5, 3.0])}, {"sys1", "sys2"})
    assert rec.max_outside == pytest.approx(0.5)
    assert [(b.kind, b.vehicles) for b in rec.all_breaches()] == [("fence", ("sys2",))]
