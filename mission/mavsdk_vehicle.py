"""A PX4 vehicle through MAVSDK (``mavsdk.asyncio``): the same :class:`~mission.vehicle.Vehicle` interface.

MAVSDK is asynchronous; the fleet loop is not.  One :class:`MavsdkRuntime` runs
an asyncio event loop on a background thread for every MAVSDK vehicle of the
fleet, and the blocking interface calls submit coroutines to it.  Telemetry
subscriptions run there as tasks that fold updates into a snapshot.

Velocity control is MAVSDK's Offboard plugin: ``set_velocity_ned`` before
``offboard.start()`` (MAVSDK then streams the latest setpoint at 20 Hz from its
own thread, so a slow fleet step never pauses the stream), ``offboard.stop()``
to leave into a hold.  MAVSDK does not notice a vehicle that leaves OFFBOARD by
itself; the fleet loop watches ``flight_mode`` for that.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import logging
import math
import threading
import time
from typing import Any

import numpy as np

from mission.clock import Clock, MonotonicClock, wait_until
from mission.frame import geodetic_to_enu, local_origin_offset, ned_to_region
from mission.vehicle import (
    as_velocity,
    CaptureRecord,
    CommandDenied,
    GeoPoint,
    Phase,
    Vehicle,
    VehicleError,
    VehicleState,
    VehicleTimeout,
)

log = logging.getLogger(__name__)

CAMERA_COMPONENT = 100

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


class MavsdkVehicle(Vehicle):
    """A PX4 vehicle (one system id) through MAVSDK.

    Parameters
    ----------
    runtime : MavsdkRuntime
    url : str
        Connection URL (vehicles with the same URL share one MAVSDK connection).
    system_id : int
    name, origin, home_offset, clock : see :class:`mission.mavlink_vehicle.MavlinkVehicle`.
    """

    def __init__(self, runtime: MavsdkRuntime, url: str, system_id: int, *, name: str | None = None,
                 origin: GeoPoint | None = None, home_offset: tuple[float, float] | None = None,
                 clock: Clock | None = None) -> None:
        self.runtime = runtime
        self.url = url
        self.system_id = system_id
        self._name = name or f"sys{system_id}"
        self.origin = origin
        self.home_offset = home_offset
        self.clock = clock or MonotonicClock()
        self._lock = threading.Lock()
        self._connected = False
        self._last_seen: float | None = None
        self._lost_at: float | None = None
        self._armed = False
        self._mode = "UNKNOWN"
        self._landed: str | None = None
        self._local: tuple[float, float, float, float, float] | None = None
        self._home: GeoPoint | None = None
        self._home_local: tuple[float, float, float] | None = None
        self._battery: float | None = None
        self._texts: collections.deque[str] = collections.deque(maxlen=20)
        self._captures: dict[int, CaptureRecord] = {}
        self._tasks: list[asyncio.Task] = []
        self._offboard_active = False
        self._closed = False
        self.system = None

    @property
    def name(self) -> str:
        return self._name

    # -- telemetry --------------------------------------------------------------------

    async def _watch(self, gen_factory, fold) -> None:
        while not self._closed:
            try:
                async for item in gen_factory():
                    with self._lock:
                        fold(item)
                        self._last_seen = self.clock.now()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a plugin error must not end telemetry for good
                log.debug("%s: telemetry stream ended (%r), resubscribing", self._name, exc)
                await asyncio.sleep(0.2)

    def _fold_pv(self, pv) -> None:
        self._local = (pv.position.north_m, pv.position.east_m, pv.position.down_m,
                       pv.velocity.north_m_s, pv.velocity.east_m_s)

    def _fold_home(self, h) -> None:
        self._home = GeoPoint(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)
        ln = h.local_north_m if h.local_north_m is not None and math.isfinite(h.local_north_m) else 0.0
        le = h.local_east_m if h.local_east_m is not None and math.isfinite(h.local_east_m) else 0.0
        ld = h.local_down_m if h.local_down_m is not None and math.isfinite(h.local_down_m) else 0.0
        self._home_local = (ln, le, ld)

    def _fold_capture(self, c) -> None:
        geo = GeoPoint(c.position.latitude_deg, c.position.longitude_deg, c.position.absolute_altitude_m)
        pos = None
        if self.origin is not None or self._home is not None:
            e, n, _ = geodetic_to_enu(geo.lat, geo.lon, geo.alt, self.origin or self._home)
            pos = (float(e), float(n))
        q = c.attitude_quaternion
        self._captures[int(c.index)] = CaptureRecord(
            vehicle=self._name, index=int(c.index), ok=bool(c.is_success),
            time=c.time_utc_us * 1e-6 if c.time_utc_us else time.time(), geo=geo,
            relative_alt=c.position.relative_altitude_m, position=pos,
            quaternion=None if q is None else (q.w, q.x, q.y, q.z), file_url=c.file_url or "")

    async def _connect(self, timeout: float) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.camera import CameraAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        m = await self.runtime.mavsdk_for(self.url)
        deadline = time.monotonic() + timeout
        while self.system is None:
            for s in await m.get_systems():
                if await s.get_system_id() == self.system_id and await s.has_autopilot():
                    self.system = s
                    break
            else:
                if time.monotonic() > deadline:
                    raise VehicleTimeout(f"{self._name}: no autopilot with system id {self.system_id} "
                                         f"on {self.url} within {timeout:g} s")
                await asyncio.sleep(0.1)
        s = self.system
        self.telemetry, self.action = TelemetryAsync(s), ActionAsync(s)
        self.offboard, self.camera = OffboardAsync(s), CameraAsync(s)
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

        def fold_text(st):
            self._texts.append(st.text)
            log.info("%s: autopilot says %r", self._name, st.text)

        watches = [
            (t.subscribe_position_velocity_ned, self._fold_pv),
            (t.subscribe_home, self._fold_home),
            (t.subscribe_flight_mode, fold_mode),
            (t.subscribe_armed, lambda a: setattr(self, "_armed", bool(a))),
            (t.subscribe_landed_state, fold_landed),
            (t.subscribe_battery, fold_battery),
            (t.subscribe_status_text, fold_text),
            (s.is_connected_state, fold_conn),
            (self.camera.subscribe_capture_info, self._fold_capture),
        ]
        loop = asyncio.get_running_loop()
        for gen, fold in watches:
            self._tasks.append(loop.create_task(self._watch(gen, fold)))
        self._connected = await s.is_connected()

    def connect(self, timeout: float) -> None:
        log.info("%s: waiting for MAVSDK system %d on %s", self._name, self.system_id, self.url)
        self.runtime.run(self._connect(timeout), timeout + 5.0)
        if not wait_until(self.clock, lambda: self.state().position_valid, timeout):
            raise VehicleTimeout(f"{self._name}: no valid position within {timeout:g} s")
        log.info("%s: position valid at %s", self._name, np.round(self.state().position, 3).tolist())

    def state(self) -> VehicleState:
        now = self.clock.now()
        with self._lock:
            if self._connected:
                age = 0.0 if self._last_seen is None else max(0.0, now - self._last_seen)
            else:
                # MAVSDK declares a system lost 3 s after its last heartbeat
                age = float("inf") if self._lost_at is None else 3.0 + now - self._lost_at
            landed_state = {"ON_GROUND": 1, "IN_AIR": 2, "TAKING_OFF": 3, "LANDING": 4}.get(self._landed or "")
            from mission.mavlink_vehicle import phase_of

            pos = alt = vel = None
            off = self._offset()
            if self._local is not None and off is not None:
                x, y, z, vx, vy = self._local
                e, n, u = ned_to_region(x, y, z)
                pos = np.array([e + off[0], n + off[1]])
                alt = u + (0.0 if self._home_local is None else self._home_local[2])
                vel = np.array([vy, vx])
            return VehicleState(
                name=self._name, connected=self._connected, heartbeat_age=age, armed=self._armed, mode=self._mode,
                phase=phase_of(self._mode, self._armed, landed_state),
                landed=landed_state == 1 if landed_state is not None else not self._armed,
                position=pos, altitude=alt, velocity=vel, battery=self._battery, home=self._home, time=now,
                messages=tuple(self._texts),
            )

    def _offset(self) -> np.ndarray | None:
        if self.home_offset is not None:
            return np.array([self.home_offset[0], self.home_offset[1], 0.0])
        if self._home is None or self._home_local is None:
            return None
        return local_origin_offset(self._home, self._home_local, self.origin or self._home)

    # -- commands -----------------------------------------------------------------------

    def _call(self, what: str, coro, timeout: float) -> Any:
        try:
            return self.runtime.run(coro, timeout)
        except VehicleError:
            raise
        except Exception as exc:  # ActionError / OffboardError carry the autopilot's answer
            raise CommandDenied(f"{self._name}: {what} failed: {exc}") from None

    def arm(self, timeout: float) -> None:
        self._call("arm", self.action.arm(), timeout)
        if not wait_until(self.clock, lambda: self.state().armed, timeout):
            raise VehicleTimeout(f"{self._name}: not armed after {timeout:g} s")

    def takeoff(self, altitude: float, timeout: float) -> None:
        self._call("set take-off altitude", self.action.set_takeoff_altitude(float(altitude)), 5.0)
        self._call("take-off", self.action.takeoff(), 5.0)
        if not wait_until(self.clock, lambda: (self.state().altitude or 0.0) >= altitude - 0.1
                          and self.state().phase in (Phase.HOLDING, Phase.IN_AIR, Phase.VELOCITY), timeout):
            s = self.state()
            raise VehicleTimeout(f"{self._name}: take-off to {altitude:g} m not done in {timeout:g} s "
                                 f"(altitude {s.altitude}, mode {s.mode})")

    def _velocity_ned(self, v: np.ndarray):
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

        # yaw 0 (north), as the pymavlink backend's velocity-only setpoints leave it
        return self.offboard.set_velocity_ned(VelocityNedYaw(float(v[1]), float(v[0]), 0.0, 0.0))

    def start_velocity_control(self, timeout: float) -> None:
        self._call("zero setpoint", self._velocity_ned(np.zeros(2)), 5.0)
        self.clock.sleep(1.2)  # PX4 wants > 1 s of stream before OFFBOARD
        deadline = self.clock.now() + timeout
        attempt = 0
        while True:
            attempt += 1
            try:
                self._call("offboard start", self.offboard.start(), 5.0)
                break
            except VehicleError as exc:
                if self.clock.now() >= deadline:
                    try:
                        self._call("hold", self.action.hold(), 5.0)
                    except VehicleError:
                        pass
                    raise VehicleError(f"{self._name}: velocity control not started after {attempt} tries: {exc}")
                log.info("%s: OFFBOARD refused (attempt %d), retrying", self._name, attempt)
                self.clock.sleep(0.5)
        self._offboard_active = True
        if not wait_until(self.clock, lambda: self.state().mode == "OFFBOARD", timeout):
            raise VehicleTimeout(f"{self._name}: OFFBOARD not seen in telemetry")

    def set_velocity(self, velocity: np.ndarray) -> None:
        v = as_velocity(velocity)
        if self.system is not None and not self._closed:
            self.runtime.submit(self._velocity_ned(v))

    def stop_velocity_control(self, timeout: float) -> None:
        self.hold(timeout)

    def hold(self, timeout: float) -> None:
        if self.system is None:
            return
        self.set_velocity(np.zeros(2))
        if self._offboard_active:
            # offboard.stop() switches to HOLD itself (DO_SET_MODE AUTO.LOITER) and ends the stream after
            self._call("offboard stop", self.offboard.stop(), min(timeout, 5.0))
            self._offboard_active = False
        elif self.state().mode != "AUTO.LOITER":
            self._call("hold", self.action.hold(), min(timeout, 5.0))
        if not wait_until(self.clock, lambda: self.state().mode == "AUTO.LOITER", timeout):
            raise VehicleTimeout(f"{self._name}: hold not seen (mode {self.state().mode})")

    def land(self, timeout: float) -> None:
        self.set_velocity(np.zeros(2))
        self._call("land", self.action.land(), 5.0)
        self._offboard_active = False
        if not wait_until(self.clock, lambda: self.state().landed, timeout):
            raise VehicleTimeout(f"{self._name}: not landed after {timeout:g} s")

    def return_home(self, timeout: float) -> None:
        self._call("return to launch", self.action.return_to_launch(), 5.0)
        self._offboard_active = False

    def wait_disarmed(self, timeout: float) -> None:
        if not wait_until(self.clock, lambda: not self.state().armed, timeout):
            raise VehicleTimeout(f"{self._name}: still armed after {timeout:g} s")

    # -- camera ---------------------------------------------------------------------------

    def trigger_capture(self) -> None:
        if self.system is None:
            return
        fut = self.runtime.submit(self.camera.take_photo(CAMERA_COMPONENT))
        fut.add_done_callback(lambda f: f.exception() and log.warning(
            "%s: take_photo failed: %s", self._name, f.exception()))

    def captures(self) -> list[CaptureRecord]:
        with self._lock:
            return [self._captures[k] for k in sorted(self._captures)]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for t in self._tasks:
            self.runtime.loop.call_soon_threadsafe(t.cancel)
