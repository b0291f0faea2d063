"""The per-vehicle offboard state machine: one story, top to bottom, each step one log line.

It reads like MAVSDK's ``offboard_velocity_ned`` example: connect, wait for a
position, find the camera, arm (after the autopilot's pre-arm checks; a
temporarily rejected arm is retried), take off, stream a position hold, start
offboard; later hold, land, wait for disarm.  Every step has a timeout, and every failure gets its
safe fallback right where it happens:

===========================  ===================================================
step fails                   fallback
===========================  ===================================================
connect / valid position     nothing flew: give up on this vehicle
camera probe (``mavlink``)   nothing flew: :func:`camera_plan` refuses the take-off
arm                          still on the ground: give up on this vehicle
take-off                     land (it may be part-way up)
start velocity control       the backend already held; land
hold                         land (the stream stays at zero until LAND is in)
land                         return to launch (RTL), then wait for disarm
===========================  ===================================================
"""

from __future__ import annotations

import enum
import logging
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from mission.core.clock import Clock, MonotonicClock
from mission.backends.vehicle import Vehicle, VehicleError, VehicleStopped

log = logging.getLogger("mission")


class Step(enum.Enum):
    """Where a vehicle is in the mission (our side, not the autopilot's mode)."""

    IDLE = "idle"
    CONNECTING = "connecting"
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    STARTING_OFFBOARD = "starting_offboard"
    FLYING = "flying"
    HOLDING = "holding"
    LANDING = "landing"
    RETURNING = "returning"
    DONE = "done"  # on the ground, disarmed
    FAILED = "failed"  # gave up; see ``error``
    DROPPED = "dropped"  # link lost mid-flight


@dataclass
class Timeouts:
    """Seconds allowed per step."""

    connect: float = 20.0
    camera: float = 3.0  # the camera probe: PX4 SITL has no camera, so this is how long "none" takes
    arm: float = 30.0  # PX4 needs 10-20 s after boot for the EKF and GPS: the wait for its checks is in here
    takeoff: float = 40.0
    offboard: float = 10.0
    hold: float = 5.0
    land: float = 60.0
    disarm: float = 15.0


