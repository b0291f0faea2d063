"""The observer's arithmetic on scripted tracks (no PX4, no sockets): what counts as flight, Q and altitude."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from observer import Track, measure_tracks  # noqa: E402

from covphoto.geodesy import enu_to_geodetic  # noqa: E402

ORIGIN = (47.0, 8.0, 400.0)
SQUARE = np.array([[0, 0], [6, 0], [6, 6], [0, 6]])
T = np.arange(0.0, 10.0, 0.1)
MODES = [(0.0, "AUTO.LOITER", False), (3.0, "OFFBOARD", True), (8.0, "AUTO.LAND", True), (9.0, "AUTO.LOITER", False)]


def track(sysid: int, east, north=lambda t: 1.0, up=lambda t: 0.0 if t < 3 else 3.0) -> Track:
    tr = Track(sysid, t=list(T), modes=list(MODES))
    for t in T:
        lat, lon, alt = enu_to_geodetic(np.array([east(t), north(t), up(t)]), ORIGIN)
        tr.lla.append((float(lat), float(lon), float(alt)))
        tr.vz.append(-(up(t + 0.05) - up(t - 0.05)) / 0.1)
    return tr


def test_separation_counts_only_in_flight_and_is_measured_at_the_same_moment():
    # 0.5 m apart on the ground before arming and after disarming (not flight); in flight 2 m apart east and
    # 1 m north, both moving north: the distance at one moment is sqrt(5), whatever the paths' closeness
    a = track(1, lambda t: 1.0, north=lambda t: 1.0 + 0.5 * t)
    b = track(2, lambda t: 1.5 if t < 3 or t >= 9.5 else 3.0, north=lambda t: 1.0 + 0.5 * max(t - 2.0, 0.0))
    m = measure_tracks([a, b], ORIGIN, SQUARE, 3.0)
    assert abs(m.min_separation - np.hypot(2.0, 1.0)) < 0.02, m
    assert m.max_outside == 0.0 and m.max_altitude_error < 1e-3
    assert abs(m.offboard_s - 2 * 5.0) < 0.2


def test_outside_q_and_altitude_error_are_the_worst_seen_in_flight():
    # 0.4 m out in flight; 0.9 m out on the ground after disarming (its estimate wanders there) does not count
    a = track(1, lambda t: 6.4 if 5.0 <= t < 5.5 else (6.9 if t >= 9.5 else 5.0), up=lambda t: 0.0 if t < 3 else 3.0 + (0.25 if t > 6 else 0))
    b = track(2, lambda t: 1.0)
    m = measure_tracks([a, b], ORIGIN, SQUARE, 3.0)
    assert abs(m.max_outside - 0.4) < 0.01
    assert abs(m.max_altitude_error - 0.25) < 0.01


def test_altitude_error_is_measured_from_all_in_offboard_to_where_the_landing_descent_begins():
    # in OFFBOARD: 0.2 m high at t 4-5 (counted), then from t 6 a 0.7 m/s descent (the landing, not counted);
    # before t 3.5 the other vehicle is not in OFFBOARD yet: 0.6 m low there is the end of the climb
    a = track(1, lambda t: 2.0, up=lambda t: 0.0 if t < 3 else (2.4 if t < 3.5 else 3.2 if 4 <= t < 5 else
                                                                 (3.0 if t < 6 else max(0.5, 3.0 - 0.7 * (t - 6)))))
    b = track(2, lambda t: 5.0)
    b.modes = [(0.0, "AUTO.LOITER", False), (3.0, "AUTO.LOITER", True), (3.5, "OFFBOARD", True),
               (8.0, "AUTO.LAND", True), (9.0, "AUTO.LOITER", False)]
    m = measure_tracks([a, b], ORIGIN, SQUARE, 3.0)
    assert abs(m.max_altitude_error - 0.2) < 0.01, m


def test_the_separation_outside_the_touchdowns_leaves_out_only_moments_both_are_in_auto_land():
    # 2 m apart in OFFBOARD; 0.5 m apart while both are in AUTO.LAND (t 8.5-9); the tracks' modes: AUTO.LAND 8-9
    a = track(1, lambda t: 1.0)
    b = track(2, lambda t: 1.5 if 8.5 <= t < 9.0 else 3.0)
    m = measure_tracks([a, b], ORIGIN, SQUARE, 3.0)
    assert abs(m.min_separation - 0.5) < 0.02 and abs(m.min_separation_not_landing - 2.0) < 0.02, m
    b.modes = [(0.0, "AUTO.LOITER", False), (3.0, "OFFBOARD", True), (9.0, "AUTO.LAND", True),
               (9.5, "AUTO.LOITER", False)]  # b still in OFFBOARD then: that counts
    assert abs(measure_tracks([a, b], ORIGIN, SQUARE, 3.0).min_separation_not_landing - 0.5) < 0.02


def test_altitude_error_stops_where_the_coverage_phase_ended_when_that_is_known():
    # 3.4 m from t = 6 s on (the return over the take-off points, after the fleet converged at t = 5.5 s)
    a = track(1, lambda t: 1.0, up=lambda t: 0.0 if t < 3 else (3.4 if t >= 6 else 3.1))
    b = track(2, lambda t: 4.0)
    assert abs(measure_tracks([a, b], ORIGIN, SQUARE, 3.0).max_altitude_error - 0.4) < 0.01
    assert abs(measure_tracks([a, b], ORIGIN, SQUARE, 3.0, coverage_until=5.5).max_altitude_error - 0.1) < 0.01


def test_px4_saying_its_sensors_failed_is_kept_per_vehicle():
    """STATUSTEXT on the GCS link, as PX4 sends it (packed by pymavlink), through the observer's own parser."""
    import threading

    from pymavlink.dialects.v20 import common as mavlink

    from observer import Observer

    obs = Observer.__new__(Observer)  # its parser and bookkeeping, without the socket and thread
    obs.tracks, obs._lock = {}, threading.Lock()
    mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    rx = mavlink.MAVLink(None)
    for text in (b"Takeoff detected", b"Preflight Fail: No valid data from Baro 0", b"Landing detected"):
        (m,) = rx.parse_buffer(mav.statustext_encode(6, text).pack(mav))
        obs._take(m, ("127.0.0.1", 18571), 1.0)
    assert obs.sensor_faults() == {2: ["Preflight Fail: No valid data from Baro 0"]}
