"""One emulated PX4 multicopter speaking MAVLink 2, without any I/O of its own.

A :class:`Vehicle` is "sans-IO": the fleet (or a test) hands it datagrams with
:meth:`Vehicle.receive`, advances it with :meth:`Vehicle.update` and collects the
datagrams it wants to send from :meth:`Vehicle.drain`.  Time is always passed in,
so a test can fly a vehicle with a manual clock and get the same result every run.

Frames (DESIGN.md): the region frame is east-north-up metres relative to the fleet
home.  Like PX4, a vehicle's LOCAL_POSITION_NED origin is where it was switched on
(its start position), so local frames differ between vehicles::

    x_ned = north - start_north,  y_ned = east - start_east,  z_ned = -altitude

GLOBAL_POSITION_INT uses a flat-earth (equirectangular) conversion about the fleet
home: ``lat = lat0 + north / R``, ``lon = lon0 + east / (R cos lat0)`` with
R = 6378137 m, accurate to centimetres over a few kilometres.

Components: the autopilot is component 1, its camera component 100
(MAV_COMP_ID_CAMERA) with the same system id.

PX4 behaviour reproduced (COMMAND_ACK results in brackets):

- arm [ACCEPTED | TEMPORARILY_REJECTED without a valid position, on a critical
  battery, or in OFFBOARD without a stream], disarm in the air only forced
  (param2 21196); auto-disarm after COM_DISARM_LAND on the ground after a
  flight, COM_DISARM_PRFLT if it never took off;
- NAV_TAKEOFF (param7 AMSL, NaN = MIS_TAKEOFF_ALT, never below it) -> AUTO.TAKEOFF
  then AUTO.LOITER; NAV_LAND; NAV_RETURN_TO_LAUNCH (climb to RTL_RETURN_ALT, fly
  home, land); DO_SET_MODE with the custom flag to POSCTL, OFFBOARD, AUTO.TAKEOFF,
  AUTO.LOITER, AUTO.LAND, AUTO.RTL [other modes UNSUPPORTED]; OFFBOARD is DENIED
  unless setpoints have streamed at > 2 Hz for ``offboard_warmup`` s;
- SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL / REQUEST_MESSAGE per link [DENIED
  for messages it cannot send], DO_CHANGE_SPEED, GET_HOME_POSITION,
  REQUEST_AUTOPILOT_CAPABILITIES; any other command [UNSUPPORTED]; commands for
  another system id are counted and not answered (as PX4);
- camera (component 100): IMAGE_START_CAPTURE (interval, count, sequence number
  for single shots), IMAGE_STOP_CAPTURE, camera information requests;
- setpoints: SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED,
  BODY_OFFSET_NED) and SET_POSITION_TARGET_GLOBAL_INT, per-axis type_mask
  (position, velocity as feed-forward or alone, acceleration, yaw or yaw rate);
  after COM_OF_LOSS_T without setpoints OFFBOARD falls back per COM_OBL_RC_ACT
  (3 return, 4 land, otherwise hold: there is no RC) with a STATUSTEXT;
- battery: warnings at BAT_LOW_THR, COM_LOW_BAT_ACT at BAT_CRIT_THR / BAT_EMERGEN_THR;
- the parameter protocol (PARAM_REQUEST_LIST / _READ / PARAM_SET, INT32 bytewise).
"""

from __future__ import annotations

import hashlib
import logging
import math
import random
import struct
import time
import types
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sim import px4

log = logging.getLogger(__name__)
EARTH_RADIUS = 6378137.0
CAMERA_COMPONENT = mavlink.MAV_COMP_ID_CAMERA
AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
GRAVITY = 9.81
# Seconds between 1970 and 2015-01-01, the MAVLink signing epoch.
_SIGNING_EPOCH = 1420070400

