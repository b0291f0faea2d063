"""Take-off and landing on position setpoints, where PX4's own AUTO modes drift.

Take-off: the vehicle is armed on the ground, enters OFFBOARD there on a position setpoint at its take-off
point's xy, and climbs on it (:class:`Climb`), as MAVSDK's offboard examples take off; it holds there until
the whole fleet is up.  Measured on PX4 SITL (SIH, loaded 2-core machine): AUTO.TAKEOFF holds only zero
horizontal velocity, so a vehicle drifted up to 0.7 m sideways in the climb; after it, AUTO.LOITER drifted
0.5-0.65 m off its own target at about 0.3 m/s, and two neighbours whose homes are 2 m apart came within
0.80 m of each other; OFFBOARD on a position setpoint tracks within 0.1-0.3 m.  (:func:`entry_hold_xy` is
for a vehicle that took off in AUTO.TAKEOFF all the same.)

Landing: descend at the held xy to 0.25 m, AUTO.LAND touches down, disarm at once.

Why not the autopilot's land mode: on PX4 SITL (SIH) AUTO.LAND tracks its own horizontal target poorly --
measured from PX4's own POSITION_TARGET_LOCAL_NED against LOCAL_POSITION_NED and SIH's ground truth, vehicles
drifted 0.5-0.6 m off the landing point during a 3 m descent, and two vehicles 1.8 m apart when the descent
started came within 1.19-1.27 m of each other (three flights, both backends), while in OFFBOARD on position
setpoints the same vehicles stayed within 0.1-0.3 m of their setpoints.  Handed to AUTO.LAND at 0.5 m, a
loaded machine's land detector then took 4-12 s and two vehicles drifted 0.7-0.86 m in it (0.82 m apart,
kill drill).  So the landing is flown in OFFBOARD down to 0.25 m: the xy setpoint stays where the vehicle
was held, the altitude setpoint comes down towards below the ground; AUTO.LAND then only touches down (its
land detector; PX4's did not declare landed in OFFBOARD), and the backend disarms as soon as it says landed
(no seconds of estimate wander on the ground).

:class:`Descent` is the schedule (pure); :func:`fly_descent` runs it on an injected clock with the backend's
altitude setter and altitude reading, so tests drive it on a manual clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mission.core.clock import Clock


@dataclass(frozen=True)
class Descent:
    """The altitude schedule of a landing flown on position setpoints, down to touchdown.

    The altitude setpoint comes down at ``speed`` to ``slow_m``, then at ``crawl`` (PX4's MPC_LAND_CRWL)
    towards ``floor_m`` below the take-off point; the vehicle is handed to the autopilot's land mode (touchdown
    detection, disarm) once its measured altitude is below ``handover_m``, or ``slack_s`` after the setpoint
    reached the floor.  PX4's land detector did not declare a vehicle landed in OFFBOARD (three vehicles, 6 s
    on the ground, PX4 SITL), so the last 0.25 m are AUTO.LAND's.

    Attributes
    ----------
    speed : float
        Descent rate of the altitude setpoint above ``slow_m``, m/s (PX4's MPC_LAND_SPEED default, 0.7).
    slow_m, crawl : float
        Below ``slow_m`` (m above the take-off point) the setpoint comes down at ``crawl`` m/s.
    floor_m : float
        Where the setpoint stops, m (negative: below the take-off point).
    handover_m : float
        Measured altitude below which the land mode takes over, m.
    slack_s : float
        Time after the setpoint reached the floor when the land mode takes over anyway.
    period_s : float
        How often the setpoint is lowered.
    """

    speed: float = 0.7
    slow_m: float = 0.5
    crawl: float = 0.3
    floor_m: float = -0.5
    handover_m: float = 0.25
    slack_s: float = 1.0
    period_s: float = 0.05

    def altitude(self, start_alt: float, elapsed: float) -> float:
        """The altitude setpoint ``elapsed`` seconds into a descent that began at ``start_alt``."""
        e = max(elapsed, 0.0)
        fast = max(start_alt - self.slow_m, 0.0) / self.speed
        if e <= fast:
            return start_alt - self.speed * e
        return max(self.floor_m, min(start_alt, self.slow_m) - self.crawl * (e - fast))

    def duration(self, start_alt: float) -> float:
        """Seconds until the setpoint reaches the floor."""
        return (max(start_alt - self.slow_m, 0.0) / self.speed
                + (min(start_alt, self.slow_m) - self.floor_m) / self.crawl)

    def needed(self, measured_alt: float | None) -> bool:
        """Whether a vehicle at ``measured_alt`` is in the air at all (else there is nothing to descend)."""
        return measured_alt is not None and measured_alt > 0.1


def fly_descent(clock: Clock, descent: Descent, start_alt: float, set_altitude: Callable[[float], None],
                measured_altitude: Callable[[], float | None], timeout: float) -> bool:
    """Lower the altitude setpoint on ``descent``'s schedule until the handover: True once the vehicle is below
    the handover altitude, False when the schedule's time plus its slack (or ``timeout``) ran out first; either
    way the land mode takes over.

    Parameters
    ----------
    clock : Clock
    descent : Descent
    start_alt : float
        The altitude setpoint at the start (the vehicle's hold altitude).
    set_altitude : callable
        ``set_altitude(alt)``: the backend's altitude setpoint, metres above the take-off point (the xy
        setpoint is the backend's business: it keeps the held xy).
    measured_altitude : callable
        The vehicle's measured altitude above its take-off point (None: unknown).
    timeout : float
        Seconds allowed.
    """
    t0 = clock.now()
    limit = min(timeout, descent.duration(start_alt) + descent.slack_s)
    while True:
        elapsed = clock.now() - t0
        set_altitude(descent.altitude(start_alt, elapsed))
        alt = measured_altitude()
        if alt is not None and alt <= descent.handover_m:
            return True
        if elapsed >= limit:
            return False
        clock.sleep(descent.period_s)


@dataclass(frozen=True)
class Climb:
    """The altitude schedule of a take-off flown on position setpoints (OFFBOARD from the ground).

    The altitude setpoint starts at ``start_m`` (above the ground, so the position controller asks for lift
    at once), rises at ``speed`` to ``slow_m`` below the mission's altitude, then at ``crawl`` the rest of the
    way, so PX4's lagging z loop does not carry the vehicle past it (at 1 m/s to the end, a MAVSDK vehicle on PX4
    SITL was measured 0.335 m off its altitude, past the 0.3 m the flight holds).

    Attributes
    ----------
    speed : float
        Climb rate of the altitude setpoint, m/s.
    start_m : float
        The first altitude setpoint, m above the take-off point.
    slow_m, crawl : float
        The last ``slow_m`` below the altitude are climbed at ``crawl`` m/s.
    slack_s : float
        Time after the setpoint reached the altitude within which the vehicle must be up (else the take-off's
        own wait judges it).
    period_s : float
        How often the setpoint is raised.
    """

    speed: float = 1.0
    start_m: float = 0.5
    slow_m: float = 0.5
    crawl: float = 0.3
    slack_s: float = 1.0
    period_s: float = 0.05

    def altitude(self, target: float, elapsed: float) -> float:
        """The altitude setpoint ``elapsed`` seconds into a climb to ``target``."""
        e = max(elapsed, 0.0)
        knee = max(target - self.slow_m, self.start_m)
        fast = max(knee - self.start_m, 0.0) / self.speed
        if e <= fast:
            return min(target, self.start_m + self.speed * e)
        return min(target, knee + self.crawl * (e - fast))

    def duration(self, target: float) -> float:
        """Seconds until the setpoint reaches ``target``."""
        knee = max(target - self.slow_m, self.start_m)
        return max(knee - self.start_m, 0.0) / self.speed + max(target - knee, 0.0) / self.crawl


def fly_climb(clock: Clock, climb: Climb, target: float, set_altitude: Callable[[float], None],
              measured_altitude: Callable[[], float | None], timeout: float) -> bool:
    """Raise the altitude setpoint on ``climb``'s schedule to ``target``: True once the setpoint is there
    (the vehicle follows it; the take-off waits for the altitude itself), False if ``timeout`` ran out first.

    Parameters are those of :func:`fly_descent`; ``target`` is the mission's altitude above the take-off point.
    """
    t0 = clock.now()
    while True:
        elapsed = clock.now() - t0
        alt = climb.altitude(target, elapsed)
        set_altitude(alt)
        if alt >= target:
            return True
        if elapsed >= timeout:
            return False
        clock.sleep(climb.period_s)


def entry_hold_xy(takeoff_xy: np.ndarray | None, here: np.ndarray | None, within: float = 1.5) -> np.ndarray | None:
    """Where a vehicle entering OFFBOARD should hold: its take-off point's xy right after our take-off (PX4's
    take-off and AUTO.LOITER carry it 0.4-0.8 m off it, and the take-off points are where the fleet is known
    to be apart), unless it is further than ``within`` from there (then, and without a take-off, ``here``)."""
    if takeoff_xy is None or here is None:
        return None if here is None else np.asarray(here, dtype=float)
    t, h = np.asarray(takeoff_xy, dtype=float), np.asarray(here, dtype=float)
    return t if float(np.linalg.norm(h - t)) < within else h


#: The descent both PX4 backends fly.
DESCENT = Descent()
#: The climb both PX4 backends fly.
CLIMB = Climb()
