"""An observer of a PX4 SITL fleet that shares nothing with the code under test.

It listens on PX4's GCS link (every instance sends it to UDP 14550 + PORT_SHIFT), a different link from the
offboard links ``covphoto fly`` uses, reads each vehicle's own GLOBAL_POSITION_INT and HEARTBEAT, converts
the fixes to the region frame with :func:`covphoto.geodesy.geodetic_to_enu` about the mission's origin, and
measures what the separation guarantee is about: the smallest distance between two vehicles, how far any vehicle
went outside Q, and the altitude error while the vehicles are in OFFBOARD (the coverage phase).

Nothing of ``mission/`` is used here: the sockets, the MAVLink parsing and the geometry are its own, so a
bug in the flight code cannot hide itself from the measurement.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from covphoto import Region
from covphoto.geodesy import geodetic_to_enu


@dataclass
class Track:
    """What one vehicle said about itself on the GCS link."""

    sysid: int
    t: list[float] = field(default_factory=list)  # wall-clock seconds (time.monotonic) of each fix
    lla: list[tuple[float, float, float]] = field(default_factory=list)  # lat, lon degrees, alt m AMSL
    modes: list[tuple[float, str, bool]] = field(default_factory=list)  # (t, PX4 mode, armed) per heartbeat
    addr: tuple[str, int] | None = None
    vz: list[float] = field(default_factory=list)  # m/s, down (GLOBAL_POSITION_INT.vz)
    #: (t, text) of each STATUSTEXT in which PX4 says its own (simulated) sensors gave no data
    sensor_faults: list[tuple[float, str]] = field(default_factory=list)


#: How PX4's health checks say that a sensor's data stopped (STATUSTEXT).  Seen on PX4 SIH in this repository's
#: CI on 2 cores just after a take-off, on one of three instances: baro and compass at once, then "Battery
#: unhealthy", a failsafe and a landing -- the simulator's own sensors, which nothing covphoto sends touches.
SENSOR_FAULT = "No valid data from"


def px4_mode(custom_mode: int) -> str:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == 6:
        return "OFFBOARD"
    if main == 4:
        return {2: "AUTO.TAKEOFF", 3: "AUTO.LOITER", 5: "AUTO.RTL", 6: "AUTO.LAND"}.get(sub, f"AUTO.{sub}")
    return f"MODE{main}"


@dataclass(frozen=True)
class Measured:
    """The observer's measurements over a flight (metres).

    ``min_separation``: smallest horizontal distance between two vehicles at the same moment, while both are
    armed (in flight, from arming to the disarm after touchdown);
    ``max_outside``: how far the furthest fix in flight (armed) was outside Q (0 if always inside);
    ``max_altitude_error``: the largest |altitude above the take-off point - target| in the coverage phase: in
    OFFBOARD, from when every vehicle is in OFFBOARD until the landing descent (flown in OFFBOARD) starts;
    ``offboard_s``: vehicle-seconds spent in OFFBOARD (summed over the vehicles); ``fixes``: GLOBAL_POSITION_INT heard per vehicle;
    ``closest``: when and where the smallest distance was seen (for a failure message);
    ``min_separation_not_landing``: the smallest distance outside the moments both are in AUTO.LAND.
    """

    min_separation: float
    max_outside: float
    max_altitude_error: float
    offboard_s: float
    fixes: dict[int, int]
    closest: str = ""
    #: the smallest distance leaving out the moments when both vehicles are in AUTO.LAND (PX4's touchdown)
    min_separation_not_landing: float = float("inf")


class Observer:
    """Listen to every vehicle's GCS link on ``port`` and keep its fixes (a background thread).

    Parameters
    ----------
    port
        UDP port PX4's GCS link sends to (14550 + PORT_SHIFT).
    rate_hz
        GLOBAL_POSITION_INT rate asked of each vehicle on this link (SET_MESSAGE_INTERVAL; affects this link only).
    """

    def __init__(self, port: int, rate_hz: float = 20.0) -> None:
        self.port = port
        self.rate_hz = rate_hz
        self.tracks: dict[int, Track] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", port))
        self._sock.settimeout(0.2)
        self._parsers: dict[tuple[str, int], mavlink.MAVLink] = {}
        self._out = mavlink.MAVLink(None, srcSystem=254, srcComponent=191)
        self._asked: set[int] = set()
        self._thread = threading.Thread(target=self._run, name="px4 observer", daemon=True)

    def __enter__(self) -> "Observer":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()

    def _run(self) -> None:
        last_ask = 0.0
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(65535)
            except TimeoutError:
                data, addr = b"", None
            except OSError:
                return
            now = time.monotonic()
            if addr is not None:
                p = self._parsers.setdefault(addr, mavlink.MAVLink(None))
                try:
                    msgs = p.parse_buffer(data) or []
                except mavlink.MAVError:
                    msgs = []
                for m in msgs:
                    self._take(m, addr, now)
            if now - last_ask > 2.0:  # (re)ask every vehicle heard for its fixes at our rate
                last_ask = now
                self._ask()

    def _take(self, m, addr, now: float) -> None:
        sid, comp = m.get_srcSystem(), m.get_srcComponent()
        if comp != 1:
            return
        with self._lock:
            tr = self.tracks.setdefault(sid, Track(sid))
            tr.addr = addr
            t = m.get_type()
            if t == "GLOBAL_POSITION_INT":
                tr.t.append(now)
                tr.lla.append((m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
                tr.vz.append(m.vz * 1e-2)
            elif t == "HEARTBEAT" and m.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                tr.modes.append((now, px4_mode(m.custom_mode), bool(m.base_mode & 128)))
            elif t == "STATUSTEXT" and SENSOR_FAULT in m.text:
                tr.sensor_faults.append((now, m.text))

    def sensor_faults(self) -> dict[int, list[str]]:
        """What each vehicle said of its own sensors failing (PX4 SIH: "No valid data from Baro 0")."""
        with self._lock:
            return {sid: [text for _, text in tr.sensor_faults] for sid, tr in self.tracks.items()
                    if tr.sensor_faults}

    def _ask(self) -> None:
        with self._lock:
            targets = [(tr.sysid, tr.addr) for tr in self.tracks.values() if tr.addr is not None]
        for sid, addr in targets:
            msg = self._out.command_long_encode(sid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e6 / self.rate_hz,
                                                0, 0, 0, 0, 0)
            try:
                self._sock.sendto(msg.pack(self._out), addr)
            except OSError:
                pass

    def wait_for(self, n: int, timeout: float = 30.0) -> None:
        """Block until ``n`` vehicles have sent fixes."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if sum(1 for tr in self.tracks.values() if tr.t) >= n:
                    return
            time.sleep(0.1)
        raise TimeoutError(f"observer: fewer than {n} vehicles heard on UDP {self.port} in {timeout:g} s")

    # -- measurements -----------------------------------------------------------------------------------

    def measure(self, origin: tuple[float, float, float], vertices: np.ndarray, altitude: float,
                sysids: list[int] | None = None, coverage_until: float | None = None) -> Measured:
        """The :class:`Measured` of the flight so far (region frame about ``origin``, Q = ``vertices``;
        ``coverage_until``: see :func:`measure_tracks`)."""
        with self._lock:
            tracks = [Track(tr.sysid, list(tr.t), list(tr.lla), list(tr.modes), vz=list(tr.vz))
                      for tr in self.tracks.values()
                      if sysids is None or tr.sysid in sysids]
        return measure_tracks(tracks, origin, vertices, altitude, coverage_until)


