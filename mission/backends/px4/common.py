"""What both PX4 backends do the same way: one flight logic, two ways of talking to PX4.

The pymavlink backend (``mavlink/vehicle.py``) and the MAVSDK one (``mavsdk/vehicle.py``) fly PX4 alike: the
same telemetry snapshot, the same frame (:class:`~mission.backends.frame.LocalFrame`), the same arming retry,
take-off check, OFFBOARD entry on a position setpoint, hold, descent and landing (``landing.py``), the same
camera bookkeeping.  :class:`Px4Vehicle` is that logic, written once; a backend subclasses it and fills in
the hooks (the methods marked abstract here) with what sends a command or a setpoint through its library.

A backend's telemetry handlers fold what they hear into the snapshot with the ``_fold_*`` methods, holding
``_lock``; :meth:`Px4Vehicle._snapshot` turns it into a :class:`~mission.backends.vehicle.VehicleState`.

Position uncertainty (``VehicleState.position_accuracy``): each backend folds the horizontal accuracies it hears,
named by their source (:meth:`Px4Vehicle._fold_accuracy`); PX4's own ESTIMATOR_STATUS.pos_horiz_accuracy is used
while it is heard (PX4 sends it at 1 Hz), else the latest of any other source (ODOMETRY's pose covariance).  The
scatter of the positions on the ground (``position_scatter``) is kept where the local position is folded.
"""

from __future__ import annotations

import abc
import collections
import logging
import threading

import numpy as np

from mission.core.clock import Clock, MonotonicClock, wait_until
from mission.backends.frame import LocalFrame, geodetic_to_enu, ned_to_region
from mission.backends.px4.landing import CLIMB, DESCENT, entry_hold_xy, fly_climb, fly_descent
from mission.backends.vehicle import (CaptureRecord, CommandDenied, GeoPoint, Phase, PositionScatter, Vehicle,
                                      VehicleError, VehicleState, VehicleTimeout, as_velocity, unix_time)

log = logging.getLogger(__name__)

CAMERA_COMPONENT = 100  # MAV_COMP_ID_CAMERA
TAKEOFF_TOLERANCE_M = 0.2  # PX4 ends its take-off within NAV_MC_ALT_RAD; its z estimate is noisy by ~0.1 m
HOME_FALLBACK_S = 3.0  # wait this long for GPS_GLOBAL_ORIGIN before tying the frame through HOME_POSITION
ARM_RETRY_S = 1.0  # pause between arming attempts that PX4 refused for now
OFFBOARD_RETRY_S = 0.5  # pause between OFFBOARD switches that PX4 refused
OFFBOARD_WARMUP_S = 1.2  # PX4 accepts OFFBOARD only after > 1 s of setpoints at > 2 Hz
#: The sources of a horizontal accuracy: PX4's ESTIMATOR_STATUS (preferred) and ODOMETRY's pose covariance.
ACCURACY_ESTIMATOR = "ESTIMATOR_STATUS"
ACCURACY_ODOMETRY = "ODOMETRY"
ACCURACY_FRESH_S = 3.0  # ESTIMATOR_STATUS (PX4: 1 Hz onboard, 0.5 Hz normal) is preferred while this recent


def phase_of(mode: str, armed: bool, landed_state: int | None) -> Phase:
    """Backend-neutral phase from the PX4 mode and EXTENDED_SYS_STATE.landed_state (1 on the ground,
    2 in the air, 3 taking off, 4 landing; None unknown)."""
    on_ground = landed_state == 1 or (landed_state is None and not armed)
    if mode == "AUTO.LAND" and not on_ground:
        return Phase.LANDING
    if mode == "AUTO.RTL" and not on_ground:
        return Phase.RETURNING
    if on_ground:
        return Phase.ON_GROUND
    if mode == "AUTO.TAKEOFF" or landed_state == 3:
        return Phase.TAKING_OFF
    if landed_state == 4:
        return Phase.LANDING
    if mode == "OFFBOARD":
        return Phase.VELOCITY
    if mode in ("AUTO.LOITER", "POSCTL"):
        return Phase.HOLDING
    return Phase.IN_AIR


