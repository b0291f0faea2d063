"""A PX4 vehicle through MAVSDK (``mavsdk.asyncio``): the same :class:`~mission.backends.vehicle.Vehicle` interface.

The flight logic (arming, take-off, OFFBOARD entry, hold, landing) is :mod:`mission.backends.px4.common`'s,
shared with the pymavlink backend; this module is what says it through MAVSDK's plugins.

MAVSDK is asynchronous; the fleet loop is not.  One :class:`MavsdkRuntime` runs
an asyncio event loop on a background thread for every MAVSDK vehicle of the
fleet, and the blocking interface calls submit coroutines to it.  Telemetry
subscriptions run there as tasks that fold updates into a snapshot.  Every deadline,
in the loop too, is the injected clock's; the loop's own ``asyncio.sleep`` calls only pace
the polls of MAVSDK (system discovery, the origin request, the camera list, a
resubscription) and yield to the loop meanwhile.

Setpoints are MAVSDK's Offboard plugin, ``set_position_velocity_ned``: a position
with the velocity as feed-forward and z always the take-off altitude as a position
(PX4 does not hold altitude on vz = 0).  The first is set before ``offboard.start()``;
MAVSDK then streams the latest setpoint at 20 Hz from its own thread, so a slow fleet
step never pauses the stream; ``offboard.stop()`` leaves into a hold.  MAVSDK has no
call for "velocity in x, y and position in z", so a velocity-only :meth:`set_velocity`
sends the measured position one stream period ahead with the velocity as
feed-forward: the same motion, and a vehicle that stops hearing from us stops there.
MAVSDK does not notice a vehicle that leaves OFFBOARD by itself; the fleet loop
watches ``flight_mode`` for that.

The frame as in :mod:`mission.backends.px4.mavlink.vehicle`: local NED is tied to the region frame
once through ``telemetry.get_gps_global_origin()`` (PX4's GPS_GLOBAL_ORIGIN), altitude
is the local z above the take-off point (recorded on the ground, frozen at arming).

Position uncertainty (``VehicleState.position_accuracy``): MAVSDK's telemetry has no estimator status, so
PX4's ESTIMATOR_STATUS.pos_horiz_accuracy is read through MAVSDK's MAVLink passthrough (the ``mavlink_direct``
plugin, its fields as JSON), the same value the pymavlink backend reads.  Until it is heard, telemetry's
odometry pose covariance, sqrt(var_x + var_y), stands in; that subscription ends once ESTIMATOR_STATUS comes
(30 Hz of callbacks for nothing).  GPS_RAW_INT's h_acc is not used: it is the receiver's (0.9 m on PX4 SITL),
not the EKF's.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import math
import threading
from typing import Any

import numpy as np

from mission.core.clock import Clock, wait_until
from mission.backends.px4.common import (ACCURACY_ESTIMATOR, ACCURACY_ODOMETRY, CAMERA_COMPONENT,
                                         OFFBOARD_WARMUP_S, Px4Vehicle)
from mission.backends.vehicle import (CommandDenied, GeoPoint, VehicleError, VehicleState, VehicleStopped,
                                      VehicleTimeout, accuracy_or_none, as_velocity, covariance_accuracy,
                                      stop_requested)

log = logging.getLogger(__name__)

AUTOPILOT_COMPONENT = 1  # MAV_COMP_ID_AUTOPILOT1

# MAVSDK LandedState name -> EXTENDED_SYS_STATE.landed_state (what the common phase_of takes)
_LANDED = {"ON_GROUND": 1, "IN_AIR": 2, "TAKING_OFF": 3, "LANDING": 4}

# MAVSDK FlightMode name -> PX4 mode name (as the pymavlink backend reports it)
_MODES = {"READY": "AUTO.READY", "TAKEOFF": "AUTO.TAKEOFF", "HOLD": "AUTO.LOITER", "MISSION": "AUTO.MISSION",
          "RETURN_TO_LAUNCH": "AUTO.RTL", "LAND": "AUTO.LAND", "OFFBOARD": "OFFBOARD", "MANUAL": "MANUAL",
          "ALTCTL": "ALTCTL", "POSCTL": "POSCTL", "ACRO": "ACRO", "STABILIZED": "STABILIZED"}


def mavsdk_url(url: str) -> str:
    """MAVSDK spelling of a connection URL (MAVSDK rejects ``udpin://:P``)."""
    if url.startswith("udpin://:"):
        return "udpin://0.0.0.0:" + url[len("udpin://:"):]
    if url.startswith("udp://:"):
        return "udpin://0.0.0.0:" + url[len("udp://:"):]
    return url


class MavsdkRuntime:
    """An asyncio loop on a background thread, with one ``Mavsdk`` instance per connection URL."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="mavsdk-loop", daemon=True)
        self._thread.start()
        self._instances: dict[str, Any] = {}
        self._lock: asyncio.Lock | None = None
        self._closed = False

    def run(self, coro, timeout: float) -> Any:
        """Run ``coro`` on the loop and wait for its result (raises its exception)."""
        fut = asyncio.run_coroutine_threadsafe(coro, self.loop)
        try:
            return fut.result(timeout)
        except concurrent.futures.TimeoutError:
            fut.cancel()
            raise VehicleTimeout(f"MAVSDK call did not finish in {timeout:g} s") from None

    def submit(self, coro) -> concurrent.futures.Future:
        """Schedule ``coro`` without waiting."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    async def mavsdk_for(self, url: str):
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        if self._lock is None:
            self._lock = asyncio.Lock()
        async with self._lock:
            if url not in self._instances:
                cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
                m = Mavsdk(cfg)
                await m.add_any_connection(mavsdk_url(url))
                log.info("MAVSDK connection %s added", url)
                self._instances[url] = m
            return self._instances[url]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True

        async def destroy() -> None:
            for m in self._instances.values():
                try:
                    m.destroy()
                except Exception:
                    pass
            for t in asyncio.all_tasks():
                if t is not asyncio.current_task():
                    t.cancel()

        try:
            self.run(destroy(), 5.0)
        except Exception:
            pass
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=2.0)