def measure_tracks(tracks_in: list[Track], origin: tuple[float, float, float], vertices: np.ndarray,
                   altitude: float, coverage_until: float | None = None) -> Measured:
    """The :class:`Measured` of recorded tracks (pure: the observer's arithmetic, testable without PX4).

    ``coverage_until`` (the fixes' clock): where the coverage phase ended, when known (the fleet said it had
    converged); the altitude error is measured up to it, not through the return over the take-off points.
    """
    tracks = {tr.sysid: (np.array(tr.t), np.array(tr.lla), list(tr.modes)) for tr in tracks_in if tr.t}
    region = Region(np.asarray(vertices, dtype=float))
    enu = {k: geodetic_to_enu(lla[:, 0], lla[:, 1], lla[:, 2], origin) for k, (_, lla, _) in tracks.items()}
    # outside Q in flight only, as the separation: while armed.  A disarmed vehicle sits on the ground and its
    # estimate wanders (0.8 m in 10 s after touchdown seen on PX4 SITL) without anything flying
    outside = 0.0
    for k, e in enu.items():
        flying = _armed(tracks[k][2], tracks[k][0])
        if flying.any():
            outside = max(outside, float(max(0.0, region.signed_distance(e[flying, :2]).max())))

    # altitude above the take-off point: the AMSL altitude of the fixes before the first arming
    alt_err, offboard_s = 0.0, 0.0
    # the coverage phase begins once every vehicle is up in OFFBOARD: each climbs in OFFBOARD from the ground (or
    # enters it once up, after an AUTO.TAKEOFF) and holds its take-off point there until the last one is up
    ground_alt: dict[int, float] = {}
    up_at: list[float] = []
    for k, (t, lla, modes) in tracks.items():
        armed_at = next((tm for tm, _, armed in modes if armed), None)
        ground = lla[t < armed_at, 2] if armed_at is not None else lla[:, 2]
        if not len(ground):
            continue
        ground_alt[k] = z0 = float(np.median(ground[-20:]))
        up = _in_mode(t, modes, "OFFBOARD") & (np.abs(lla[:, 2] - z0 - altitude) <= UP_WITHIN_M)
        if up.any():
            up_at.append(float(t[up][0]))
    all_in = max(up_at, default=float("inf"))
    for k, (t, lla, modes) in tracks.items():
        if k not in ground_alt:
            continue
        z0 = ground_alt[k]
        # the coverage phase: OFFBOARD until the landing descent starts (covphoto descends in OFFBOARD)
        off = _in_mode(t, modes, "OFFBOARD")
        vz = next(tr.vz for tr in tracks_in if tr.sysid == k)
        if len(vz) == len(t):
            off &= t < _descent_start(t, np.array(vz), off)
        if off.any():
            offboard_s += float(np.sum(np.diff(t)[off[1:]]))
        off &= t >= all_in
        if coverage_until is not None:
            off &= t < coverage_until
        if off.any():
            alt_err = max(alt_err, float(np.abs(lla[off, 2] - z0 - altitude).max()))

    # pairwise distance on a common 20 Hz grid, each vehicle only inside the span it was heard
    sep, closest, sep_nl = float("inf"), "", float("inf")
    t_first = min(float(v[0][0]) for v in tracks.values()) if tracks else 0.0
    keys = sorted(enu)
    for a in range(len(keys)):
        for b in range(a + 1, len(keys)):
            ta, tb = tracks[keys[a]][0], tracks[keys[b]][0]
            lo, hi = max(ta[0], tb[0]), min(ta[-1], tb[-1])
            if hi <= lo:
                continue
            grid = np.arange(lo, hi, 0.05)
            # in flight: while both are armed.  A disarmed vehicle has landed and is out of the flight (a
            # landing vehicle came within 0.93 m of one already disarmed on the ground); the guarantee is
            # between vehicles that fly
            grid = grid[_armed(tracks[keys[a]][2], grid) & _armed(tracks[keys[b]][2], grid)]
            if not len(grid):
                continue
            pa = np.stack([np.interp(grid, ta, enu[keys[a]][:, j]) for j in (0, 1)], axis=1)
            pb = np.stack([np.interp(grid, tb, enu[keys[b]][:, j]) for j in (0, 1)], axis=1)
            d = np.linalg.norm(pa - pb, axis=1)
            landing = _in_mode(grid, tracks[keys[a]][2], "AUTO.LAND") & _in_mode(grid, tracks[keys[b]][2], "AUTO.LAND")
            if (~landing).any():
                sep_nl = min(sep_nl, float(d[~landing].min()))
            j = int(d.argmin())
            if d[j] < sep:
                sep = float(d[j])
                modes = [_mode_at(tracks[k][2], grid[j]) for k in (keys[a], keys[b])]
                closest = (f"systems {keys[a]} and {keys[b]} at t={grid[j] - t_first:.1f} s, at "
                           f"{np.round(pa[j], 2).tolist()} / {np.round(pb[j], 2).tolist()}, modes {modes}")
    return Measured(sep, outside, alt_err, offboard_s, {k: len(v[0]) for k, v in tracks.items()}, closest, sep_nl)


