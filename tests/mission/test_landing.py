"""The landing descent on a manual clock: a scripted vehicle follows its altitude setpoint with PX4's lag.

Root cause this covers (PX4 SITL, observer-measured): AUTO.LAND from the 3 m hold drifted vehicles 0.5-0.6 m
off their landing points and brought two of them from 1.8 m to 1.19 m apart, and from 0.5 m, with the land
detector slow on a loaded machine, 0.7-0.86 m (0.82 m apart); in OFFBOARD on position setpoints they stayed
within 0.1-0.3 m.  So the whole landing is flown in OFFBOARD at the held xy (:mod:`mission.landing`).
"""

from __future__ import annotations

import numpy as np
import pytest

from mission.landing import DESCENT, Descent, entry_hold_xy, fly_descent


class SleepyClock:
    """A manual clock whose ``sleep`` moves time (and the scripted vehicle) forward: no real waiting."""

    def __init__(self, on_advance) -> None:
        self.t = 0.0
        self.on_advance = on_advance

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds
        self.on_advance(seconds)


class Climber:
    """Altitude that follows its setpoint with a first-order lag (PX4's z loop, reduced), stopped by the ground;
    a land detector that needs ``detect_s`` on the ground (None: never detects)."""

    def __init__(self, alt: float, lag_s: float = 0.7, detect_s: float | None = 1.5) -> None:
        self.alt, self.sp, self.lag_s, self.detect_s = alt, alt, lag_s, detect_s
        self.setpoints: list[tuple[float, float]] = []
        self.clock: SleepyClock | None = None
        self.on_ground_s = 0.0

    def set_altitude(self, a: float) -> None:
        self.sp = a
        self.setpoints.append((self.clock.now(), a))

    def advance(self, dt: float) -> None:
        self.alt = max(0.0, self.alt + (self.sp - self.alt) * min(1.0, dt / self.lag_s))
        self.on_ground_s = self.on_ground_s + dt if self.alt <= 0.0 else 0.0

    def landed(self) -> bool:
        return self.detect_s is not None and self.on_ground_s >= self.detect_s


def _fly(v: Climber, descent: Descent = DESCENT, start: float = 3.0, timeout: float = 30.0):
    clock = SleepyClock(v.advance)
    v.clock = clock
    done = fly_descent(clock, descent, start, v.set_altitude, lambda: v.alt, timeout)
    return done, clock.t


def test_the_landing_is_flown_on_setpoints_down_to_a_few_centimetres():
    v = Climber(3.0)
    done, t = _fly(v)
    assert done and v.alt <= DESCENT.handover_m  # the land mode only touches down
    # the setpoint came down continuously, never faster than the descent speed (no step the position loop would
    # jump at), and at the crawl speed over the last half metre, towards below the ground
    steps = [(a1 - a0) / (t1 - t0) for (t0, a0), (t1, a1) in zip(v.setpoints, v.setpoints[1:]) if t1 > t0]
    assert min(steps) >= -DESCENT.speed - 1e-9
    low = [(a1 - a0) / (t1 - t0) for (t0, a0), (t1, a1) in zip(v.setpoints, v.setpoints[1:])
           if t1 > t0 and a0 < DESCENT.slow_m - 1e-6]
    assert low and min(low) >= -DESCENT.crawl - 1e-9
    assert t < DESCENT.duration(3.0)


def test_a_vehicle_that_does_not_come_down_is_handed_to_the_land_mode_after_the_slack():
    v = Climber(3.0)
    v.advance = lambda dt: None  # its altitude estimate sits at 3 m
    done, t = _fly(v)
    assert not done
    assert t == pytest.approx(DESCENT.duration(3.0) + DESCENT.slack_s, abs=0.1)
    assert v.setpoints[-1][1] == pytest.approx(DESCENT.floor_m)  # the setpoint stops at the floor


def test_descent_times_out():
    v = Climber(3.0)
    v.advance = lambda dt: None
    done, t = _fly(v, timeout=5.0)
    assert not done and t == pytest.approx(5.0, abs=0.1)


def test_a_vehicle_on_the_ground_needs_no_descent():
    assert not DESCENT.needed(0.05)
    assert not DESCENT.needed(None)
    assert DESCENT.needed(3.0)


def test_offboard_after_the_take_off_holds_the_take_off_point_not_where_the_drift_took_the_vehicle():
    """Root cause (PX4 SITL): after AUTO.TAKEOFF, AUTO.LOITER drifted vehicles 0.5-0.65 m off their own target;
    two neighbours 2 m apart were 0.80 m apart when OFFBOARD began holding them 'here'."""
    homes = np.array([[1.5, 1.5], [3.5, 1.5]])
    drifted = homes + np.array([[0.65, -0.1], [-0.55, 0.0]])  # as measured
    held = np.array([entry_hold_xy(h, d) for h, d in zip(homes, drifted)])
    assert np.linalg.norm(held[0] - held[1]) == pytest.approx(2.0)  # back where the fleet is known to be apart
    # far from its take-off point (flown elsewhere since, or a take-off we did not do): hold where it is
    assert np.allclose(entry_hold_xy(homes[0], homes[0] + [2.0, 0.0]), homes[0] + [2.0, 0.0])
    assert np.allclose(entry_hold_xy(None, homes[1]), homes[1])
    assert entry_hold_xy(homes[0], None) is None