class Px4Vehicle(LocalFrame, Vehicle):
    """A PX4 vehicle (one system id): the flight logic both PX4 backends share.

    Parameters
    ----------
    system_id : int
        Its MAVLink system id (PX4 SITL instance i has i + 1).
    name : str, optional
        Label (default ``sysK``).
    origin : GeoPoint, optional
        Fleet origin of the region frame; until set, the vehicle's own home is used, so that its position is
        already valid for a fleet that takes its origin from the first vehicle's home.
    home_offset : tuple of float, optional
        Configured region-frame (x, y) of the vehicle's local NED origin; used instead of PX4's origin
        (indoor flight, no GPS).
    clock : Clock, optional
        Every wait and stamp of the vehicle (default the real clock).
    """

    #: The refusal of an arm that is worth another attempt (pymavlink: TEMPORARILY_REJECTED; MAVSDK reports
    #: PX4's TEMPORARILY_REJECTED as COMMAND_DENIED)
    arm_refusal: type[CommandDenied] = CommandDenied
    #: Climb in OFFBOARD at the take-off point (True), or with PX4's AUTO.TAKEOFF (False): see :meth:`takeoff`
    climb_in_offboard: bool = True

    def __init__(self, system_id: int, *, name: str | None = None, origin: GeoPoint | None = None,
                 home_offset: tuple[float, float] | None = None, clock: Clock | None = None) -> None:
        self.system_id = system_id
        self._name = name or f"sys{system_id}"
        self.origin = origin
        self.home_offset = home_offset
        self.clock = clock or MonotonicClock()
        self._lock = threading.Lock()
        self._armed = False
        self._mode = "UNKNOWN"
        self._local: tuple[float, float, float, float, float] | None = None  # x y z vx vy (NED)
        self._home: GeoPoint | None = None
        self._home_local: tuple[float, float, float] | None = None
        self._first_home: tuple[GeoPoint, tuple[float, float, float]] | None = None
        self._local_origin: GeoPoint | None = None  # GPS_GLOBAL_ORIGIN: where local NED (0, 0, 0) is
        self._home_fallback = False
        self._offset_cache: np.ndarray | None = None
        self._z_ground: float | None = None  # local z of the take-off point (on the ground; frozen when armed)
        self._z_target: float | None = None  # local z the setpoints hold (take-off point - take-off altitude)
        self._takeoff_xy: np.ndarray | None = None  # region xy of our last take-off, until OFFBOARD holds it
        self._battery: float | None = None
        self._ready: bool | None = None
        self._camera: bool | None = None
        self._camera_warned = False
        self._texts: collections.deque[str] = collections.deque(maxlen=20)
        self._captures: dict[int, CaptureRecord] = {}
        self._accuracy: dict[str, tuple[float, float]] = {}  # source -> (horizontal accuracy m, time heard)
        self._scatter = PositionScatter()

    @property
    def name(self) -> str:
        return self._name

    # -- telemetry (the fold methods: the caller holds the lock) ----------------------------------

    def _fold_local(self, x: float, y: float, z: float, vx: float, vy: float, on_ground: bool, now: float) -> None:
        """The latest local NED position and velocity; on the ground and disarmed, z is the take-off point.
        On the ground each position also goes into the scatter's ring, which is emptied in the air."""
        self._local = (x, y, z, vx, vy)
        if on_ground:
            self._scatter.add(now, x, y)
            if not self._armed:
                self._z_ground = z  # the take-off point, until arming freezes it
        else:
            self._scatter.clear()

    def _fold_accuracy(self, source: str, accuracy: float | None, now: float) -> None:
        """A horizontal accuracy (radial RMS, m) from ``source`` (``ACCURACY_*``); None: not known, ignored."""
        if accuracy is not None:
            self._accuracy[source] = (accuracy, now)

    def _position_accuracy(self, now: float) -> float | None:
        """ESTIMATOR_STATUS's accuracy while it is heard, else the latest of any source; None before any."""
        own = self._accuracy.get(ACCURACY_ESTIMATOR)
        if own is not None and now - own[1] <= ACCURACY_FRESH_S:
            return own[0]
        return max(self._accuracy.values(), key=lambda a: a[1])[0] if self._accuracy else None

    def _fold_home(self, home: GeoPoint, local: tuple[float, float, float]) -> None:
        self._home = home
        self._home_local = local
        if self._first_home is None:
            self._first_home = (home, local)

    def _fold_origin(self, origin: GeoPoint) -> None:
        """PX4's EKF origin (GPS_GLOBAL_ORIGIN); a moved one re-ties the frame."""
        if self._local_origin is not None and origin != self._local_origin:
            log.warning("%s: EKF origin moved (GPS_GLOBAL_ORIGIN %s -> %s): re-tying the frame",
                        self._name, self._local_origin, origin)
        if origin != self._local_origin:
            self._local_origin = origin
            self._offset_cache = None

    def _fold_text(self, text: str) -> None:
        self._texts.append(text)
        log.info("%s: autopilot says %r", self._name, text)

    def _capture_record(self, index: int, ok: bool, utc_s: float | None, geo: GeoPoint,
                        relative_alt: float | None, quaternion: tuple[float, float, float, float] | None,
                        file_url: str) -> CaptureRecord:
        """A capture report, its geotag mapped into the region frame (the vehicle's home before an origin)."""
        pos = None
        if self.origin is not None or self._home is not None:
            e, n, _ = geodetic_to_enu(geo.lat, geo.lon, geo.alt, self.origin or self._home)
            pos = (float(e), float(n))
        return CaptureRecord(vehicle=self._name, index=int(index), ok=ok,
                             time=utc_s if utc_s else unix_time(self.clock), geo=geo, relative_alt=relative_alt,
                             position=pos, quaternion=quaternion, file_url=file_url)

    def _snapshot(self, now: float, *, connected: bool, age: float, landed_state: int | None,
                  lost: bool) -> VehicleState:
        """The state of what was folded (caller holds the lock); ``landed_state`` as :func:`phase_of`'s."""
        pos = alt = vel = None
        off = self._offset()
        if self._local is not None and off is not None:
            x, y, z, vx, vy = self._local
            e, n, _ = ned_to_region(x, y, z)
            pos = np.array([e + off[0], n + off[1]])
            alt = self._altitude(z)
            vel = np.array([vy, vx])
        return VehicleState(
            name=self._name, connected=connected, heartbeat_age=age, armed=self._armed, mode=self._mode,
            phase=Phase.LOST if lost else phase_of(self._mode, self._armed, landed_state),
            landed=landed_state == 1 if landed_state is not None else not self._armed,
            position=pos, altitude=alt, velocity=vel, battery=self._battery, home=self._home, time=now,
            messages=tuple(self._texts), ready_to_arm=self._ready, camera=self._camera,
            local_origin=self._local_origin, position_accuracy=self._position_accuracy(now),
            position_scatter=self._scatter.value(now),
        )

    def _tie_through_home(self, why: str) -> None:
        """No EKF origin came: tie the frame through the first home position."""
        log.warning("%s: %s: tying the frame through the first HOME_POSITION", self._name, why)
        with self._lock:
            self._home_fallback = True

    def _log_position_valid(self) -> None:
        s = self.state()
        log.info("%s: position valid at %s (frame tied %s)", self._name, np.round(s.position, 3).tolist(),
                 "by configuration" if self.home_offset is not None else
                 "through GPS_GLOBAL_ORIGIN" if s.local_origin is not None else "through HOME_POSITION")

    # -- the backend's hooks ----------------------------------------------------------------------

    @abc.abstractmethod
    def _arm_once(self, left: float) -> None:
        """Send one arm command and wait for its answer (``left``: seconds left of the arm's timeout)."""

    @abc.abstractmethod
    def _restore_mode(self, mode: str) -> None:
        """Put back ``mode`` if a refused arm left the vehicle in another one."""

    @abc.abstractmethod
    def disarm(self, timeout: float) -> None:
        """Disarm (only on the ground)."""

    @abc.abstractmethod
    def _command_takeoff(self, altitude: float, here: np.ndarray | None, timeout: float) -> None:
        """Command the take-off to ``altitude`` from ``here`` (region xy, None if unknown)."""

    @abc.abstractmethod
    def _prime_offboard(self, xy: np.ndarray | None) -> None:
        """Stream the position setpoint ``xy`` (None: no position yet) long enough for PX4 to take OFFBOARD."""

    @abc.abstractmethod
    def _offboard_once(self, left: float) -> None:
        """One switch to OFFBOARD (``left``: seconds left); raises the autopilot's refusal or a timeout."""

    @abc.abstractmethod
    def _fallback_hold(self) -> None:
        """Where OFFBOARD could not be started: hold in the autopilot's own mode, stop streaming; never raises."""

    @abc.abstractmethod
    def _in_our_offboard(self) -> bool:
        """In OFFBOARD under our own setpoints (nothing changed)."""

    @abc.abstractmethod
    def _hold_in_offboard(self) -> bool:
        """In OFFBOARD under our stream: hold on the latest position setpoint, zero feed-forward (True)."""

    @abc.abstractmethod
    def _held_xy(self, here: np.ndarray) -> np.ndarray:
        """Region xy the latest position setpoint holds (``here`` where there is none)."""

    @abc.abstractmethod
    def _loiter(self, timeout: float) -> None:
        """Leave OFFBOARD into AUTO.LOITER (or stay there), then stop the stream."""

    @abc.abstractmethod
    def _command_land(self, timeout: float) -> None:
        """Hand the vehicle to PX4's AUTO.LAND (our setpoint stream ends)."""

    @abc.abstractmethod
    def _probe_camera(self, timeout: float) -> bool | None:
        """Ask for a camera for up to ``timeout`` s: found or not (None: cannot ask yet, not connected)."""

    @abc.abstractmethod
    def _send_capture(self) -> None:
        """Ask the camera for one image (non-blocking)."""

    # -- flight -------------------------------------------------------------------------------------

    def arm(self, timeout: float) -> None:
        """Wait for PX4's pre-arm checks, then arm; retry a refused arm after a pause.

        PX4 rejects ARM for a while after boot (EKF, GPS fix) and says so in its health (SYS_STATUS health
        bit MAV_SYS_STATUS_PREARM_CHECK, MAVSDK's ``is_armable``).  A rejected attempt must not leave the
        vehicle in another mode: the mode it had before is put back before the next attempt.
        """
        deadline = self.clock.now() + timeout
        if self.state().ready_to_arm is False:
            log.info("%s: waiting for the pre-arm checks (EKF, GPS)", self._name)
            if not wait_until(self.clock, lambda: self.state().ready_to_arm is not False, timeout):
                raise VehicleTimeout(f"{self._name}: pre-arm checks not passed in {timeout:g} s "
                                     f"({'; '.join(self.state().messages[-3:]) or 'no reason given'})")
        mode = self.state().mode
        attempt = 0
        while True:
            attempt += 1
            try:
                self._arm_once(deadline - self.clock.now())
                break
            except self.arm_refusal as exc:
                if self.clock.now() + ARM_RETRY_S >= deadline:
                    raise self.arm_refusal(f"{exc} ({attempt} attempts in {timeout:g} s)") from None
                log.info("%s: arming refused (attempt %d): retrying in %g s", self._name, attempt, ARM_RETRY_S)
                self._restore_mode(mode)
                self.clock.sleep(ARM_RETRY_S)
        if not wait_until(self.clock, lambda: self.state().armed, max(0.5, deadline - self.clock.now())):
            raise VehicleTimeout(f"{self._name}: not armed after {timeout:g} s")
        with self._lock:
            z0 = self._z_ground
        log.info("%s: armed (take-off point at local z %s)", self._name, None if z0 is None else round(z0, 3))

    def takeoff(self, altitude: float, timeout: float) -> None:
        """Take off to ``altitude`` above the take-off point; done when the vehicle's own altitude above
        that point (local z) is within ``TAKEOFF_TOLERANCE_M`` and PX4 says it is in the air.

        With :attr:`climb_in_offboard` (the default) the climb is flown in OFFBOARD on a position setpoint at
        the take-off point's xy, its altitude raised on :data:`~mission.backends.px4.landing.CLIMB`'s
        schedule (PX4's AUTO.TAKEOFF holds only zero horizontal velocity: 0.5-0.7 m of sideways drift
        measured, both on PX4 SITL and in the emulator); otherwise PX4's AUTO.TAKEOFF, then its hold.
        """
        with self._lock:
            z0 = self._z_ground if self._z_ground is not None else (self._local[2] if self._local else 0.0)
            self._z_target = z0 - altitude
        here = self.state().position
        with self._lock:  # OFFBOARD after the take-off holds this xy (start_velocity_control)
            self._takeoff_xy = None if here is None else np.array(here, dtype=float)
        if self.climb_in_offboard and here is not None:
            self._climb_in_offboard(altitude, np.array(here, dtype=float), timeout)
        else:
            self._command_takeoff(altitude, here, timeout)

        def up() -> bool:
            s = self.state()
            return ((s.altitude or 0.0) >= altitude - TAKEOFF_TOLERANCE_M and not s.landed
                    and s.phase in (Phase.HOLDING, Phase.IN_AIR, Phase.VELOCITY))

        if not wait_until(self.clock, up, timeout):
            s = self.state()
            raise VehicleTimeout(f"{self._name}: take-off to {altitude:g} m not done in {timeout:g} s "
                                 f"(altitude {s.altitude}, mode {s.mode})")

    def _climb_in_offboard(self, altitude: float, xy: np.ndarray, timeout: float) -> None:
        """Enter OFFBOARD on the ground (armed) at ``xy`` and raise the altitude setpoint to ``altitude``;
        the xy setpoint stays, so the separation the take-off points have is the one the climb keeps."""
        deadline = self.clock.now() + timeout
        self._aim_altitude(CLIMB.start_m)
        self._enter_offboard(xy, timeout)
        fly_climb(self.clock, CLIMB, altitude, lambda alt: self._descend_to(alt, xy),
                  lambda: self.state().altitude, max(0.0, deadline - self.clock.now()))

    # -- velocity control ---------------------------------------------------------------------------

    def _z_setpoint(self) -> float:
        """The local z every setpoint holds (caller holds the lock): the take-off altitude; a vehicle that
        never took off through us holds the altitude it has."""
        if self._z_target is None:
            self._z_target = self._local[2] if self._local is not None else 0.0
        return self._z_target

    def _region_to_ned(self, p: np.ndarray | None) -> tuple[float, float] | None:
        """Local NED (north, east) of region xy ``p``; None without a position or before the frame is tied."""
        if p is None:
            return None
        p = np.asarray(p, dtype=float).reshape(2)
        with self._lock:
            off = self._offset()
        if off is None or not np.all(np.isfinite(p)):
            return None
        return float(p[1] - off[1]), float(p[0] - off[0])  # region (x east, y north) -> local (n, e)

    def set_velocity(self, velocity: np.ndarray) -> None:
        self.set_setpoint(None, as_velocity(velocity))

    def _hold_here(self) -> None:
        """Setpoint: stay where the vehicle is now (position, zero feed-forward), altitude held."""
        self.set_setpoint(self.state().position, np.zeros(2))

    def start_velocity_control(self, timeout: float) -> None:
        if self._in_our_offboard():  # climbed in OFFBOARD: already holding the take-off point
            with self._lock:
                self._takeoff_xy = None
            return
        # Enter OFFBOARD on a position setpoint, not on zero velocity (which drifts on PX4): the take-off point's
        # xy right after our take-off (PX4's take-off and AUTO.LOITER swing 0.4-0.8 m off it), else here
        with self._lock:
            xy, self._takeoff_xy = self._takeoff_xy, None
        self._enter_offboard(entry_hold_xy(xy, self.state().position), timeout)

    def _enter_offboard(self, xy: np.ndarray | None, timeout: float) -> None:
        """Stream the position setpoint ``xy`` and switch to OFFBOARD, retrying a refusal until ``timeout``;
        where it cannot be started, the autopilot's own hold (and VehicleError)."""
        self._prime_offboard(xy)
        deadline = self.clock.now() + timeout
        attempt = 0
        while True:
            attempt += 1
            try:
                self._offboard_once(deadline - self.clock.now())
                return
            except VehicleError as exc:
                if self.clock.now() >= deadline:
                    self._fallback_hold()
                    raise VehicleError(f"{self._name}: velocity control not started after {attempt} attempts: "
                                       f"{exc}") from None
                log.info("%s: OFFBOARD refused (attempt %d: %s), retrying", self._name, attempt, exc)
                if not isinstance(exc, VehicleTimeout):  # a timeout has waited already
                    self.clock.sleep(OFFBOARD_RETRY_S)

    def stop_velocity_control(self, timeout: float) -> None:
        self._loiter(timeout)

    def hold(self, timeout: float) -> None:
        """Hold position.  In OFFBOARD: on the latest position setpoint (the supervisor's reference), staying in
        OFFBOARD -- AUTO.LOITER brakes to a point ahead of a moving vehicle (1.8 m apart became 1.44 m on PX4
        SITL) and tracks worse than OFFBOARD does; the stream goes on until the landing.  Otherwise AUTO.LOITER."""
        if not self._hold_in_offboard():
            self._loiter(timeout)

    # -- landing ------------------------------------------------------------------------------------

    def _descend_to(self, altitude: float, xy: np.ndarray) -> None:
        """The descent's altitude setpoint at the held ``xy`` (a stream of ours sends the new z by itself)."""
        self._aim_altitude(altitude)

    def _descend(self, timeout: float) -> None:
        """Descend in OFFBOARD at the held xy to the handover altitude (:mod:`mission.backends.px4.landing`:
        PX4's AUTO.LAND drifts 0.5-0.9 m); AUTO.LAND then touches down.

        Only for a vehicle we hold in OFFBOARD: one that left OFFBOARD (a failsafe, the pilot, a take-off that
        failed) is not put back into it; AUTO.LAND does its whole landing.
        """
        s = self.state()
        if not DESCENT.needed(s.altitude) or s.position is None or s.landed or not self._hold_in_offboard():
            return
        xy = np.array(self._held_xy(s.position), dtype=float)
        log.info("%s: descending in OFFBOARD from %.1f m at [%.2f, %.2f], holding xy [%.2f, %.2f]", self._name,
                 s.altitude, *s.position, *xy)
        with self._lock:
            start = self._altitude(self._z_target) if self._z_target is not None else s.altitude
        if not fly_descent(self.clock, DESCENT, start, lambda alt: self._descend_to(alt, xy),
                           lambda: self.state().altitude, timeout):
            log.info("%s: altitude %s at the end of the descent: AUTO.LAND from here", self._name,
                     self.state().altitude)

    def land(self, timeout: float) -> None:
        self._descend(min(timeout, 30.0))
        self._hold_here()
        self._command_land(timeout)
        if not wait_until(self.clock, lambda: self.state().landed, timeout):
            raise VehicleTimeout(f"{self._name}: not landed after {timeout:g} s")
        try:  # on the ground: disarm now rather than after COM_DISARM_LAND of estimate wander
            self.disarm(3.0)
        except VehicleError as exc:
            log.info("%s: disarm after touchdown not taken (%s): PX4 disarms by itself", self._name, exc)

    def wait_disarmed(self, timeout: float) -> None:
        if not wait_until(self.clock, lambda: not self.state().armed, timeout):
            raise VehicleTimeout(f"{self._name}: still armed after {timeout:g} s")

    # -- camera -------------------------------------------------------------------------------------

    def has_camera(self, timeout: float) -> bool:
        """Probe for a MAVLink camera once (up to ``timeout``); the answer is kept."""
        if self._camera is not None:
            return self._camera
        found = self._probe_camera(timeout)
        if found is None:
            return False
        with self._lock:
            self._camera = found
        log.info("%s: %s", self._name, "MAVLink camera found" if found
                 else f"no MAVLink camera answered in {timeout:g} s")
        return found

    def trigger_capture(self) -> None:
        if self._camera is False:  # probed: nothing answers; do not send into the void
            if not self._camera_warned:
                self._camera_warned = True
                log.warning("%s: no MAVLink camera: capture skipped", self._name)
            return
        self._send_capture()

    def captures(self) -> list[CaptureRecord]:
        with self._lock:
            return [self._captures[k] for k in sorted(self._captures)]