@dataclass
class Runner:
    """Drives one :class:`Vehicle` through the mission steps.

    Attributes
    ----------
    vehicle : Vehicle
    altitude : float
        Take-off altitude for this vehicle (metres above its take-off point).
    step : Step
        Current step.
    error : str
        Last failure, if any.
    events : list of str
        Every transition, in order (also logged).
    """

    vehicle: Vehicle
    altitude: float
    timeouts: Timeouts = field(default_factory=Timeouts)
    clock: Clock = field(default_factory=MonotonicClock)
    step: Step = Step.IDLE
    error: str = ""
    events: list[str] = field(default_factory=list)
    offboard_restarts: int = 0
    capture: str = "auto"  # mission.config.CAPTURE_MODES
    camera: bool | None = None  # the camera probe's answer (None: not probed)
    #: region xy where it took off (read on the ground before arming): the supervisor flies it back there
    #: before the landing (mission.core.supervisor, phase RETURNING)
    home_xy: np.ndarray | None = None
    #: the mission's stop request: set while the vehicle is still being waited for, it ends the wait at once
    stop: threading.Event | None = None

    @property
    def name(self) -> str:
        return self.vehicle.name

    def _to(self, step: Step, line: str) -> None:
        self.step = step
        self.events.append(f"{step.value}: {line}")
        log.info("%s: %s", self.name, line)

    def _fail(self, line: str) -> None:
        self.error = line
        self.step = Step.FAILED
        self.events.append(f"failed: {line}")
        log.error("%s: %s", self.name, line)

    @property
    def airborne_under_control(self) -> bool:
        return self.step in (Step.FLYING, Step.HOLDING)

    # -- the launch story -----------------------------------------------------------

    def connect(self) -> bool:
        """Wait for heartbeat and a valid position."""
        self._to(Step.CONNECTING, "waiting for heartbeat and a valid position")
        try:
            self.vehicle.connect(self.timeouts.connect, stop=self.stop)
        except VehicleStopped as exc:
            # asked to stop: not a fault of the vehicle, so said as what it is, not logged as an error
            self.error, self.step = f"not connected: {exc}", Step.FAILED
            self.events.append(f"stopped: {exc}")
            log.info("%s: stopped before it was connected", self.name)
            return False
        except VehicleError as exc:
            self._fail(f"not connected: {exc}")
            return False
        if self.capture != "none":
            self.probe_camera()
        return True

    def probe_camera(self) -> bool:
        """Ask the vehicle whether it has a camera that answers the camera protocol (once, before take-off)."""
        self._to(self.step, "looking for a MAVLink camera")
        try:
            self.camera = bool(self.vehicle.has_camera(self.timeouts.camera))
        except VehicleError as exc:
            log.warning("%s: camera probe failed (%s): treating it as no camera", self.name, exc)
            self.camera = False
        self.events.append(f"{self.step.value}: camera {'found' if self.camera else 'not found'}")
        return self.camera

    def launch(self) -> bool:
        """Arm, take off, then switch to velocity control: :meth:`take_off` then :meth:`start_offboard`.

        Returns True once the vehicle flies under velocity control.  On failure
        the safe fallback has been applied and :attr:`step` is FAILED (or DONE
        if it landed).  A fleet calls the two halves itself, so that every vehicle
        holds in position until the whole fleet is up.
        """
        return self.take_off() and self.start_offboard()

    def take_off(self) -> bool:
        """Arm and take off; the vehicle then holds position (PX4: AUTO.LOITER), step HOLDING."""
        s = self.vehicle.state()
        if s.position is not None and s.position_valid:
            self.home_xy = np.array(s.position, dtype=float)
        self._to(Step.ARMING, "arming")
        try:
            self.vehicle.arm(self.timeouts.arm)
        except VehicleError as exc:
            self._fail(f"arming failed, staying on the ground: {exc}")
            return False

        self._to(Step.TAKING_OFF, f"taking off to {self.altitude:.2f} m")
        try:
            self.vehicle.takeoff(self.altitude, self.timeouts.takeoff)
        except VehicleError as exc:
            self._fail(f"take-off failed: {exc}")
            self.land()
            return False
        self._to(Step.HOLDING, "up, holding position")
        return True

    def start_offboard(self) -> bool:
        """Stream setpoints, switch to velocity control (OFFBOARD); step FLYING."""
        self._to(Step.STARTING_OFFBOARD, "streaming setpoints, switching to velocity control")
        try:
            self.vehicle.start_velocity_control(self.timeouts.offboard)
        except VehicleError as exc:
            self._fail(f"velocity control refused: {exc}")
            self.land()
            return False
        self._to(Step.FLYING, "under velocity control")
        return True

    def restart_velocity_control(self) -> bool:
        """The vehicle left velocity control on its own: put it back once, else hold and land."""
        if self.offboard_restarts >= 1:
            self._to(Step.HOLDING, "left velocity control again: holding, then landing")
            self.hold()
            self.land()
            return False
        self.offboard_restarts += 1
        self._to(Step.STARTING_OFFBOARD, "left velocity control on its own: switching back once")
        try:
            self.vehicle.start_velocity_control(self.timeouts.offboard)
        except VehicleError as exc:
            self._fail(f"could not resume velocity control: {exc}")
            self.land()
            return False
        self._to(Step.FLYING, "under velocity control again")
        return True

    # -- the finish story -------------------------------------------------------------

    def hold(self) -> bool:
        """Stop velocity control into a hold."""
        self._to(Step.HOLDING, "holding position")
        try:
            self.vehicle.hold(self.timeouts.hold)
        except VehicleError as exc:
            self.error = f"hold failed: {exc}"
            log.warning("%s: hold failed (%s): landing instead", self.name, exc)
            return False
        return True

    def land(self) -> bool:
        """Land and wait for disarm; a landing not confirmed is commanded once more where the vehicle is, then
        reported (step FAILED, not landed).

        Never a return to launch from there: PX4's RTL first climbs to its return altitude (one vehicle whose
        touchdown went unconfirmed on PX4 SITL was sent RTL and said "RTL: start return at 546 m"), through
        whatever flies above it, and then comes down over its home among the others landing there.
        """
        last: VehicleError | None = None
        for attempt in (1, 2):
            self._to(Step.LANDING, "landing" if attempt == 1 else "landing not confirmed: landing again, here")
            try:
                self.vehicle.land(self.timeouts.land)
                self._to(Step.LANDING, "landed, waiting for disarm")
                self.vehicle.wait_disarmed(self.timeouts.disarm)
            except VehicleError as exc:
                log.warning("%s: landing not confirmed (%s)%s", self.name, exc,
                            ": landing again where it is" if attempt == 1 else "")
                last = exc
                continue
            self._to(Step.DONE, "on the ground, disarmed")
            return True
        self._fail(f"landing not confirmed after two attempts: {last}")
        return False

    def return_home(self) -> bool:
        """Return to launch (low battery, or a landing that failed), then wait for disarm."""
        self._to(Step.RETURNING, "returning to launch")
        try:
            self.vehicle.return_home(self.timeouts.hold)
            self.vehicle.wait_disarmed(self.timeouts.land + self.timeouts.disarm)
        except VehicleError as exc:
            self._fail(f"return to launch not confirmed: {exc}")
            return False
        self._to(Step.DONE, "home, on the ground, disarmed")
        return True

    def drop(self, why: str) -> None:
        """Link lost: stop commanding the vehicle (its own failsafe takes over)."""
        self.error = why
        self._to(Step.DROPPED, f"dropped: {why}")


