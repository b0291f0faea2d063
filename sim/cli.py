"""``covphoto sim``: start N PX4-like MAVLink vehicles and print their endpoints."""

from __future__ import annotations

import argparse
import json
import sys
import time

from covphoto.errors import InputError

HELP = "run N simulated PX4 vehicles (MAVLink 2 on UDP) until interrupted"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``sim`` options to ``parser``."""
    parser.add_argument("--vehicles", "-n", type=int, default=1, help="number of vehicles (default 1)")
    parser.add_argument("--layout", default="grid",
                        help="start positions: grid, random, or a FILE of 'east north' lines (region frame, m)")
    parser.add_argument("--spacing", type=float, default=3.0, help="grid/random layout spacing, m (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="seed for the random layout, noise and faults")
    parser.add_argument("--home", default="47.397742,8.545594",
                        help="LAT,LON[,ALT] of the region-frame origin (default PX4 SITL's)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind and send to")
    parser.add_argument("--offboard-port", type=int, default=14540,
                        help="vehicle i sends to PORT+i, the offboard API port (default 14540)")
    parser.add_argument("--vehicle-port", type=int, default=14580,
                        help="vehicle i's own port is PORT+i (default 14580)")
    parser.add_argument("--gcs-port", type=int, default=14550, help="ground-station port (default 14550; 0 = off)")
    parser.add_argument("--free-ports", action="store_true", help="pick free ports instead of the PX4 defaults")
    parser.add_argument("--signing-key-file", help="file holding the 32-byte MAVLink 2 secret key (raw or hex)")
    parser.add_argument("--speed-limit", type=float, help="horizontal speed cap, m/s (MPC_XY_VEL_MAX)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="PX4 parameter override, repeatable (e.g. MIS_TAKEOFF_ALT=5)")
    parser.add_argument("--noise", type=float, default=0.0, help="std. dev. of reported position noise, m")
    parser.add_argument("--image-dir", help="where the camera writes images (default: a temporary directory)")
    faults = parser.add_argument_group("faults (apply to every vehicle, or to --fault-vehicle only)")
    faults.add_argument("--fault-vehicle", type=int, action="append", metavar="I",
                        help="index of a vehicle the faults apply to (repeatable; default all)")
    faults.add_argument("--loss", type=float, default=0.0, help="packet loss probability per datagram")
    faults.add_argument("--latency", type=float, default=0.0, help="one-way latency, s")
    faults.add_argument("--cut-at", type=float, help="cut the link at this time, s after start")
    faults.add_argument("--cut-for", type=float, help="duration of the link cut, s (default: for good)")
    faults.add_argument("--die-at", type=float, help="the vehicle dies at this time, s after start")
    faults.add_argument("--battery-drain", type=float, help="battery fraction lost per second while armed")
    parser.add_argument("--duration", type=float, help="stop after this many seconds (default: until Ctrl-C)")
    parser.add_argument("--json", action="store_true", help="print the endpoints as one JSON object")
    from covphoto import recording

    recording.add_args(parser)


def _read_layout(value: str, n: int) -> object:
    if value in ("grid", "random"):
        return value
    try:
        rows = [line.replace(",", " ").split() for line in open(value, encoding="utf-8")]
    except OSError as exc:
        raise InputError(f"--layout: cannot read {value!r} ({exc.strerror})") from exc
    rows = [r for r in rows if r and not r[0].startswith("#")]
    try:
        pts = [(float(r[0]), float(r[1])) for r in rows]
    except (ValueError, IndexError) as exc:
        raise InputError(f"--layout: {value!r} must hold 'east north' lines") from exc
    if len(pts) != n:
        raise InputError(f"--layout: {value!r} has {len(pts)} positions, --vehicles is {n}")
    return pts


def _read_key(path: str) -> bytes:
    try:
        raw = open(path, "rb").read()
    except OSError as exc:
        raise InputError(f"--signing-key-file: cannot read {path!r} ({exc.strerror})") from exc
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode())
        except ValueError:
            pass
    if len(raw) != 32:
        raise InputError("--signing-key-file: the key must be 32 raw bytes or 64 hex digits")
    return raw


def run(args: argparse.Namespace) -> int:
    """Start the fleet, print the endpoints, run until interrupted."""
    from sim.fleet import Faults, SimFleet

    n = args.vehicles
    if n < 1:
        raise InputError("--vehicles must be >= 1")
    try:
        home = tuple(float(x) for x in args.home.split(","))
    except ValueError as exc:
        raise InputError("--home must be LAT,LON or LAT,LON,ALT") from exc
    if len(home) not in (2, 3):
        raise InputError("--home must be LAT,LON or LAT,LON,ALT")
    params = {}
    for item in args.param:
        name, sep, value = item.partition("=")
        try:
            params[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise InputError(f"--param {item!r}: expected NAME=VALUE")
    if not 0.0 <= args.loss <= 1.0:
        raise InputError("--loss must be in [0, 1]")
    fault = Faults(loss=args.loss, latency=args.latency, cut_at=args.cut_at, cut_for=args.cut_for,
                   die_at=args.die_at, battery_drain=args.battery_drain)
    targets = args.fault_vehicle if args.fault_vehicle else range(n)
    for i in targets:
        if not 0 <= i < n:
            raise InputError(f"--fault-vehicle {i}: no such vehicle")
    faults = {i: fault for i in targets}
    free = args.free_ports
    try:
        fleet = SimFleet(
            n, layout=_read_layout(args.layout, n), seed=args.seed, home=home,
            offboard_base_port=None if free else args.offboard_port,
            gcs_port=(False if args.gcs_port == 0 else None if free else args.gcs_port), host=args.host,
            local_base_port=None if free else args.vehicle_port,
            gcs_local_base_port=None if free else args.vehicle_port + 3990,
            signing_key=_read_key(args.signing_key_file) if args.signing_key_file else None,
            speed_limit=args.speed_limit, faults=faults, image_dir=args.image_dir, params=params,
            position_noise=args.noise, spacing=args.spacing)
    except ValueError as exc:
        raise InputError(str(exc)) from exc
    try:
        fleet.start()
    except OSError as exc:
        raise InputError(f"cannot bind the vehicle ports ({exc.strerror}); try --free-ports") from exc
    from covphoto import recording
    from sim import px4

    rec = recording.open(args, "covphoto", "sim")
    seen = [0] * n  # STATUSTEXTs already recorded, per vehicle
    t0 = time.monotonic()
    try:
        if args.json:
            print(json.dumps({"vehicles": [e.to_dict() for e in fleet.endpoints]}), flush=True)
        else:
            print(f"{'sysid':>5} {'east':>8} {'north':>8}  {'client (udpin)':<22} {'vehicle port':>12} {'gcs':>6}")
            for e in fleet.endpoints:
                print(f"{e.sysid:>5} {e.start[0]:>8.2f} {e.start[1]:>8.2f}  {e.host + ':' + str(e.client_port):<22} "
                      f"{e.vehicle_port:>12} {e.gcs_port or '-':>6}", flush=True)
            print("running; Ctrl-C to stop", file=sys.stderr, flush=True)
        t_end = None if args.duration is None else time.monotonic() + args.duration
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2 if t_end is None else max(0.0, min(0.2, t_end - time.monotonic())))
            if fleet.error is not None:
                raise RuntimeError(f"simulator loop failed: {fleet.error}")
            t = time.monotonic() - t0  # ground truth, as the simulator has it
            for i, v in enumerate(fleet.vehicles):
                rec.log_vehicle(t, v.sysid, (v.east, v.north, v.alt), (v.vn ** 2 + v.ve ** 2) ** 0.5,
                                px4.mode_name(v.mode), v.armed, True)
                for _, severity, text in v.statustexts[seen[i]:]:
                    rec.log_event(t, text, "WARN" if severity <= 4 else "INFO", vehicle=v.sysid, kind="statustext")
                seen[i] = len(v.statustexts)
    finally:
        fleet.stop()
        rec.close()
    return 0