class MavsdkVehicle(Px4Vehicle):
    """A PX4 vehicle (one system id) through MAVSDK.

    Parameters
    ----------
    runtime : MavsdkRuntime
    url : str
        Connection URL (vehicles with the same URL share one MAVSDK connection).
    system_id : int
    name, origin, home_offset, clock
        As :class:`~mission.backends.px4.common.Px4Vehicle`'s.
    """

    def __init__(self, runtime: MavsdkRuntime, url: str, system_id: int, *, name: str | None = None,
                 origin: GeoPoint | None = None, home_offset: tuple[float, float] | None = None,
                 clock: Clock | None = None) -> None:
        super().__init__(system_id, name=name, origin=origin, home_offset=home_offset, clock=clock)
        self.runtime = runtime
        self.url = url
        self._connected = False
        self._last_seen: float | None = None
        self._lost_at: float | None = None
        self._landed: str | None = None
        self._latest: tuple[np.ndarray | None, np.ndarray] | None = None  # setpoint waiting for MAVSDK
        self._handing_over = False
        self._last_position: np.ndarray | None = None  # of the latest position setpoint (what a hold keeps)
        self._tasks: list[asyncio.Task] = []
        self._offboard_active = False
        self._closed = False
        self.system = None

    # -- telemetry --------------------------------------------------------------------

    async def _watch(self, gen_factory, fold, until=None) -> None:
        """Fold every item of a MAVSDK subscription, resubscribing after an error; ``until()`` (under the lock)
        true ends the subscription for good."""
        done = until or (lambda: False)
        while not self._closed:
            gen = gen_factory()
            try:
                async for item in gen:
                    with self._lock:
                        fold(item)
                        self._last_seen = self.clock.now()
                        if done():
                            return
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a plugin error must not end telemetry for good
                log.debug("%s: telemetry stream ended (%r), resubscribing", self._name, exc)
                await asyncio.sleep(0.2)
            finally:
                await gen.aclose()  # unsubscribes from MAVSDK

    def _fold_pv(self, pv) -> None:
        self._fold_local(pv.position.north_m, pv.position.east_m, pv.position.down_m,
                         pv.velocity.north_m_s, pv.velocity.east_m_s, self._landed in (None, "ON_GROUND"),
                         self.clock.now())

    def _fold_estimator_status(self, m) -> None:
        """ESTIMATOR_STATUS through MAVSDK's passthrough: its fields as JSON (NaN comes as null)."""
        if m.system_id != self.system_id or m.component_id != AUTOPILOT_COMPONENT:
            return
        try:
            value = json.loads(m.fields_json).get("pos_horiz_accuracy")
        except (ValueError, AttributeError):
            return
        if isinstance(value, (int, float)):
            self._fold_accuracy(ACCURACY_ESTIMATOR, accuracy_or_none(value), self.clock.now())

    def _fold_odometry(self, od) -> None:
        cov = od.pose_covariance.covariance_matrix if od.pose_covariance is not None else ()
        self._fold_accuracy(ACCURACY_ODOMETRY, covariance_accuracy(cov), self.clock.now())

    def _fold_home_position(self, h) -> None:
        ln = h.local_north_m if h.local_north_m is not None and math.isfinite(h.local_north_m) else 0.0
        le = h.local_east_m if h.local_east_m is not None and math.isfinite(h.local_east_m) else 0.0
        ld = h.local_down_m if h.local_down_m is not None and math.isfinite(h.local_down_m) else 0.0
        self._fold_home(GeoPoint(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m), (ln, le, ld))

    def _fold_capture(self, c) -> None:
        q = c.attitude_quaternion
        self._captures[int(c.index)] = self._capture_record(
            c.index, bool(c.is_success), c.time_utc_us * 1e-6 if c.time_utc_us else None,
            GeoPoint(c.position.latitude_deg, c.position.longitude_deg, c.position.absolute_altitude_m),
            c.position.relative_altitude_m, None if q is None else (q.w, q.x, q.y, q.z), c.file_url or "")

    async def _connect(self, timeout: float, stopped=lambda: False) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.camera import CameraAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        m = await self.runtime.mavsdk_for(self.url)
        deadline = self.clock.now() + timeout
        while self.system is None:
            for s in await m.get_systems():
                if await s.get_system_id() == self.system_id and await s.has_autopilot():
                    self.system = s
                    break
            else:
                if stopped():
                    raise VehicleStopped(f"{self._name}: stopped while waiting for MAVSDK system {self.system_id}")
                if self.clock.now() > deadline:
                    raise VehicleTimeout(f"{self._name}: no autopilot with system id {self.system_id} "
                                         f"on {self.url} within {timeout:g} s")
                await asyncio.sleep(0.1)
        s = self.system
        self.telemetry, self.action = TelemetryAsync(s), ActionAsync(s)
        self.offboard, self.camera = OffboardAsync(s), CameraAsync(s)
        self.direct = MavlinkDirectAsync(s)
        t = self.telemetry

        def fold_mode(fm):
            self._mode = _MODES.get(fm.name, fm.name)

        def fold_conn(ok):
            self._connected = bool(ok)
            self._lost_at = None if ok else self.clock.now()

        def fold_landed(ls):
            self._landed = ls.name

        def fold_battery(b):
            self._battery = None if b.remaining_percent is None or b.remaining_percent < 0 else (
                b.remaining_percent / 100.0 if b.remaining_percent > 1.0 else b.remaining_percent)

        def fold_health(h):
            self._ready = bool(h.is_armable)

        watches = [
            (t.subscribe_position_velocity_ned, self._fold_pv),
            (t.subscribe_home, self._fold_home_position),
            (t.subscribe_flight_mode, fold_mode),
            (t.subscribe_armed, lambda a: setattr(self, "_armed", bool(a))),
            (t.subscribe_landed_state, fold_landed),
            (t.subscribe_battery, fold_battery),
            (t.subscribe_status_text, lambda st: self._fold_text(st.text)),
            (t.subscribe_health, fold_health),
            (s.is_connected_state, fold_conn),
            (self.camera.subscribe_capture_info, self._fold_capture),
            (lambda: self.direct.subscribe_message("ESTIMATOR_STATUS"), self._fold_estimator_status),
        ]
        loop = asyncio.get_running_loop()
        for gen, fold in watches:
            self._tasks.append(loop.create_task(self._watch(gen, fold)))
        self._tasks.append(loop.create_task(self._watch(
            t.subscribe_odometry, self._fold_odometry, until=lambda: ACCURACY_ESTIMATOR in self._accuracy)))
        self._connected = await s.is_connected()

    async def _gps_origin(self, timeout: float, stopped=lambda: False) -> None:
        """PX4's GPS_GLOBAL_ORIGIN (the EKF origin), asked until it answers, ``timeout`` or ``stopped()``."""
        deadline = self.clock.now() + timeout
        while self.clock.now() < deadline and not self._closed and not stopped():
            ask = asyncio.ensure_future(self.telemetry.get_gps_global_origin())
            given_up = self.clock.now() + 1.5
            try:
                # the request is awaited in 0.1 s slices so that a stop ends it at once, not after 1.5 s
                while not ask.done() and self.clock.now() < given_up and not stopped():
                    await asyncio.wait({ask}, timeout=0.1)
                if not ask.done():
                    raise asyncio.TimeoutError("no answer within 1.5 s")
                o = ask.result()
            except Exception as exc:  # TelemetryError, a timeout: not set yet
                log.debug("%s: GPS global origin not yet (%r)", self._name, exc)
                await asyncio.sleep(0.5)
                continue
            finally:
                if not ask.done():
                    ask.cancel()
            with self._lock:
                self._fold_origin(GeoPoint(o.latitude_deg, o.longitude_deg, o.altitude_m))
            return

    def connect(self, timeout: float, stop: threading.Event | None = None) -> None:
        stopped = stop_requested(stop)
        log.info("%s: waiting for MAVSDK system %d on %s", self._name, self.system_id, self.url)
        self.runtime.run(self._connect(timeout, stopped), timeout + 5.0)
        if self.home_offset is None:
            try:
                self.runtime.run(self._gps_origin(min(timeout, 10.0), stopped), min(timeout, 10.0) + 2.0)
            except VehicleError:
                pass
            if stopped():
                raise VehicleStopped(f"{self._name}: stopped while waiting for the GPS global origin")
            if self._local_origin is None:
                self._tie_through_home("no GPS_GLOBAL_ORIGIN")
        if not wait_until(self.clock, lambda: self.state().position_valid or stopped(), timeout):
            raise VehicleTimeout(f"{self._name}: no valid position within {timeout:g} s")
        if stopped():
            raise VehicleStopped(f"{self._name}: stopped while waiting for a valid position")
        self._log_position_valid()

    def state(self) -> VehicleState:
        now = self.clock.now()
        with self._lock:
            if self._connected:
                age = 0.0 if self._last_seen is None else max(0.0, now - self._last_seen)
            else:
                # MAVSDK declares a system lost 3 s after its last heartbeat
                age = float("inf") if self._lost_at is None else 3.0 + now - self._lost_at
            return self._snapshot(now, connected=self._connected, age=age,
                                  landed_state=_LANDED.get(self._landed or ""),
                                  lost=not self._connected and self._lost_at is not None)

    # -- commands -----------------------------------------------------------------------

    def _call(self, what: str, coro, timeout: float) -> Any:
        try:
            return self.runtime.run(coro, timeout)
        except VehicleError:
            raise
        except Exception as exc:  # ActionError / OffboardError carry the autopilot's answer
            raise CommandDenied(f"{self._name}: {what} failed: {exc}") from None

    # -- the flight hooks of Px4Vehicle ---------------------------------------------------

    def _arm_once(self, left: float) -> None:
        self._call("arm", self.action.arm(), max(1.0, min(5.0, left)))

    def _restore_mode(self, mode: str) -> None:
        if self.state().mode != mode and mode == "AUTO.LOITER":
            try:
                self._call("hold", self.action.hold(), 3.0)
            except VehicleError as exc:
                log.warning("%s: mode %s not restored: %s", self._name, mode, exc)

    def disarm(self, timeout: float) -> None:
        """Disarm (only on the ground)."""
        self._call("disarm", self.action.disarm(), min(timeout, 3.0))

    def _command_takeoff(self, altitude: float, here: np.ndarray | None, timeout: float) -> None:
        self._call("set take-off altitude", self.action.set_takeoff_altitude(float(altitude)), 5.0)
        self._call("take-off", self.action.takeoff(), 5.0)

    # -- velocity control -----------------------------------------------------------------

    def _position_velocity_ned(self, ned: tuple[float, float], v: np.ndarray):
        from mavsdk.asyncio.plugins.offboard import PositionNedYaw, VelocityNedYaw

        with self._lock:
            z = self._z_setpoint()
        # yaw 0 (north), as before; vz 0 is only the feed-forward: z is the position
        return self.offboard.set_position_velocity_ned(PositionNedYaw(float(ned[0]), float(ned[1]), float(z), 0.0),
                                                       VelocityNedYaw(float(v[1]), float(v[0]), 0.0, 0.0))

    def _submit_setpoint(self, position: np.ndarray | None, v: np.ndarray):
        """The coroutine that sets the latest setpoint; velocity only becomes "here, one period ahead"."""
        ned = self._region_to_ned(position)
        if ned is None:
            with self._lock:
                local = self._local
            if local is None:
                return None
            ahead = 1.0 / self.stream_rate_hz
            ned = (local[0] + v[1] * ahead, local[1] + v[0] * ahead)
        return self._position_velocity_ned(ned, v)

    def _prime_offboard(self, xy: np.ndarray | None) -> None:
        if xy is not None:
            with self._lock:
                self._last_position = np.array(xy, dtype=float)
        first = self._submit_setpoint(xy, np.zeros(2))
        if first is None:
            raise VehicleError(f"{self._name}: no position to hold: velocity control not started")
        self._call("first setpoint", first, 5.0)
        self.clock.sleep(OFFBOARD_WARMUP_S)

    def _offboard_once(self, left: float) -> None:
        self._call("offboard start", self.offboard.start(), 5.0)

    def _fallback_hold(self) -> None:
        try:
            self._call("hold", self.action.hold(), 5.0)
        except VehicleError:
            log.warning("%s: hold after failed OFFBOARD switch not confirmed", self._name)

    def _enter_offboard(self, xy: np.ndarray | None, timeout: float) -> None:
        super()._enter_offboard(xy, timeout)
        self._offboard_active = True
        if not wait_until(self.clock, lambda: self.state().mode == "OFFBOARD", timeout):
            raise VehicleTimeout(f"{self._name}: OFFBOARD not seen in telemetry")

    def set_setpoint(self, position: np.ndarray | None, velocity: np.ndarray) -> None:
        v = as_velocity(velocity)
        if self.system is None or self._closed:
            return
        p = None if position is None else np.array(position, dtype=float)
        # Latest value wins: one hand-over to MAVSDK in flight at a time.  Submitting one coroutine per
        # call queued stale setpoints behind each other whenever the event loop fell behind (3 vehicles at
        # 20 Hz on a loaded machine), and PX4 then flew to where a vehicle should have been a while ago.
        with self._lock:
            self._latest = (p, v)
            if p is not None:
                self._last_position = p
            if self._handing_over:
                return
            self._handing_over = True
        self.runtime.submit(self._hand_over())

    async def _hand_over(self) -> None:
        """Give MAVSDK the latest setpoint until none newer is waiting."""
        while True:
            with self._lock:
                item, self._latest = self._latest, None
                if item is None or self._closed:
                    self._handing_over = False
                    return
            coro = self._submit_setpoint(*item)
            if coro is None:
                continue
            try:
                await coro
            except asyncio.CancelledError:
                with self._lock:
                    self._handing_over = False
                raise
            except Exception as exc:  # OffboardError: not in offboard yet / any more; the next one may pass
                log.debug("%s: setpoint not taken: %r", self._name, exc)

    def _in_our_offboard(self) -> bool:
        return self._offboard_active and self.state().mode == "OFFBOARD"

    def _hold_in_offboard(self) -> bool:
        if not self._in_our_offboard():
            return False
        # MAVSDK goes on streaming the latest setpoint until the landing
        self.set_setpoint(self._held_xy(self.state().position), np.zeros(2))
        return True

    def _held_xy(self, here: np.ndarray) -> np.ndarray:
        with self._lock:
            p = self._last_position
        return here if p is None else p

    def _loiter(self, timeout: float) -> None:
        """HOLD (AUTO.LOITER); MAVSDK ends its stream."""
        if self.system is None:
            return
        self._hold_here()
        if self._offboard_active:
            # offboard.stop() switches to HOLD itself (DO_SET_MODE AUTO.LOITER) and ends the stream after
            self._call("offboard stop", self.offboard.stop(), min(timeout, 5.0))
            self._offboard_active = False
        elif self.state().mode != "AUTO.LOITER":
            self._call("hold", self.action.hold(), min(timeout, 5.0))
        if not wait_until(self.clock, lambda: self.state().mode == "AUTO.LOITER", timeout):
            raise VehicleTimeout(f"{self._name}: hold not seen (mode {self.state().mode})")

    def _descend_to(self, altitude: float, xy: np.ndarray) -> None:
        self._aim_altitude(altitude)
        self.set_setpoint(xy, np.zeros(2))  # MAVSDK streams the latest setpoint: give it the new z

    def _command_land(self, timeout: float) -> None:
        self._call("land", self.action.land(), 5.0)
        self._offboard_active = False

    def return_home(self, timeout: float) -> None:
        self._call("return to launch", self.action.return_to_launch(), 5.0)
        self._offboard_active = False

    # -- camera ---------------------------------------------------------------------------

    def _probe_camera(self, timeout: float) -> bool | None:
        """Wait up to ``timeout`` for MAVSDK's camera plugin to list a camera of this system.

        The plugin finds cameras itself (a camera component's HEARTBEAT, then CAMERA_INFORMATION)."""
        if self.system is None:
            return None

        async def listed() -> bool:
            deadline = self.clock.now() + timeout
            while self.clock.now() < deadline:
                try:
                    cams = await asyncio.wait_for(self.camera.camera_list(), max(0.2, deadline - self.clock.now()))
                    if cams is not None and list(getattr(cams, "cameras", []) or []):
                        return True
                except asyncio.CancelledError:
                    raise
                except Exception as exc:
                    log.debug("%s: camera list: %r", self._name, exc)
                await asyncio.sleep(0.25)
            return False

        try:
            return bool(self.runtime.run(listed(), timeout + 2.0))
        except VehicleError:
            return False

    def _send_capture(self) -> None:
        if self.system is None:
            return
        fut = self.runtime.submit(self.camera.take_photo(CAMERA_COMPONENT))
        fut.add_done_callback(lambda f: f.exception() and log.warning(
            "%s: take_photo failed: %s", self._name, f.exception()))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for t in self._tasks:
            self.runtime.loop.call_soon_threadsafe(t.cancel)