_ML = mavlink
_HEALTH_BITS = (
    _ML.MAV_SYS_STATUS_SENSOR_3D_GYRO | _ML.MAV_SYS_STATUS_SENSOR_3D_ACCEL | _ML.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _ML.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | _ML.MAV_SYS_STATUS_SENSOR_GPS
    | _ML.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | _ML.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _ML.MAV_SYS_STATUS_SENSOR_YAW_POSITION | _ML.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _ML.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | _ML.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _ML.MAV_SYS_STATUS_AHRS | _ML.MAV_SYS_STATUS_SENSOR_BATTERY | _ML.MAV_SYS_STATUS_PREARM_CHECK
)
_CAPABILITIES = (
    _ML.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | _ML.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | _ML.MAV_PROTOCOL_CAPABILITY_MISSION_INT | _ML.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _ML.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | _ML.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | _ML.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | _ML.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
_PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # v1.14.0, FIRMWARE_VERSION_TYPE_OFFICIAL

#: Commands the camera component (100) handles.
CAMERA_COMMANDS = frozenset({
    _ML.MAV_CMD_IMAGE_START_CAPTURE, _ML.MAV_CMD_IMAGE_STOP_CAPTURE, _ML.MAV_CMD_REQUEST_CAMERA_INFORMATION,
    _ML.MAV_CMD_REQUEST_CAMERA_SETTINGS, _ML.MAV_CMD_REQUEST_STORAGE_INFORMATION,
    _ML.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS,
})
CAMERA_MESSAGES = frozenset({
    _ML.MAVLINK_MSG_ID_CAMERA_INFORMATION, _ML.MAVLINK_MSG_ID_CAMERA_SETTINGS,
    _ML.MAVLINK_MSG_ID_STORAGE_INFORMATION, _ML.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS,
})
_STREAM_IDS = {
    "HEARTBEAT": _ML.MAVLINK_MSG_ID_HEARTBEAT, "SYS_STATUS": _ML.MAVLINK_MSG_ID_SYS_STATUS,
    "EXTENDED_SYS_STATE": _ML.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, "ATTITUDE": _ML.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": _ML.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": _ML.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, "HOME_POSITION": _ML.MAVLINK_MSG_ID_HOME_POSITION,
}
# SET_POSITION_TARGET_LOCAL_NED type_mask bits (1 = ignore the field).
_IGNORE_POS = (1, 2, 4)
_IGNORE_VEL = (8, 16, 32)
_IGNORE_ACC = (64, 128, 256)
_IGNORE_YAW = 1024
_IGNORE_YAW_RATE = 2048


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _clip_norm2(x: float, y: float, limit: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    if n > limit > 0.0:
        s = limit / n
        return x * s, y * s
    return x, y


def _ival(x: float) -> int:
    """int() of a command parameter; NaN / inf ("unused") become 0."""
    return int(round(x)) if math.isfinite(x) else 0


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def signing_timestamp(wall_time: float | None = None) -> int:
    """MAVLink 2 signing timestamp (10 microsecond units since 2015-01-01 UTC)."""
    t = time.time() if wall_time is None else wall_time
    return int((t - _SIGNING_EPOCH) * 1e5)


def _check_signature(self: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """MAVLink 2 signature check, bound onto a pymavlink parser.

    pymavlink's own check records a frame's timestamp before it verifies the
    signature, so one forged frame with a future timestamp would lock a genuine
    sender out.  Here the signature is verified first (as the C library does),
    then the timestamp must be newer than the last one of that stream.
    """
    sig = self.signing
    if hashlib.sha256(sig.secret_key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
        return False
    lo, hi = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    stamp = lo | (hi << 32)
    key = (msgbuf[-13], src_system, src_component)
    last = sig.stream_timestamps.get(key)
    if last is not None and stamp <= last:
        return False  # replay
    if last is None and stamp + 60 * 100_000 < sig.timestamp:
        return False  # a new stream more than a minute in the past
    sig.stream_timestamps[key] = stamp
    sig.timestamp = max(sig.timestamp, stamp)
    return True


class Link:
    """One MAVLink channel of a vehicle (one UDP socket in the fleet).

    Like PX4's UDP link it sends to ``default_addr`` until the first valid MAVLink
    message arrives, then locks onto that sender (its *partner*) for good: later
    senders are heard and answered through the partner, never redirect the stream.

    Parameters
    ----------
    kind : {"onboard", "normal"}
        Which PX4 stream-rate table this link starts with.
    default_addr : (host, port)
        Where the vehicle sends before it has a partner.
    """

    def __init__(self, kind: str, default_addr: tuple[str, int], sysid: int,
                 signing_key: bytes | None, link_id: int) -> None:
        self.kind = kind
        self.default_addr = default_addr
        self.partner: tuple[str, int] | None = None
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=AUTOPILOT_COMPONENT)
        self.cam = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=CAMERA_COMPONENT)
        self.parser = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=AUTOPILOT_COMPONENT)
        self.parser.robust_parsing = True
        if signing_key is not None:
            ts = signing_timestamp()
            for m in (self.mav, self.cam, self.parser):
                m.signing.secret_key = signing_key
                m.signing.link_id = link_id
                m.signing.timestamp = ts
            self.parser.check_signature = types.MethodType(_check_signature, self.parser)
            self.mav.signing.sign_outgoing = True
            self.cam.signing.sign_outgoing = True
        rates = px4.STREAM_RATES[kind]
        self.default_intervals: dict[int, float] = {_STREAM_IDS[k]: 1.0 / hz for k, hz in rates.items()}
        self.intervals: dict[int, float] = dict(self.default_intervals)
        self.next_due: dict[int, float] = {}

    @property
    def dest(self) -> tuple[str, int]:
        """Address the vehicle sends to: the locked partner, else the default."""
        return self.partner if self.partner is not None else self.default_addr


@dataclass
class Setpoint:
    """An offboard setpoint in the vehicle's local NED frame; None = ignored field."""

    pos: tuple[float | None, float | None, float | None]
    vel: tuple[float | None, float | None, float | None]
    acc: tuple[float | None, float | None, float | None]
    yaw: float | None
    yaw_rate: float | None


@dataclass
class CaptureRequest:
    """One image the camera must render, with the pose frozen at trigger time.

    ``east``, ``north``, ``alt`` are region-frame metres, ``yaw`` radians
    (0 = north, clockwise positive as in NED); the rest is the geotag sent back in
    CAMERA_IMAGE_CAPTURED.
    """

    sysid: int
    image_index: int
    east: float
    north: float
    alt: float
    yaw: float
    time_boot_ms: int
    time_utc: int
    lat: int
    lon: int
    alt_mm: int
    relative_alt_mm: int
    q: tuple[float, float, float, float]
    path: str | None = None
    ok: bool = False


@dataclass
class VehicleOptions:
    """Tunables of a simulated vehicle that are not PX4 parameters.

    Attributes
    ----------
    rate : float
        Physics integration rate, Hz (fixed step).
    tau : float
        Time constant of the first-order velocity lag, s.
    acc_vertical : float
        Vertical acceleration limit, m/s^2 (horizontal is MPC_ACC_HOR).
    position_noise : float
        Standard deviation (m) of Gaussian noise added to reported positions.
    seed : int
        Seed of the noise generator.
    offboard_warmup : float
        Seconds of uninterrupted (> 2 Hz) setpoint stream needed before OFFBOARD
        is accepted.
    params : dict
        PX4 parameter overrides, e.g. ``{"MIS_TAKEOFF_ALT": 5.0}``.
    """

    rate: float = 50.0
    tau: float = 0.25
    acc_vertical: float = 4.0
    position_noise: float = 0.0
    seed: int = 0
    offboard_warmup: float = 1.0
    params: dict[str, float] = field(default_factory=dict)


class Vehicle:
    """An emulated PX4 quadrotor (autopilot + camera component), sans I/O.

    Parameters
    ----------
    sysid : int
        MAVLink system id.
    start : (east, north)
        Start position in the region frame, metres; the local NED origin and home.
    home : (lat, lon, alt)
        Fleet home in degrees / metres AMSL: the region frame's origin.
    links : list of (kind, (host, port))
        The vehicle's MAVLink channels, e.g. ``[("onboard", ("127.0.0.1", 14540)),
        ("normal", ("127.0.0.1", 14550))]``.
    now : float
        Current time (boot time), seconds of the injected clock.
    speed_limit : float, optional
        Horizontal speed cap, m/s (sets MPC_XY_VEL_MAX).
    signing_key : bytes, optional
        32-byte MAVLink 2 secret key: only correctly signed messages are accepted
        and everything sent is signed.
    options : VehicleOptions, optional
    """

    def __init__(self, sysid: int, start: tuple[float, float], home: tuple[float, float, float],
                 links: list[tuple[str, tuple[str, int]]], now: float, *, speed_limit: float | None = None,
                 signing_key: bytes | None = None, options: VehicleOptions | None = None) -> None:
        self.sysid = int(sysid)
        self.start_east, self.start_north = float(start[0]), float(start[1])
        self.home_lat, self.home_lon, self.home_alt = float(home[0]), float(home[1]), float(home[2])
        self._cos_lat0 = math.cos(math.radians(self.home_lat))
        self.options = options or VehicleOptions()
        self.signing_key = signing_key
        self.links = [Link(kind, addr, self.sysid, signing_key, i) for i, (kind, addr) in enumerate(links)]
        self.boot = now
        self.params: dict[str, list] = {k: [v, t] for k, (v, t) in px4.PARAM_DEFAULTS.items()}
        self.params["MAV_SYS_ID"][0] = self.sysid
        if speed_limit is not None:
            self.params["MPC_XY_VEL_MAX"][0] = float(speed_limit)
        for k, v in self.options.params.items():
            if k not in self.params:
                raise ValueError(f"unknown PX4 parameter {k!r}")
            self.params[k][0] = v
        self._param_names = list(self.params)
        self._rng = random.Random(self.options.seed * 1000003 + self.sysid)
        # state, local NED
        self.n = self.e = self.d = 0.0
        self.vn = self.ve = self.vd = 0.0
        self.an = self.ae = self.ad = 0.0
        self.yaw = 0.0
        self.yaw_rate = 0.0
        self.armed = False
        self.mode: tuple[int, int] = px4.POSCTL
        self.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
        self.has_flown = False
        self._ground_time = 0.0
        self._hold = (0.0, 0.0, 0.0)
        self._takeoff_alt = 0.0
        self._rtl_phase = 0
        self._rtl_alt = 0.0
        self.cruise_speed: float | None = None
        self.gps_ok = True
        self.battery = 1.0
        self.battery_drain = 1.0 / 1800.0  # fraction per second while armed: a 30 min pack
        self._bat_warned = 0
        # offboard
        self.setpoint: Setpoint | None = None
        self._sp_last = -math.inf
        self._sp_stream_start = -math.inf
        # camera
        self.image_index = 0
        self._capture_interval = 0.0
        self._capture_left = 0
        self._capture_next = math.inf
        self._capture_seq = -1
        self.capture_queue: list[CaptureRequest] = []
        # bookkeeping
        self._t_phys = now
        self._dt = 1.0 / self.options.rate
        self._out: list[tuple[int, bytes, tuple[str, int]]] = []
        self.statustexts: list[tuple[float, int, str]] = []
        self.stats: dict[str, int] = {k: 0 for k in (
            "rx_datagrams", "rx_messages", "rx_bad", "rx_bad_signature", "rx_other_system", "rx_other_component",
            "rx_ignored", "rx_errors", "rx_setpoints", "rx_setpoints_rejected", "commands", "tx_messages")}
        self.mode_log: list[tuple[float, str]] = [(now, px4.mode_name(self.mode))]
        t0 = now
        for link in self.links:
            for mid, iv in link.intervals.items():
                link.next_due[mid] = t0

    # ------------------------------------------------------------------ helpers
    def param(self, name: str) -> float:
        """Current value of a PX4 parameter."""
        return self.params[name][0]

    @property
    def east(self) -> float:
        """Region-frame east coordinate, m."""
        return self.start_east + self.e

    @property
    def north(self) -> float:
        """Region-frame north coordinate, m."""
        return self.start_north + self.n

    @property
    def alt(self) -> float:
        """Altitude above the start (ground) level, m."""
        return -self.d

    @property
    def in_air(self) -> bool:
        """True unless the land detector says on ground."""
        return self.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND

    def geodetic(self) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of the vehicle (flat-earth about the fleet home)."""
        lat = self.home_lat + math.degrees(self.north / EARTH_RADIUS)
        lon = self.home_lon + math.degrees(self.east / (EARTH_RADIUS * self._cos_lat0))
        return lat, lon, self.home_alt + self.alt

    def _boot_ms(self, now: float) -> int:
        return int((now - self.boot) * 1000.0) & 0xFFFFFFFF

    def _set_mode(self, mode: tuple[int, int], now: float) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        self.mode_log.append((now, px4.mode_name(mode)))
        if mode in (px4.LOITER, px4.POSCTL, px4.LAND):
            self._hold = (self.n, self.e, self.d)
        elif mode == px4.RTL:
            self._rtl_phase = 0

    # ----------------------------------------------------------------- output
    def _emit(self, link: int, msg: Any, camera: bool = False) -> None:
        lk = self.links[link]
        buf = msg.pack(lk.cam if camera else lk.mav)
        self._out.append((link, buf, lk.dest))
        self.stats["tx_messages"] += 1

    def _emit_all(self, builder: Callable[[Link], Any], camera: bool = False) -> None:
        for i, lk in enumerate(self.links):
            self._emit(i, builder(lk), camera)

    def statustext(self, severity: int, text: str, now: float) -> None:
        """Send STATUSTEXT on every link (and keep it in ``statustexts``)."""
        self.statustexts.append((now, severity, text))
        data = text.encode()[:50]
        self._emit_all(lambda lk: lk.mav.statustext_encode(severity, data))

    def drain(self) -> list[tuple[int, bytes, tuple[str, int]]]:
        """Return and clear the pending datagrams: (link index, bytes, destination)."""
        out, self._out = self._out, []
        return out

    # ------------------------------------------------------------------ input
    def receive(self, link: int, data: bytes, addr: tuple[str, int], now: float) -> None:
        """Feed one received UDP datagram (from ``addr``) on link ``link``.

        Garbage, truncated frames, bad signatures and messages for other systems are
        counted in ``stats`` and otherwise ignored.
        """
        self.update(now)
        self.stats["rx_datagrams"] += 1
        lk = self.links[link]
        p = lk.parser
        # A datagram carries whole frames: drop any partial frame left by the last one.
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = mavlink.HEADER_LEN_V1 + 2
        p.have_prefix_error = False
        msgs = p.parse_buffer(data) or []
        for m in msgs:
            mid = m.get_msgId()
            if mid < 0:  # MAVLink_bad_data
                if "signature" in getattr(m, "reason", ""):
                    self.stats["rx_bad_signature"] += 1
                else:
                    self.stats["rx_bad"] += 1
                continue
            self.stats["rx_messages"] += 1
            if lk.partner is None:
                lk.partner = addr
            try:
                self._handle(link, m, now)
            except Exception:  # a malformed request must never stop the vehicle
                log.exception("system %d: error handling %s", self.sysid, m.get_type())
                self.stats["rx_errors"] += 1

    def _for_me(self, target_system: int) -> bool:
        if target_system in (0, self.sysid):
            return True
        self.stats["rx_other_system"] += 1
        return False

    def _handle(self, link: int, m: Any, now: float) -> None:
        mid = m.get_msgId()
        if mid == _ML.MAVLINK_MSG_ID_COMMAND_LONG:
            if self._for_me(m.target_system):
                self._command(link, m, m.command, (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6,
                                                   m.param7), now)
        elif mid == _ML.MAVLINK_MSG_ID_COMMAND_INT:
            if self._for_me(m.target_system):
                self._command(link, m, m.command, (m.param1, m.param2, m.param3, m.param4, float(m.x),
                                                   float(m.y), m.z), now)
        elif mid == _ML.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            if self._for_me(m.target_system):
                self._setpoint(m, now)
        elif mid == _ML.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT:
            if self._for_me(m.target_system):
                self._setpoint_global(m, now)
        elif mid == _ML.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._for_me(m.target_system) and m.target_component in (0, AUTOPILOT_COMPONENT):
                for i in range(len(self._param_names)):
                    self._param_value(link, i)
        elif mid == _ML.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if self._for_me(m.target_system) and m.target_component in (0, AUTOPILOT_COMPONENT):
                idx = m.param_index if m.param_index >= 0 else (
                    self._param_names.index(m.param_id) if m.param_id in self.params else -1)
                if 0 <= idx < len(self._param_names):
                    self._param_value(link, idx)
        elif mid == _ML.MAVLINK_MSG_ID_PARAM_SET:
            if self._for_me(m.target_system) and m.target_component in (0, AUTOPILOT_COMPONENT):
                if m.param_id in self.params:
                    entry = self.params[m.param_id]
                    entry[0] = px4.param_from_wire(m.param_value, entry[1])
                    # PX4 echoes the new value on every link.
                    for i in range(len(self.links)):
                        self._param_value(i, self._param_names.index(m.param_id))
        else:
            self.stats["rx_ignored"] += 1

    def _param_value(self, link: int, idx: int) -> None:
        name = self._param_names[idx]
        value, ptype = self.params[name]
        self._emit(link, self.links[link].mav.param_value_encode(
            name.encode(), px4.param_to_wire(value, ptype), ptype, len(self._param_names), idx))

    # ---------------------------------------------------------------- setpoints
    def _setpoint(self, m: Any, now: float) -> None:
        frame, tm = m.coordinate_frame, m.type_mask
        if frame not in (_ML.MAV_FRAME_LOCAL_NED, _ML.MAV_FRAME_LOCAL_OFFSET_NED, _ML.MAV_FRAME_BODY_NED,
                         _ML.MAV_FRAME_BODY_OFFSET_NED):
            self.stats["rx_setpoints_rejected"] += 1
            return
        pos = [None if tm & b else v for b, v in zip(_IGNORE_POS, (m.x, m.y, m.z))]
        vel = [None if tm & b else v for b, v in zip(_IGNORE_VEL, (m.vx, m.vy, m.vz))]
        acc = [None if tm & b else v for b, v in zip(_IGNORE_ACC, (m.afx, m.afy, m.afz))]
        yaw = None if tm & _IGNORE_YAW else m.yaw
        yaw_rate = None if tm & _IGNORE_YAW_RATE else m.yaw_rate
        if all(v is None for v in (*pos, *vel, *acc)) and yaw is None and yaw_rate is None:
            self.stats["rx_setpoints_rejected"] += 1
            return
        if frame in (_ML.MAV_FRAME_BODY_NED, _ML.MAV_FRAME_BODY_OFFSET_NED):
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            for vec in (pos, vel, acc):
                if vec[0] is not None and vec[1] is not None:
                    vec[0], vec[1] = c * vec[0] - s * vec[1], s * vec[0] + c * vec[1]
            if yaw is not None and frame == _ML.MAV_FRAME_BODY_OFFSET_NED:
                yaw = self.yaw + yaw
        if frame != _ML.MAV_FRAME_LOCAL_NED:  # offset frames: relative to the current position
            cur = (self.n, self.e, self.d)
            pos = [None if v is None else v + c0 for v, c0 in zip(pos, cur)]
        self.setpoint = Setpoint(tuple(pos), tuple(vel), tuple(acc), yaw, yaw_rate)
        self.stats["rx_setpoints"] += 1
        if now - self._sp_last > 0.5:  # a gap longer than 2 Hz allows restarts the stream
            self._sp_stream_start = now
        self._sp_last = now

    def _setpoint_global(self, m: Any, now: float) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT: lat/lon (degE7) and altitude to local NED, same type_mask."""
        frame = m.coordinate_frame
        if frame not in (_ML.MAV_FRAME_GLOBAL_INT, _ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            self.stats["rx_setpoints_rejected"] += 1
            return
        north = math.radians(m.lat_int * 1e-7 - self.home_lat) * EARTH_RADIUS
        east = math.radians(m.lon_int * 1e-7 - self.home_lon) * EARTH_RADIUS * self._cos_lat0
        alt = m.alt - self.home_alt if frame == _ML.MAV_FRAME_GLOBAL_INT else m.alt
        local = mavlink.MAVLink_set_position_target_local_ned_message(
            m.time_boot_ms, m.target_system, m.target_component, _ML.MAV_FRAME_LOCAL_NED, m.type_mask,
            north - self.start_north, east - self.start_east, -alt, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw,
            m.yaw_rate)
        self._setpoint(local, now)

    def offboard_available(self, now: float) -> bool:
        """True when setpoints have streamed at > 2 Hz for ``offboard_warmup`` seconds."""
        return now - self._sp_last <= 0.5 and now - self._sp_stream_start >= self.options.offboard_warmup

    # ----------------------------------------------------------------- commands
    def _ack(self, link: int, m: Any, command: int, result: int, camera: bool = False) -> None:
        lk = self.links[link]
        enc = lk.cam if camera else lk.mav
        self._emit(link, enc.command_ack_encode(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()),
                   camera)

    def _command(self, link: int, m: Any, cmd: int, p: tuple, now: float) -> None:
        self.stats["commands"] += 1
        comp = m.target_component
        if cmd in CAMERA_COMMANDS or (cmd == _ML.MAV_CMD_REQUEST_MESSAGE and _ival(p[0]) in CAMERA_MESSAGES):
            if comp in (0, CAMERA_COMPONENT):
                self._ack(link, m, cmd, self._camera_command(link, cmd, p, now), camera=True)
            elif comp == AUTOPILOT_COMPONENT:
                self._ack(link, m, cmd, _ML.MAV_RESULT_UNSUPPORTED)
            else:
                self.stats["rx_other_component"] += 1
            return
        if comp == CAMERA_COMPONENT:
            self._ack(link, m, cmd, _ML.MAV_RESULT_UNSUPPORTED, camera=True)
            return
        if comp not in (0, AUTOPILOT_COMPONENT):
            self.stats["rx_other_component"] += 1
            return
        result = self._autopilot_command(link, cmd, p, now)
        if result is not None:
            self._ack(link, m, cmd, result)

    def _autopilot_command(self, link: int, cmd: int, p: tuple, now: float) -> int | None:
        ML = _ML
        if cmd == ML.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_command(p, now)
        if cmd == ML.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6], now)
        if cmd == ML.MAV_CMD_NAV_LAND:
            self._set_mode(px4.LAND, now)
            return ML.MAV_RESULT_ACCEPTED
        if cmd == ML.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._request_mode(px4.RTL, now)
        if cmd == ML.MAV_CMD_DO_SET_MODE:
            if not _ival(p[0]) & ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return ML.MAV_RESULT_UNSUPPORTED
            main, sub = _ival(p[1]), _ival(p[2])
            return self._request_mode((main, sub if main == px4.MAIN_AUTO else 0), now)
        if cmd == ML.MAV_CMD_DO_CHANGE_SPEED:
            if math.isfinite(p[1]) and p[1] > 0:
                self.cruise_speed = float(p[1])
            return ML.MAV_RESULT_ACCEPTED
        if cmd == ML.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, iv = _ival(p[0]), (p[1] if math.isfinite(p[1]) else 0.0)
            lk = self.links[link]
            if mid not in _BUILDERS:
                return ML.MAV_RESULT_DENIED
            if iv < 0:
                lk.intervals.pop(mid, None)
                lk.next_due.pop(mid, None)
            else:
                seconds = lk.default_intervals.get(mid, 0.0) if iv == 0 else iv * 1e-6
                if seconds <= 0:
                    lk.intervals.pop(mid, None)
                    lk.next_due.pop(mid, None)
                else:
                    lk.intervals[mid] = seconds
                    lk.next_due[mid] = now
            return ML.MAV_RESULT_ACCEPTED
        if cmd == ML.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = _ival(p[0])
            iv = self.links[link].intervals.get(mid)
            us = -1 if mid not in _BUILDERS else (0 if iv is None else int(round(iv * 1e6)))
            self._emit(link, self.links[link].mav.message_interval_encode(mid, us))
            return ML.MAV_RESULT_ACCEPTED
        if cmd == ML.MAV_CMD_REQUEST_MESSAGE:
            return self._send_requested(link, _ival(p[0]), now)
        if cmd == ML.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._send_requested(link, ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now)
        if cmd == ML.MAV_CMD_GET_HOME_POSITION:
            return self._send_requested(link, ML.MAVLINK_MSG_ID_HOME_POSITION, now)
        return ML.MAV_RESULT_UNSUPPORTED

    def _arm_command(self, p: tuple, now: float) -> int:
        forced = _ival(p[1]) == 21196
        if p[0] >= 0.5:
            if self.armed:
                return _ML.MAV_RESULT_ACCEPTED
            reason = self._arm_denied_reason(now)
            if reason and not forced:
                self.statustext(_ML.MAV_SEVERITY_CRITICAL, f"Arming denied: {reason}", now)
                return _ML.MAV_RESULT_TEMPORARILY_REJECTED
            self.armed = True
            self.has_flown = False
            self._ground_time = 0.0
            self.statustext(_ML.MAV_SEVERITY_INFO, "Armed by external command", now)
            return _ML.MAV_RESULT_ACCEPTED
        if not self.armed:
            return _ML.MAV_RESULT_ACCEPTED
        if self.in_air and not forced:
            self.statustext(_ML.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed", now)
            return _ML.MAV_RESULT_TEMPORARILY_REJECTED
        self._disarm("external command", now)
        return _ML.MAV_RESULT_ACCEPTED

    def _arm_denied_reason(self, now: float) -> str | None:
        if not self.gps_ok:
            return "no valid global position"
        if self.battery <= self.param("BAT_CRIT_THR"):
            return "battery critically low"
        if self.mode == px4.OFFBOARD and not self.offboard_available(now):
            return "no offboard signal"
        return None

    def _disarm(self, why: str, now: float) -> None:
        self.armed = False
        if not self.in_air:
            self.vn = self.ve = self.vd = 0.0
        self.statustext(_ML.MAV_SEVERITY_INFO, f"Disarmed by {why}", now)

    def _takeoff(self, alt_amsl: float, now: float) -> int:
        if not self.gps_ok:
            self.statustext(_ML.MAV_SEVERITY_CRITICAL, "Takeoff denied: no valid position", now)
            return _ML.MAV_RESULT_DENIED
        minimum = self.param("MIS_TAKEOFF_ALT")
        rel = alt_amsl - self.home_alt if math.isfinite(alt_amsl) else minimum
        if rel < minimum:
            if math.isfinite(alt_amsl):
                self.statustext(_ML.MAV_SEVERITY_INFO, "Using minimum takeoff altitude", now)
            rel = minimum
        self._takeoff_alt = rel
        self._hold = (self.n, self.e, self.d)
        self._set_mode(px4.TAKEOFF, now)
        return _ML.MAV_RESULT_ACCEPTED

    def _request_mode(self, mode: tuple[int, int], now: float) -> int:
        if mode not in px4.SUPPORTED_MODES:
            return _ML.MAV_RESULT_UNSUPPORTED
        if mode == self.mode:
            return _ML.MAV_RESULT_ACCEPTED
        if not self.gps_ok and mode != px4.LAND:
            self.statustext(_ML.MAV_SEVERITY_CRITICAL, f"Switching to {px4.mode_name(mode)} denied: no position",
                            now)
            return _ML.MAV_RESULT_DENIED
        if mode == px4.OFFBOARD and not self.offboard_available(now):
            self.statustext(_ML.MAV_SEVERITY_CRITICAL, "Switching to Offboard denied: no offboard signal", now)
            return _ML.MAV_RESULT_DENIED
        if mode == px4.TAKEOFF:
            return self._takeoff(math.nan, now)
        self._set_mode(mode, now)
        return _ML.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------- camera
    def _camera_command(self, link: int, cmd: int, p: tuple, now: float) -> int:
        ML = _ML
        if cmd == ML.MAV_CMD_IMAGE_START_CAPTURE:
            interval, total, seq = (p[1] if math.isfinite(p[1]) else 0.0), _ival(p[2]), _ival(p[3])
            if interval < 0 or total < 0:
                return ML.MAV_RESULT_DENIED
            if total == 1 and seq > 0 and seq == self._capture_seq:
                return ML.MAV_RESULT_ACCEPTED  # a retransmitted single-capture command
            self._capture_seq = seq
            if total == 0 and interval == 0:
                total = 1
            self._capture_interval = interval
            self._capture_left = total if total > 0 else -1
            self._capture_next = now
            self._camera_tick(now)
            return ML.MAV_RESULT_ACCEPTED
        if cmd == ML.MAV_CMD_IMAGE_STOP_CAPTURE:
            self._capture_left = 0
            self._capture_next = math.inf
            return ML.MAV_RESULT_ACCEPTED
        mid = {ML.MAV_CMD_REQUEST_CAMERA_INFORMATION: ML.MAVLINK_MSG_ID_CAMERA_INFORMATION,
               ML.MAV_CMD_REQUEST_CAMERA_SETTINGS: ML.MAVLINK_MSG_ID_CAMERA_SETTINGS,
               ML.MAV_CMD_REQUEST_STORAGE_INFORMATION: ML.MAVLINK_MSG_ID_STORAGE_INFORMATION,
               ML.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS: ML.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS}.get(cmd)
        if mid is None:  # MAV_CMD_REQUEST_MESSAGE
            mid = _ival(p[0])
        self._emit(link, self._camera_message(self.links[link], mid, now), camera=True)
        return ML.MAV_RESULT_ACCEPTED

    def _camera_message(self, lk: Link, mid: int, now: float) -> Any:
        ms = self._boot_ms(now)
        if mid == _ML.MAVLINK_MSG_ID_CAMERA_INFORMATION:
            return lk.cam.camera_information_encode(
                ms, list(b"covphoto".ljust(32, b"\0")), list(b"sim camera".ljust(32, b"\0")), 1, 4.0, 6.4, 4.8,
                640, 480, 0, _ML.CAMERA_CAP_FLAGS_CAPTURE_IMAGE, 0, b"")
        if mid == _ML.MAVLINK_MSG_ID_CAMERA_SETTINGS:
            return lk.cam.camera_settings_encode(ms, _ML.CAMERA_MODE_IMAGE)
        if mid == _ML.MAVLINK_MSG_ID_STORAGE_INFORMATION:
            return lk.cam.storage_information_encode(ms, 1, 1, _ML.STORAGE_STATUS_READY, 1e5, 0.0, 1e5, 100.0, 100.0)
        busy = self._capture_left != 0
        return lk.cam.camera_capture_status_encode(ms, 2 if busy and self._capture_interval > 0 else int(busy), 0,
                                                   self._capture_interval, 0, 1e5, self.image_index)

    def _camera_tick(self, now: float) -> None:
        while self._capture_left != 0 and now >= self._capture_next:
            self.capture_queue.append(self._capture_request(now))
            if self._capture_left > 0:
                self._capture_left -= 1
            if self._capture_left == 0:
                self._capture_next = math.inf
                break
            # interval 0 with a count: take them back to back
            self._capture_next += self._capture_interval

    def _quaternion(self) -> tuple[float, float, float, float]:
        roll, pitch, yaw = self._attitude()
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)

    def _capture_request(self, now: float) -> CaptureRequest:
        lat, lon, alt = self.geodetic()
        req = CaptureRequest(self.sysid, self.image_index, self.east, self.north, self.alt, self.yaw,
                             self._boot_ms(now), int(time.time() * 1e6), int(round(lat * 1e7)),
                             int(round(lon * 1e7)), int(round(alt * 1000)), int(round(self.alt * 1000)),
                             self._quaternion())
        self.image_index += 1
        return req

    def take_captures(self) -> list[CaptureRequest]:
        """Return and clear the images the camera has been triggered to take."""
        q, self.capture_queue = self.capture_queue, []
        return q

    def capture_done(self, req: CaptureRequest) -> None:
        """Report a rendered (or failed) capture: sends CAMERA_IMAGE_CAPTURED on every link."""
        url = ("file://" + req.path).encode() if req.path else b""
        result = 1 if req.ok else 0
        self._emit_all(lambda lk: lk.cam.camera_image_captured_encode(
            req.time_boot_ms, req.time_utc, 0, req.lat, req.lon, req.alt_mm, req.relative_alt_mm, list(req.q),
            req.image_index, result, url[:205]), camera=True)

    # --------------------------------------------------------------- telemetry
    def _attitude(self) -> tuple[float, float, float]:
        # Tilt that produces the current horizontal acceleration, in the body frame.
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        fwd = c * self.an + s * self.ae
        right = -s * self.an + c * self.ae
        return math.atan2(right, GRAVITY), -math.atan2(fwd, GRAVITY), self.yaw

    def _noisy(self) -> tuple[float, float, float]:
        sd = self.options.position_noise
        if sd <= 0:
            return self.n, self.e, self.d
        g = self._rng.gauss
        return self.n + g(0.0, sd), self.e + g(0.0, sd), self.d + g(0.0, sd)

    def _heartbeat(self, lk: Link, now: float) -> Any:
        ML = _ML
        base = ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | ML.MAV_MODE_FLAG_STABILIZE_ENABLED
        # Every mode flown here is position-controlled: PX4 flags those GUIDED.
        base |= ML.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode[0] == px4.MAIN_AUTO:
            base |= ML.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= ML.MAV_MODE_FLAG_SAFETY_ARMED
        status = ML.MAV_STATE_ACTIVE if self.armed else ML.MAV_STATE_STANDBY
        return lk.mav.heartbeat_encode(ML.MAV_TYPE_QUADROTOR, ML.MAV_AUTOPILOT_PX4, base, px4.custom_mode(self.mode),
                                       status)

    def _sys_status(self, lk: Link, now: float) -> Any:
        health = _HEALTH_BITS
        if not self.gps_ok:
            health &= ~(_ML.MAV_SYS_STATUS_SENSOR_GPS | _ML.MAV_SYS_STATUS_PREARM_CHECK)
        if self.battery <= self.param("BAT_CRIT_THR"):
            health &= ~(_ML.MAV_SYS_STATUS_SENSOR_BATTERY | _ML.MAV_SYS_STATUS_PREARM_CHECK)
        if self.armed:
            health &= ~_ML.MAV_SYS_STATUS_PREARM_CHECK  # PX4 reports pre-arm checks only while disarmed
        volts = 4 * (3.5 + 0.7 * self.battery)
        return lk.mav.sys_status_encode(_HEALTH_BITS, _HEALTH_BITS, health, 200, int(volts * 1000),
                                        1000 if self.armed else 50, int(round(self.battery * 100)), 0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self, lk: Link, now: float) -> Any:
        return lk.mav.extended_sys_state_encode(_ML.MAV_VTOL_STATE_UNDEFINED, self.landed_state)

    def _attitude_msg(self, lk: Link, now: float) -> Any:
        roll, pitch, yaw = self._attitude()
        return lk.mav.attitude_encode(self._boot_ms(now), roll, pitch, yaw, 0.0, 0.0, self.yaw_rate)

    def _local_position(self, lk: Link, now: float) -> Any:
        n, e, d = self._noisy()
        return lk.mav.local_position_ned_encode(self._boot_ms(now), n, e, d, self.vn, self.ve, self.vd)

    def _global_position(self, lk: Link, now: float) -> Any:
        n, e, d = self._noisy()
        lat = self.home_lat + math.degrees((self.start_north + n) / EARTH_RADIUS)
        lon = self.home_lon + math.degrees((self.start_east + e) / (EARTH_RADIUS * self._cos_lat0))
        hdg = int(round(math.degrees(self.yaw) * 100)) % 36000
        return lk.mav.global_position_int_encode(
            self._boot_ms(now), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((self.home_alt - d) * 1000)),
            int(round(-d * 1000)), int(round(self.vn * 100)), int(round(self.ve * 100)), int(round(self.vd * 100)),
            hdg)

    def _home_position(self, lk: Link, now: float) -> Any:
        lat = self.home_lat + math.degrees(self.start_north / EARTH_RADIUS)
        lon = self.home_lon + math.degrees(self.start_east / (EARTH_RADIUS * self._cos_lat0))
        return lk.mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(self.home_alt * 1000)),
                                           0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                           int((now - self.boot) * 1e6))

    def _autopilot_version(self, lk: Link, now: float) -> Any:
        return lk.mav.autopilot_version_encode(_CAPABILITIES, _PX4_VERSION, _PX4_VERSION, 0, 0, [0] * 8, [0] * 8,
                                               [0] * 8, 0x26AC, 0x0011, 0x5157_0000 + self.sysid)

    def _send_requested(self, link: int, mid: int, now: float) -> int:
        builder = _BUILDERS.get(mid)
        if builder is None:
            return _ML.MAV_RESULT_DENIED
        self._emit(link, builder(self, self.links[link], now))
        return _ML.MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------- physics
    def _controller(self) -> tuple[float, float, float, float | None, float | None]:
        """Commanded NED velocity and (yaw target | yaw rate) for the current mode."""
        vmax = self.param("MPC_XY_VEL_MAX")
        cruise = min(vmax, self.cruise_speed or self.param("MPC_XY_CRUISE"))
        up, dn = self.param("MPC_Z_VEL_MAX_UP"), self.param("MPC_Z_VEL_MAX_DN")
        if not self.armed:
            return 0.0, 0.0, (0.0 if not self.in_air else 5.0), None, None
        mode = self.mode
        hn, he, hd = self._hold
        if mode == px4.OFFBOARD and self.setpoint is not None:
            sp = self.setpoint
            v = []
            cur = (self.n, self.e, self.d)
            now_v = (self.vn, self.ve, self.vd)
            for k in range(3):
                if sp.pos[k] is not None:
                    vk = (sp.pos[k] - cur[k]) + (sp.vel[k] or 0.0)
                elif sp.vel[k] is not None:
                    vk = sp.vel[k]
                elif sp.acc[k] is not None:
                    vk = now_v[k] + sp.acc[k] * self.options.tau
                else:
                    vk = 0.0
                v.append(vk)
            vn, ve = _clip_norm2(v[0], v[1], vmax)
            return vn, ve, _clip(v[2], -up, dn), sp.yaw, sp.yaw_rate
        if mode == px4.TAKEOFF:
            vn, ve = _clip_norm2(hn - self.n, he - self.e, cruise)
            vd = _clip(-self._takeoff_alt - self.d, -self.param("MPC_TKO_SPEED"), dn)
            return vn, ve, vd, None, None
        if mode == px4.LAND:
            vn, ve = _clip_norm2(hn - self.n, he - self.e, cruise)
            return vn, ve, self.param("MPC_LAND_SPEED"), None, None
        if mode == px4.RTL:
            ret_alt = max(self.param("RTL_RETURN_ALT"), 0.0)
            if self._rtl_phase == 0:
                self._rtl_alt = max(self.alt, ret_alt)
                self._rtl_phase = 1
            if self._rtl_phase == 1:
                vd = _clip(-self._rtl_alt - self.d, -up, dn)
                if abs(self.alt - self._rtl_alt) < 0.3:
                    self._rtl_phase = 2
                return 0.0, 0.0, vd, None, None
            if self._rtl_phase == 2:
                vn, ve = _clip_norm2(-self.n, -self.e, cruise)
                if math.hypot(self.n, self.e) < 0.3:
                    self._rtl_phase = 3
                return vn, ve, _clip(-self._rtl_alt - self.d, -up, dn), None, None
            vn, ve = _clip_norm2(-self.n, -self.e, 1.0)
            return vn, ve, self.param("MPC_LAND_SPEED"), None, None
        # LOITER / POSCTL (no RC: hold) / OFFBOARD without a setpoint yet
        if not self.in_air:
            return 0.0, 0.0, 0.0, None, None
        vn, ve = _clip_norm2(hn - self.n, he - self.e, cruise)
        return vn, ve, _clip(hd - self.d, -up, dn), None, None

    def _step(self, dt: float, now: float) -> None:
        vn_c, ve_c, vd_c, yaw_sp, yaw_rate_sp = self._controller()
        tau = self.options.tau
        an, ae = _clip_norm2((vn_c - self.vn) / tau, (ve_c - self.ve) / tau, self.param("MPC_ACC_HOR"))
        ad = _clip((vd_c - self.vd) / tau, -self.options.acc_vertical, self.options.acc_vertical)
        if not self.armed and not self.in_air:
            an = ae = ad = 0.0
            self.vn = self.ve = self.vd = 0.0
        self.an, self.ae, self.ad = an, ae, ad
        self.vn += an * dt
        self.ve += ae * dt
        self.vd += ad * dt
        self.n += self.vn * dt
        self.e += self.ve * dt
        self.d += self.vd * dt
        if yaw_sp is not None:
            self.yaw_rate = _clip(2.0 * _wrap(yaw_sp - self.yaw), -1.5, 1.5)
        elif yaw_rate_sp is not None:
            self.yaw_rate = _clip(yaw_rate_sp, -3.0, 3.0)
        else:
            self.yaw_rate = 0.0
        if self.armed or self.in_air:
            self.yaw = _wrap(self.yaw + self.yaw_rate * dt)
        # ground contact and the land detector
        if self.d >= 0.0:
            self.d = 0.0
            if self.vd > 0.0:
                self.vd = 0.0
            if self.in_air and (self.mode in (px4.LAND, px4.RTL) or vd_c >= 0.0 or not self.armed):
                self.landed_state = _ML.MAV_LANDED_STATE_ON_GROUND
                self.vn = self.ve = 0.0
                self._ground_time = 0.0
            if not self.in_air:
                self.vn = self.ve = 0.0
        elif self.d < -0.1 and not self.in_air:
            self.landed_state = _ML.MAV_LANDED_STATE_IN_AIR
            self.has_flown = True
        if self.in_air:
            if self.mode == px4.TAKEOFF and self.alt < self._takeoff_alt - 0.1:
                self.landed_state = _ML.MAV_LANDED_STATE_TAKEOFF
            elif self.mode == px4.LAND or (self.mode == px4.RTL and self._rtl_phase == 3):
                self.landed_state = _ML.MAV_LANDED_STATE_LANDING
            else:
                self.landed_state = _ML.MAV_LANDED_STATE_IN_AIR
        if self.mode == px4.TAKEOFF and self.armed and abs(self.alt - self._takeoff_alt) < 0.1:
            self._set_mode(px4.LOITER, now)
        self._timers(dt, now)

    def _timers(self, dt: float, now: float) -> None:
        if self.armed:
            self.battery = max(0.0, self.battery - self.battery_drain * dt)
            self._battery_failsafe(now)
        if self.armed and not self.in_air:
            self._ground_time += dt
            limit = self.param("COM_DISARM_LAND") if self.has_flown else self.param("COM_DISARM_PRFLT")
            if limit > 0 and self._ground_time >= limit and self.mode != px4.TAKEOFF:
                self._disarm("landing" if self.has_flown else "preflight auto-disarm timeout", now)
        if self.mode == px4.OFFBOARD and now - self._sp_last > self.param("COM_OF_LOSS_T"):
            action = int(self.param("COM_OBL_RC_ACT"))
            target, name = {3: (px4.RTL, "Return"), 4: (px4.LAND, "Land")}.get(action, (px4.LOITER, "Hold"))
            self.statustext(_ML.MAV_SEVERITY_CRITICAL,
                            f"Failsafe activated: no offboard signal, switching to {name}", now)
            self._set_mode(target, now)

    def _battery_failsafe(self, now: float) -> None:
        b = self.battery
        levels = ((self.param("BAT_EMERGEN_THR"), 3), (self.param("BAT_CRIT_THR"), 2), (self.param("BAT_LOW_THR"), 1))
        level = next((lv for thr, lv in levels if b <= thr), 0)
        if level <= self._bat_warned:
            return
        self._bat_warned = level
        action = int(self.param("COM_LOW_BAT_ACT"))
        text = {1: "Low battery level!", 2: "Critical battery level!", 3: "Emergency battery level!"}[level]
        self.statustext(_ML.MAV_SEVERITY_CRITICAL if level > 1 else _ML.MAV_SEVERITY_WARNING, text, now)
        if not self.in_air:
            return
        if level == 3 and action in (2, 3):
            self._set_mode(px4.LAND, now)
        elif level == 2 and action == 3 and self.mode != px4.LAND:
            self._set_mode(px4.RTL, now)
        elif level == 2 and action == 2:
            self._set_mode(px4.LAND, now)

    # ------------------------------------------------------------------ update
    def update(self, now: float) -> float:
        """Advance physics (fixed steps) and emit every telemetry message that is due.

        Returns
        -------
        float
            The next time at which something is due (the fleet sleeps until then).
        """
        dt = self._dt
        while self._t_phys + dt <= now:
            self._t_phys += dt
            self._step(dt, self._t_phys)
        if self._capture_left != 0:
            self._camera_tick(now)
        nxt = self._t_phys + dt
        for i, lk in enumerate(self.links):
            due = lk.next_due
            for mid, t in due.items():
                if t <= now:
                    self._emit(i, _BUILDERS[mid](self, lk, now))
                    if mid == _ML.MAVLINK_MSG_ID_HEARTBEAT:
                        self._emit(i, lk.cam.heartbeat_encode(_ML.MAV_TYPE_CAMERA, _ML.MAV_AUTOPILOT_INVALID, 0, 0,
                                                              _ML.MAV_STATE_ACTIVE), camera=True)
                    iv = lk.intervals[mid]
                    t += iv
                    if t <= now:
                        t = now + iv
                    due[mid] = t
                if t < nxt:
                    nxt = t
        if self._capture_next < nxt:
            nxt = self._capture_next
        return nxt


_BUILDERS: dict[int, Callable[[Vehicle, Link, float], Any]] = {
    _ML.MAVLINK_MSG_ID_HEARTBEAT: Vehicle._heartbeat,
    _ML.MAVLINK_MSG_ID_SYS_STATUS: Vehicle._sys_status,
    _ML.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: Vehicle._extended_sys_state,
    _ML.MAVLINK_MSG_ID_ATTITUDE: Vehicle._attitude_msg,
    _ML.MAVLINK_MSG_ID_LOCAL_POSITION_NED: Vehicle._local_position,
    _ML.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: Vehicle._global_position,
    _ML.MAVLINK_MSG_ID_HOME_POSITION: Vehicle._home_position,
    _ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION: Vehicle._autopilot_version,
}
