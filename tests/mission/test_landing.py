"""The landing descent on a manual clock: a scripted vehicle follows its altitude setpoint with PX4's lag.

Root cause this covers (PX4 SITL, observer-measured): AUTO.LAND from the 3 m hold drifted vehicles 0.5-0.6 m
off their landing points and brought two of them from 1.8 m to 1.19 m apart, and from 0.5 m, with the land
detector slow on a loaded machine, 0.7-0.86 m (0.82 m apart); in OFFBOARD on position setpoints they stayed
within 0.1-0.3 m.  So the whole landing is flown in OFFBOARD at the held xy (:mod:`mission.backends.px4.landing`).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from mission.backends.px4.landing import CLIMB, DESCENT, Climb, Descent, entry_hold_xy, fly_climb, fly_descent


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


def test_the_climb_raises_its_setpoint_steadily_from_above_the_ground_to_the_altitude():
    """The take-off is flown in OFFBOARD on setpoints too (AUTO.TAKEOFF holds only zero horizontal velocity:
    0.5-0.7 m of sideways drift in the climb, PX4 SITL and emulator alike)."""
    v = Climber(0.0)
    clock = SleepyClock(v.advance)
    v.clock = clock
    assert fly_climb(clock, CLIMB, 3.0, v.set_altitude, lambda: v.alt, 30.0)
    alts = [a for _, a in v.setpoints]
    assert alts[0] == pytest.approx(CLIMB.start_m) and alts[-1] == pytest.approx(3.0) and max(alts) <= 3.0
    steps = [(a1 - a0) / (t1 - t0) for (t0, a0), (t1, a1) in zip(v.setpoints, v.setpoints[1:]) if t1 > t0]
    assert min(steps) >= 0.0 and max(steps) <= CLIMB.speed + 1e-9
    # the last half metre at the crawl, so the lagging z loop does not overshoot the altitude
    high = [(a1 - a0) / (t1 - t0) for (t0, a0), (t1, a1) in zip(v.setpoints, v.setpoints[1:])
            if t1 > t0 and a0 > 3.0 - CLIMB.slow_m + 1e-6]
    assert high and max(high) <= CLIMB.crawl + 1e-9
    assert clock.t == pytest.approx(CLIMB.duration(3.0), abs=0.1)
    assert Climb(speed=2.0).altitude(3.0, 10.0) == 3.0 and Climb().altitude(0.3, 0.0) == 0.3


def test_a_climb_out_of_time_says_so():
    v = Climber(0.0)
    clock = SleepyClock(v.advance)
    v.clock = clock
    assert not fly_climb(clock, CLIMB, 3.0, v.set_altitude, lambda: v.alt, 1.0)
    assert v.setpoints[-1][1] < 3.0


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


# -- back over the take-off points before the descent (mission.core.supervisor, phase RETURNING) --------------------

sys.path.insert(0, str(Path(__file__).parent))
from test_supervisor import RATE, GoTo, Plant, events, fly, limits  # noqa: E402

from mission.core.outcome import Outcome  # noqa: E402
from mission.core.supervisor import Phase, Supervisor, Tuning  # noqa: E402

HOMES = np.array([[1.5, 1.5], [4.5, 1.5], [1.5, 4.5]])  # the PX4 tests' take-off points, 3 m apart
D_MIN = 1.8  # separation plus margin, as the PX4 mission's filter keeps it


def _closest(log_p) -> float:
    P = np.array(log_p)
    d = np.linalg.norm(P[:, :, None] - P[:, None], axis=3)
    return float(d[:, np.triu_indices(P.shape[1], 1)[0], np.triu_indices(P.shape[1], 1)[1]].min())


def _fly_home(targets, homes=HOMES, seconds=120.0, script=None, seed=3):
    """A lagging, noisy fleet converges on ``targets`` from ``homes``; returns (supervisor, plant, log, true
    positions of every step)."""
    plant = Plant(homes, seed=seed)
    plant.homes = np.asarray(homes, float)
    sup = Supervisor(GoTo(targets), limits(D_MIN), Tuning(rate_hz=RATE))
    trail = []

    def record(t, s, p):
        trail.append(p.p.copy())
        if script is not None:
            script(t, s, p)

    log = fly(sup, plant, seconds=seconds, script=record)
    return sup, plant, log, trail


def test_after_the_capture_every_vehicle_flies_back_over_its_take_off_point_apart():
    """Root cause (PX4 SITL): landed where they held (the converged configuration, 1.8 m of separation plus
    margin), two vehicles in AUTO.LAND's touchdown drifted to 0.82-0.88 m apart against 1 m (2 of 36 flights).
    The take-off points are where the fleet stood apart on the ground: the landing starts over them."""
    targets = np.array([[3.0, 2.4], [4.8, 2.4], [3.0, 4.2]])  # packed at the separation, around the peak
    sup, plant, log, trail = _fly_home(targets)
    ev = events(log)
    assert sup.done and sup.outcome is Outcome.CONVERGED, ev[-5:]
    assert any(e.startswith("returning 3 vehicle(s)") for e in ev), ev
    assert any(e.startswith("return: over the take-off points") for e in ev), ev
    # the captures happened at the converged configuration, which is what the shells report as final
    cap = next(k for k, (_, c) in enumerate(log) if c.capture)
    assert np.allclose(np.array([sup.at_finish[n] for n in plant.names]), targets, atol=0.5)
    assert all(np.linalg.norm(trail[cap][i] - targets[i]) < 0.3 for i in range(3))
    # the landing starts over the take-off points: the last setpoints are the homes, with no feed-forward
    last = {}
    for _, c in log:
        last.update(c.setpoints)
    for i, n in enumerate(plant.names):
        assert np.allclose(last[n].position, HOMES[i]) and not last[n].velocity.any()
        assert np.linalg.norm(plant.p[i] - HOMES[i]) <= Tuning().home_tolerance_m
    # and the way back kept the separation, on the vehicles' true (lagging) positions
    assert _closest(trail[cap:]) >= D_MIN - 0.15, _closest(trail[cap:])


def test_return_paths_that_cross_are_kept_apart_by_the_filter():
    """Two vehicles converged on each other's side of the region go home across each other's way."""
    homes = np.array([[1.0, 3.0], [5.0, 3.0]])
    targets = np.array([[4.2, 3.1], [1.8, 2.9]])
    plant = Plant(homes, pos_noise=0.05, vel_noise=0.05, seed=2)
    plant.homes = homes
    # they get there first without the filter in their way: start them at the targets, converged
    plant.p[:] = targets
    plant.ref[:] = targets
    sup = Supervisor(GoTo(targets), limits(D_MIN), Tuning(rate_hz=RATE))
    trail = []
    log = fly(sup, plant, seconds=120.0, script=lambda t, s, p: trail.append(p.p.copy()))
    ev = events(log)
    assert sup.done and any(e.startswith("returning 2") for e in ev), ev
    assert _closest(trail) >= D_MIN - 0.15, _closest(trail)
    end = next(e for e in ev if e.startswith("return:"))
    assert "over the take-off points" in end, end  # they went round each other
    assert np.allclose(plant.p, homes, atol=Tuning().home_tolerance_m)


def test_a_stop_request_also_returns_before_the_landing_and_a_second_one_changes_nothing():
    sup, plant, log, trail = _fly_home(np.array([[3.0, 2.4], [4.8, 2.4], [3.0, 4.2]]),
                                       script=lambda t, s, p: s.request_stop() if t >= 3.0 else None)
    ev = events(log)
    assert sup.outcome is Outcome.ABORTED and sup.done
    assert any(e.startswith("returning 3") for e in ev) and any(e.startswith("return: over") for e in ev), ev
    assert np.allclose(plant.p, HOMES, atol=Tuning().home_tolerance_m)


def test_a_vehicle_that_holds_outside_offboard_is_not_returned_and_one_without_home_lands_where_it_is():
    targets = np.array([[3.0, 2.4], [4.8, 2.4], [3.0, 4.2]])

    def loiter(t, s, p):
        if s.phase is Phase.SETTLING:
            p.mode["sys2"] = "AUTO.LOITER"  # its hold went to the autopilot's hold mode: no setpoints reach it

    sup, plant, log, trail = _fly_home(targets, script=loiter)
    ev = events(log)
    assert any(e.startswith("returning 2 vehicle(s)") for e in ev), ev
    assert not any("sys2" in c.setpoints for _, c in log[next(k for k, (_, c) in enumerate(log) if c.outcome):])
    # no homes at all (a shell that gives none): the control phase ends as before, nothing to return
    plant = Plant(HOMES, seed=1)
    sup = Supervisor(GoTo(targets), limits(D_MIN), Tuning(rate_hz=RATE))
    log = fly(sup, plant)
    assert sup.done and not any(e.startswith("return") for e in events(log))


def test_a_return_that_cannot_reach_a_home_lands_where_it_is_blocked():
    """A take-off point inside another vehicle's separation (here: fenced out of Q) ends the return, it
    does not hold the landing until the timeout."""
    homes = np.array([[1.5, 1.5], [4.5, 1.5], [1.5, 7.5]])  # the third took off outside the fence
    targets = np.array([[3.0, 2.4], [4.8, 2.4], [3.0, 4.2]])
    plant = Plant(homes[:2].tolist() + [[1.5, 4.5]], seed=4)
    plant.homes = homes
    sup = Supervisor(GoTo(targets), limits(D_MIN), Tuning(rate_hz=RATE))
    log = fly(sup, plant, seconds=150.0)
    ev = events(log)
    end = next(e for e in ev if e.startswith("return:"))
    assert "blocked" in end or "settle" in end or "references on" in end, end
    t_ret = next(t for t, c in log if any(e.text.startswith("returning") for e in c.events))
    assert log[-1][0] - t_ret < 20.0
    assert plant.p[2, 1] < 6.0 + 0.3  # it never left Q for its home


def test_a_heartbeat_read_stale_at_the_outcome_still_returns_that_vehicle():
    """Root cause (PX4 agents on a machine at load 12): the shell stalled, read its own vehicle's heartbeat
    as 3 s old at the step the outcome was decided, and that vehicle landed where it held."""
    targets = np.array([[3.0, 2.4], [4.8, 2.4], [3.0, 4.2]])
    stale = {"done": False}

    def stall(t, s, p):
        if s.phase is Phase.CAPTURING and not stale["done"]:
            stale["done"] = True
            p.silent["sys1"] = t - 3.5  # the next observations say 3.5 s since the last heartbeat ...
        elif stale["done"] and "sys1" in p.silent and s.phase is not Phase.CAPTURING:
            del p.silent["sys1"]  # ... until the shell catches up

    sup, plant, log, trail = _fly_home(targets, script=stall)
    ev = events(log)
    assert stale["done"] and any(e.startswith("returning 3 vehicle(s)") for e in ev), ev
    assert np.linalg.norm(plant.p[0] - HOMES[0]) <= Tuning().home_tolerance_m
