"""The landing descent on a manual clock: a scripted vehicle follows its altitude setpoint with PX4's lag.

Root cause this covers (PX4 SITL, observer-measured): AUTO.LAND from the 3 m hold drifted vehicles 0.5-0.6 m
off their landing points and brought two of them from 1.8 m to 1.19 m apart; in OFFBOARD on position setpoints
they stayed within 0.1-0.3 m.  So the landing is an OFFBOARD descent at the held xy, handed to AUTO.LAND only
near the ground (:mod:`mission.landing`).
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
    """Altitude that follows its setpoint with a first-order lag (PX4's z loop, reduced)."""

    def __init__(self, alt: float, lag_s: float = 0.7, stuck_at: float | None = None) -> None:
        self.alt, self.sp, self.lag_s, self.stuck_at = alt, alt, lag_s, stuck_at
        self.setpoints: list[tuple[float, float]] = []
        self.clock: SleepyClock | None = None

    def set_altitude(self, a: float) -> None:
        self.sp = a
        self.setpoints.append((self.clock.now(), a))

    def advance(self, dt: float) -> None:
        self.alt += (self.sp - self.alt) * min(1.0, dt / self.lag_s)
        if self.stuck_at is not None:
            self.alt = max(self.alt, self.stuck_at)


def _fly(v: Climber, descent: Descent = DESCENT, start: float = 3.0, timeout: float = 20.0):
    clock = SleepyClock(v.advance)
    v.clock = clock
    done = fly_descent(clock, descent, start, v.set_altitude, lambda: v.alt, timeout)
    return done, clock.t


def test_descent_comes_down_at_its_speed_and_hands_over_near_the_ground():
    v = Climber(3.0)
    done, t = _fly(v)
    assert done
    # handed over low (the land mode only does the last half metre), not at the hold altitude
    assert v.alt <= DESCENT.handover_m + DESCENT.reached_m
    # the setpoint never went below the handover altitude (touchdown is the land mode's job) ...
    assert min(a for _, a in v.setpoints) == pytest.approx(DESCENT.handover_m)
    # ... and came down at the descent speed, continuously (no step the position loop would jump at)
    steps = [(a1 - a0) / (t1 - t0) for (t0, a0), (t1, a1) in zip(v.setpoints, v.setpoints[1:]) if t1 > t0]
    assert min(steps) >= -DESCENT.speed - 1e-9
    assert t == pytest.approx(DESCENT.duration(3.0) + 0.7 * 1.5, abs=1.2)  # the schedule plus about the lag


def test_a_vehicle_that_does_not_come_down_is_handed_over_after_the_slack():
    v = Climber(3.0, stuck_at=1.5)  # its altitude estimate sits high
    done, t = _fly(v)
    assert done and v.alt == pytest.approx(1.5)
    assert t == pytest.approx(DESCENT.duration(3.0) + DESCENT.slack_s, abs=0.1)


def test_descent_times_out():
    v = Climber(3.0, stuck_at=2.9)
    done, t = _fly(v, Descent(slack_s=100.0), timeout=5.0)
    assert not done and t == pytest.approx(5.0, abs=0.1)


def test_a_vehicle_already_low_needs_no_descent():
    assert not DESCENT.needed(DESCENT.handover_m + 0.1)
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