@dataclass(frozen=True)
class CameraPlan:
    """Who captures, decided once before take-off from the camera probes and ``--capture``.

    Attributes
    ----------
    capture_with : tuple of str
        Vehicles to trigger at the imaging configuration.
    without : tuple of str
        Vehicles with no camera (never triggered: no retries at a camera that is not there).
    refuse : str
        Non-empty: do not take off (``mavlink`` mode and a vehicle has no camera), and why.
    warning : str
        One line naming the vehicles that will take no images (``auto``), to log once.
    """

    capture_with: tuple[str, ...]
    without: tuple[str, ...]
    refuse: str = ""
    warning: str = ""


def camera_plan(cameras: Mapping[str, bool | None], mode: str) -> CameraPlan:
    """The :class:`CameraPlan` for probe results ``cameras`` (name -> found) under ``mode``.

    Parameters
    ----------
    cameras : mapping of str to bool or None
        Each vehicle's probe answer (None: not probed, counted as no camera).
    mode : {"auto", "mavlink", "none"}
        ``--capture``.

    Examples
    --------
    >>> camera_plan({"sys1": True, "sys2": False}, "auto").warning
    'no MAVLink camera on sys2: it takes no images (--capture auto)'
    >>> camera_plan({"sys1": True, "sys2": False}, "mavlink").refuse
    'no MAVLink camera on sys2 (--capture mavlink): not taking off'
    """
    if mode == "none":
        return CameraPlan((), tuple(cameras))
    have = tuple(n for n, c in cameras.items() if c)
    lack = tuple(n for n, c in cameras.items() if not c)
    if not lack:
        return CameraPlan(have, ())
    names = ", ".join(lack)
    if mode == "mavlink":
        return CameraPlan(have, lack, refuse=f"no MAVLink camera on {names} (--capture mavlink): not taking off")
    if mode != "auto":
        raise ValueError(f"capture mode must be auto, mavlink or none, got {mode!r}")
    return CameraPlan(have, lack, warning=f"no MAVLink camera on {names}: "
                                          f"{'it takes' if len(lack) == 1 else 'they take'} no images (--capture auto)")