#: A vehicle is up once its altitude above its take-off point is this close to the target: half the flight's
#: 0.3 m tolerance, so the coverage phase starts once the climb is over, not while the vehicle still rises
#: through the tolerance band (at 0.3 m the first fixes of the phase were 0.32 m off, GLOBAL_POSITION_INT's
#: altitude noise on top, on PX4 SITL).
UP_WITHIN_M = 0.15


def _descent_start(t: np.ndarray, vz: np.ndarray, off: np.ndarray, rate: float = 0.4, window: float = 1.0) -> float:
    """Where a landing flown in OFFBOARD begins (inf if never): the first OFFBOARD fix from which the vehicle
    sank faster than ``rate`` m/s on average over the next ``window`` s, taken back to where that sinking (above
    0.15 m/s) began."""
    c = np.concatenate([[0.0], np.cumsum(vz)])
    end = np.searchsorted(t, t + window)
    n = end - np.arange(len(t))
    mean = np.where(n > 0, (c[end] - c[np.arange(len(t))]) / np.maximum(n, 1), 0.0)
    full = t + window <= t[-1]
    hit = np.flatnonzero(off & full & (mean > rate))
    if not len(hit):
        return float("inf")
    k = int(hit[0])
    while k > 0 and off[k - 1] and vz[k - 1] > 0.15:  # back to where the sinking began
        k -= 1
    return float(t[k])


def _mode_at(modes: list[tuple[float, str, bool]], t: float) -> str:
    before = [m for m in modes if m[0] <= t]
    return "?" if not before else f"{before[-1][1]}{'' if before[-1][2] else ' disarmed'}"


def _armed(modes: list[tuple[float, str, bool]], t: np.ndarray) -> np.ndarray:
    """For each time, whether the last heartbeat before it said armed."""
    if not modes:
        return np.zeros(len(t), bool)
    mt = np.array([m[0] for m in modes])
    armed = np.array([m[2] for m in modes])
    idx = np.searchsorted(mt, t, side="right") - 1
    return np.where(idx >= 0, armed[np.clip(idx, 0, None)], False)


def _in_mode(t: np.ndarray, modes: list[tuple[float, str, bool]], mode: str) -> np.ndarray:
    """For each fix time, whether the last heartbeat before it said ``mode``."""
    if not modes:
        return np.zeros(len(t), bool)
    mt = np.array([m[0] for m in modes])
    is_mode = np.array([m[1] == mode for m in modes])
    idx = np.searchsorted(mt, t, side="right") - 1
    return np.where(idx >= 0, is_mode[np.clip(idx, 0, None)], False)
