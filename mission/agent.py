"""``covphoto agent``: the decentralised form, one process per vehicle on its companion computer.

The agent flies only its own vehicle (``--system-id``).  It learns the others'
positions from the shared MAVLink network (their GLOBAL_POSITION_INT, as a
mavlink-router or a broadcast network delivers them, told apart by system id)
and computes its own velocity with the per-agent controller
(:meth:`covphoto.Coverage.control_agent`) and the per-agent half of the
safety filter (:func:`mission.safety.filter_agent`), so N agents reproduce the
centralised fleet's configuration without a central computer.

Story: connect, launch (the same :class:`~mission.offboard.Runner` as the fleet),
wait until every neighbour heard is under velocity control too, fly until its own
and every neighbour's speed stay below the threshold for the hold time, hold,
capture, land.  A neighbour silent for 3 s is forgotten (the rest re-cover Q).
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from covphoto.errors import InputError

HELP = "decentralised agent: fly one vehicle, learning the neighbours from the shared MAVLink network"

log = logging.getLogger("mission")

NEIGHBOUR_TIMEOUT_S = 3.0


@dataclass
class Neighbour:
    system_id: int
    lat: float = 0.0
    lon: float = 0.0
    alt: float = 0.0
    relative_alt: float = 0.0
    vel: tuple[float, float] = (0.0, 0.0)  # east, north m/s
    mode: str = "UNKNOWN"
    seen: float = -1e9


class NeighbourTable:
    """Every other vehicle heard on a link: GLOBAL_POSITION_INT and HEARTBEAT by system id."""

    def __init__(self, link: Any, own_id: int, clock: Any) -> None:
        self.own_id = own_id
        self.clock = clock
        self._lock = threading.Lock()
        self._n: dict[int, Neighbour] = {}
        link.subscribe_all(self._on_message)

    def _on_message(self, msg: Any) -> None:
        sid = msg.get_srcSystem()
        if sid == self.own_id or msg.get_srcComponent() != 1:
            return
        t = msg.get_type()
        if t not in ("GLOBAL_POSITION_INT", "HEARTBEAT"):
            return
        with self._lock:
            nb = self._n.setdefault(sid, Neighbour(sid))
            if t == "GLOBAL_POSITION_INT":
                nb.lat, nb.lon, nb.alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
                nb.relative_alt = msg.relative_alt * 1e-3
                nb.vel = (msg.vy * 0.01, msg.vx * 0.01)
                nb.seen = self.clock.now()
            elif msg.base_mode & 1:
                from mission.mavlink_vehicle import px4_mode_name

                nb.mode = px4_mode_name(msg.custom_mode)

    def fresh(self) -> list[Neighbour]:
        now = self.clock.now()
        with self._lock:
            return [Neighbour(**vars(nb)) for nb in self._n.values() if now - nb.seen <= NEIGHBOUR_TIMEOUT_S]


@dataclass
class AgentResult:
    """What one agent did (``covphoto agent --json``)."""

    name: str
    final: list[float] | None
    converged: bool
    reason: str
    step: str
    landed: bool
    neighbours: list[int]
    captures: list[dict]
    min_separation: float
    duration_s: float
    events: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = dict(vars(self))
        d["min_separation"] = self.min_separation if np.isfinite(self.min_separation) else None
        return d


def run_agent(cfg: Any, coverage: Any, vehicle: Any, neighbours: NeighbourTable, origin: Any, *,
              clock: Any, stop: threading.Event, altitude: float | None = None,
              recorder: Any | None = None) -> AgentResult:
    """Fly one vehicle with the per-agent controller until it and its neighbours are still.

    Parameters
    ----------
    cfg : MissionConfig
    coverage : covphoto.Coverage
    vehicle : Vehicle
        Our own vehicle.
    neighbours : NeighbourTable
        The others, heard on the shared network.
    origin : GeoPoint
        The fleet's region-frame origin (shared by every agent).
    """
    from mission.frame import geodetic_to_enu
    from mission.offboard import Runner, Step, Timeouts
    from mission.safety import SafetyLimits, fence_from_vertices, filter_agent

    from covphoto import recording

    rec = recorder if recorder is not None else recording.Recorder(None)
    t0 = clock.now()
    rec.log_region(cfg.vertices)
    if hasattr(coverage, "density"):  # a RemoteCoverage proxy may not carry them
        rec.log_density(coverage.density, coverage.region)
    cycle = 0
    runner = Runner(vehicle, cfg.altitude if altitude is None else altitude,
                    Timeouts(takeoff=cfg.step_timeout_s + 10, offboard=cfg.step_timeout_s / 2), clock)
    limits = SafetyLimits(dt=1.0 / cfg.rate_hz, max_speed=cfg.max_speed,
                          min_separation=cfg.min_separation + cfg.margin, fence=fence_from_vertices(cfg.vertices),
                          gamma=min(1.0, cfg.barrier_rate / cfg.rate_hz))
    min_sep = float("inf")
    converged, reason = False, "interrupted"
    heard: set[int] = set()
    final = None

    def others_now() -> tuple[np.ndarray, list[Neighbour]]:
        nbs = [nb for nb in neighbours.fresh() if nb.relative_alt > 0.2]
        if not nbs:
            return np.zeros((0, 2)), nbs
        enu = geodetic_to_enu(np.array([nb.lat for nb in nbs]), np.array([nb.lon for nb in nbs]),
                              np.array([nb.alt for nb in nbs]), origin)
        return enu[:, :2], nbs

    vehicle.set_origin(origin)
    if not runner.connect() or stop.is_set():
        return AgentResult(vehicle.name, None, False, runner.error or "interrupted", runner.step.value, False, [],
                           [], min_sep, clock.now() - t0, runner.events)
    try:
        if runner.launch():
            # start together: wait until every neighbour we hear is under velocity control too
            deadline = clock.now() + cfg.step_timeout_s
            log.info("%s: waiting for the neighbours to reach velocity control", vehicle.name)
            while not stop.is_set() and clock.now() < deadline:
                nbs = neighbours.fresh()
                if nbs and all(nb.mode == "OFFBOARD" for nb in nbs):
                    break
                clock.sleep(0.1)
            period = 1.0 / cfg.rate_hz
            start = clock.now()
            next_t = start
            still_since = None
            log.info("%s: flying with %d neighbours", vehicle.name, len(neighbours.fresh()))
            while True:
                if stop.is_set():
                    reason = "interrupted"
                    break
                now = clock.now()
                if now - start > cfg.converge_timeout_s:
                    converged, reason = True, "timeout"
                    break
                s = vehicle.state()
                if s.heartbeat_age > NEIGHBOUR_TIMEOUT_S:
                    reason = "own vehicle lost"
                    rec.log_event(now - t0, f"{vehicle.name}: own vehicle lost", "ERROR", vehicle=vehicle.name,
                                  kind="dropped")
                    runner.drop("no heartbeat")
                    break
                if s.mode != "OFFBOARD":
                    if not runner.restart_velocity_control():
                        reason = "left velocity control"
                        break
                    continue
                if s.battery is not None and s.battery < cfg.rtl_below:
                    reason = "low battery"
                    rec.log_event(now - t0, f"{vehicle.name}: low battery, returning home", "WARN",
                                  vehicle=vehicle.name, kind="failsafe")
                    runner.return_home()
                    break
                others, nbs = others_now()
                heard.update(nb.system_id for nb in nbs)
                p = s.position
                if len(others):
                    min_sep = min(min_sep, float(np.linalg.norm(others - p, axis=1).min()))
                    u_nom = coverage.control_agent(p, others, gain=cfg.gain, max_speed=cfg.max_speed)
                    u = filter_agent(p, u_nom, others, limits)
                else:
                    u = np.zeros(2)
                vehicle.set_velocity(u)
                # this agent's view: itself first, then the neighbours it heard (enqueued only)
                rec.log_step(cycle, np.vstack([p[None, :], others]) if len(others) else p[None, :],
                             radius=cfg.radius, time=now - t0,
                             labels=[vehicle.name] + [f"sys{nb.system_id}" for nb in nbs])
                rec.log_vehicle(now - t0, vehicle.name, (*p, s.altitude or 0.0),
                                0.0 if s.velocity is None else float(np.hypot(*s.velocity)), s.mode, s.armed,
                                s.connected)
                cycle += 1
                nb_speed = max((float(np.hypot(*nb.vel)) for nb in nbs), default=0.0)
                if max(float(np.linalg.norm(u)), nb_speed) < cfg.speed_threshold:
                    still_since = now if still_since is None else still_since
                    if now - still_since >= cfg.hold_s:
                        converged, reason = True, "converged"
                        log.info("%s: converged after %.1f s", vehicle.name, now - start)
                        break
                else:
                    still_since = None
                next_t += period
                delay = next_t - clock.now()
                if delay > 0:
                    clock.sleep(delay)
                elif delay < -period:
                    next_t = clock.now()
            if runner.step == Step.FLYING:
                if runner.hold():
                    s = vehicle.state()
                    final = None if s.position is None else [float(x) for x in s.position]
                    if converged and not stop.is_set():
                        n0 = len(vehicle.captures())
                        for _attempt in (1, 2):
                            vehicle.trigger_capture()
                            clock.sleep(0.1)
                            from mission.clock import wait_until

                            if wait_until(clock, lambda: len(vehicle.captures()) > n0, 5.0):
                                break
                            log.warning("%s: no capture reported, retrying once", vehicle.name)
        else:
            reason = runner.error or "launch failed"
    finally:
        if runner.step in (Step.FLYING, Step.HOLDING, Step.STARTING_OFFBOARD, Step.LANDING):
            runner.land()
    s = vehicle.state()
    if s.position is not None:
        rec.log_vehicle(clock.now() - t0, vehicle.name, (*s.position, s.altitude or 0.0), 0.0, s.mode, s.armed,
                        s.connected)
    for c in vehicle.captures():
        rec.log_event(clock.now() - t0, f"{vehicle.name} captured image {c.index}", vehicle=vehicle.name,
                      kind="capture")
    return AgentResult(vehicle.name, final, converged, reason, runner.step.value, s.landed, sorted(heard),
                       [c.to_dict() for c in vehicle.captures()], min_sep, clock.now() - t0, runner.events)


def configure(parser: argparse.ArgumentParser) -> None:
    from mission.fly import add_mission_flags

    parser.add_argument("mission", nargs="?", help="mission TOML file (default: the embedded phi1 mission)")
    parser.add_argument("--connect", required=True, metavar="URL",
                        help="the shared MAVLink network (e.g. a mavlink-router endpoint udpin://0.0.0.0:14550)")
    parser.add_argument("--system-id", type=int, required=True, help="system id of our own vehicle")
    add_mission_flags(parser, rate_help="control rate, Hz (default 20)")
    parser.add_argument("--origin", metavar="LAT,LON,ALT", help="region-frame origin (overrides the mission file)")
    parser.add_argument("--signing-key", metavar="HEX", help="MAVLink 2 signing key (64 hex digits)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    from covphoto import recording

    recording.add_args(parser)  # agent keeps its own --connect (its vehicle link); --url reaches a viewer


def run(args: argparse.Namespace) -> int:
    from mission.clock import MonotonicClock
    from mission.config import build_coverage
    from mission.fly import _setup_logging, build_config, stop_on_signals
    from mission.link import MavLink
    from mission.mavlink_vehicle import MavlinkVehicle
    from mission.vehicle import GeoPoint

    for name in ("connect_list", "backend", "sim"):
        setattr(args, name, None)
    url = args.connect
    args.connect = None
    cfg = build_config(args)
    if args.origin:
        try:
            lat, lon, alt = (float(x) for x in args.origin.split(","))
        except ValueError:
            raise InputError("--origin must be LAT,LON,ALT") from None
        cfg = cfg.with_overrides(origin=GeoPoint(lat, lon, alt))
    if not 1 <= args.system_id <= 255:
        raise InputError("--system-id must be in 1..255")
    key = None
    if args.signing_key:
        try:
            key = bytes.fromhex(args.signing_key)
        except ValueError:
            raise InputError("--signing-key must be hex") from None
        if len(key) != 32:
            raise InputError("--signing-key must be 32 bytes (64 hex digits)")
    _setup_logging()
    coverage = build_coverage(cfg)
    clock = MonotonicClock()
    stop = threading.Event()
    link = MavLink(url, source_component=191, signing_key=key)
    try:
        vehicle = MavlinkVehicle(link, args.system_id, origin=cfg.origin, clock=clock)
        table = NeighbourTable(link, args.system_id, clock)
        origin = cfg.origin
        if origin is None:
            vehicle.connect(20.0)
            origin = vehicle.state().home
            log.warning("agent: no origin given: using our own home; every agent must be given the same origin")
        from covphoto import recording
        from mission.compute import RemoteCoverage

        compute = RemoteCoverage(coverage)  # numpy off this process's GIL: the stream stays on time
        try:
            with stop_on_signals(stop):
                with recording.open(args, "covphoto", "agent") as rec:
                    res = run_agent(cfg, compute, vehicle, table, origin, clock=clock, stop=stop, recorder=rec)
        finally:
            compute.close()
        vehicle.close()
    finally:
        link.close()
    if args.json:
        print(json.dumps(res.to_dict()))
    else:
        print(f"{res.name}: {res.reason}, final {res.final}, {len(res.captures)} capture(s), landed={res.landed}")
    if stop.is_set():
        return 130 if res.landed else 1
    return 0 if res.converged and res.landed else 1
