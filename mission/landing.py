"""Take-off and landing on position setpoints, where PX4's own AUTO modes drift.

Take-off: the vehicle enters OFFBOARD the moment it is up, on a position setpoint at its take-off point's xy
(:func:`entry_hold_xy`), and holds there until the whole fleet is up.  Measured on PX4 SITL (SIH, loaded
2-core machine): after AUTO.TAKEOFF, AUTO.LOITER drifted 0.5-0.65 m off its own target at about 0.3 m/s, and
two neighbours whose homes are 2 m apart came within 0.80 m of each other; OFFBOARD on a position setpoint
tracks within 0.1-0.3 m.

Landing: descend at the held xy, hand over to the autopilot's land mode near the ground.

Why not the autopilot's land mode from the hold altitude: on PX4 SITL (SIH) AUTO.LAND tracks its own
horizontal target poorly -- measured from PX4's own POSITION_TARGET_LOCAL_NED against LOCAL_POSITION_NED and
SIH's ground truth, vehicles drifted 0.5-0.6 m off the landing point during a 3 m descent, and two vehicles
1.8 m apart when the descent started came within 1.19-1.27 m of each other (three flights, both backends),
while in OFFBOARD on position setpoints the same vehicles stayed within 0.1-0.3 m of their setpoints. So a
landing is flown as an OFFBOARD descent: the xy setpoint stays where the vehicle was when the landing began,
the altitude setpoint comes down at ``speed``, and only at ``handover_m`` above the take-off point does the
autopilot's land mode take over (touchdown, land detection, disarm).

:class:`Descent` is the schedule (pure); :func:`fly_descent` runs it on an injected clock with the backend's
altitude setter and altitude reading, so tests drive it on a manual clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mission.clock import Clock


@dataclass(frozen=True)
class Descent:
    """The altitude schedule of a landing flown on position setpoints.

    Attributes
    ----------
    speed : float
        Descent rate of the altitude setpoint, m/s (PX4's MPC_LAND_SPEED default, 0.7).
    handover_m : float
        Altitude above the take-off point where the autopilot's land mode takes over, m.
    reached_m : float
        The handover happens once the measured altitude is within this of ``handover_m``.
    slack_s : float
        ... or this long after the setpoint reached ``handover_m`` (a vehicle that lags or whose altitude
        estimate sits high is handed over anyway: its land mode ends the landing).
    period_s : float
        How often the setpoint is lowered.
    """

    speed: float = 0.7
    handover_m: float = 0.5
    reached_m: float = 0.15
    slack_s: float = 3.0
    period_s: float = 0.05

    def altitude(self, start_alt: float, elapsed: float) -> float:
        """The altitude setpoint ``elapsed`` seconds into a descent that began at ``start_alt``."""
        return max(self.handover_m, start_alt - self.speed * max(elapsed, 0.0))

    def duration(self, start_alt: float) -> float:
        """Seconds until the setpoint reaches the handover altitude."""
        return max(start_alt - self.handover_m, 0.0) / self.speed

    def handover(self, start_alt: float, elapsed: float, measured_alt: float | None) -> bool:
        """True once the vehicle is low enough (or has had its time) for the land mode to take over."""
        if measured_alt is not None and measured_alt <= self.handover_m + self.reached_m:
            return True
        return elapsed >= self.duration(start_alt) + self.slack_s

    def needed(self, measured_alt: float | None) -> bool:
        """Whether a vehicle at ``measured_alt`` is high enough for a descent on setpoints to be worth flying."""
        return measured_alt is not None and measured_alt > self.handover_m + self.reached_m


def fly_descent(clock: Clock, descent: Descent, start_alt: float, set_altitude: Callable[[float], None],
                measured_altitude: Callable[[], float | None], timeout: float) -> bool:
    """Lower the altitude setpoint on ``descent``'s schedule until the handover (True) or ``timeout`` (False).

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
    while True:
        elapsed = clock.now() - t0
        set_altitude(descent.altitude(start_alt, elapsed))
        if descent.handover(start_alt, elapsed, measured_altitude()):
            return True
        if elapsed >= timeout:
            return False
        clock.sleep(descent.period_s)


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
