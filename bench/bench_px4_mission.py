"""The same three-vehicle mission flown on the emulator and on real PX4 SITL: a table to compare them.

The mission is ``mission/examples/px4_sitl.toml`` (a 6 m square, r = 2 m, altitude 3 m, minimum separation
1.0 m plus a 0.8 m margin, 1 m/s), flown by the real CLI (``covphoto fly ... --json`` in a subprocess) from
the same start positions on both targets: PX4 SITL's homes, 3 m apart, two per row, the first 1.5 m east and
north of the origin.  For each run:

- ``converge s``: seconds of the coverage phase until convergence (``flight_s``; "-" when it did not converge);
- ``H_h`` / ``grid``: the final H_h and the uniform grid's of as many vehicles (lower is better);
- ``min sep``, ``outside Q``, ``alt err``: measured by the independent observer of ``tests/px4/observer.py``
  from the vehicles' own GLOBAL_POSITION_INT on the GCS link (smallest pairwise distance, furthest outside Q,
  largest altitude error in OFFBOARD), metres;
- ``stream gap``: the largest gap between two setpoints the pymavlink backend sent (``max_stream_gap_s``;
  MAVSDK streams from its own thread and does not report it).

Run::

    python bench/bench_px4_mission.py                      # emulator and PX4 SITL, pymavlink, 1 run each
    python bench/bench_px4_mission.py --runs 3 --backend pymavlink --backend mavsdk
    python bench/bench_px4_mission.py --target emulator    # no PX4 needed

PX4 SITL is looked for as the tests do (``$COVPHOTO_PX4_SITL`` or ``../shared/px4-sitl``).  Numbers depend on
the machine and its load (PX4's clock ran at 0.97 of wall time on a loaded 2-core machine); nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import covphoto  # noqa: F401,E402  (before tests/ joins the path: its covphoto/ and mission/ test folders
import mission  # noqa: F401,E402   would otherwise shadow the packages as namespace packages)
import sim  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "tests" / "px4"))

from px4_flying import FLEET, HOMES as _HOMES, MISSION, Flight, fly, px4_target  # noqa: E402
from px4sitl import Px4Sitl, px4_dir, skip_reason  # noqa: E402

#: PX4 SITL's start positions in the region frame (start.sh: SPACING 3, PER_ROW 2, OFFSET_E = OFFSET_N = 1.5).
HOMES = np.array(_HOMES)


def fly_emulator(backend: str) -> Flight:
    from mission.config import load_mission

    cfg = load_mission(MISSION)
    o = cfg.origin
    with sim.SimFleet(len(HOMES), layout=HOMES, home=(o.lat, o.lon, o.alt), gcs_port=None) as fleet:
        urls = [f"udpin://127.0.0.1:{e.client_port}" for e in fleet.endpoints]
        return fly((urls, fleet.endpoints[0].gcs_port), backend)


def fly_px4(backend: str) -> Flight:
    with Px4Sitl(len(HOMES), **FLEET) as px4:
        return fly(px4_target(px4), backend)


def row(target: str, backend: str, f: Flight) -> list[str]:
    o = f.out or {}
    c = o.get("costs") or {}
    m = f.measured

    def num(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    return [target, backend, str(f.returncode), str(o.get("converged")),
            num(o.get("flight_s")) if o.get("converged") and o.get("reason") != "timeout" else "-",
            num(c.get("H_h"), "{:.0f}"), num(c.get("grid_H_h"), "{:.0f}"),
            num(m.min_separation, "{:.3f}"), num(m.max_outside, "{:.3f}"), num(m.max_altitude_error, "{:.3f}"),
            num(o.get("max_stream_gap_s"), "{:.3f}"), num(f.wall_s, "{:.0f}")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--target", action="append", choices=("emulator", "px4"), help="default: both")
    ap.add_argument("--backend", action="append", choices=("pymavlink", "mavsdk"), help="default: pymavlink")
    ap.add_argument("--runs", type=int, default=1)
    args = ap.parse_args()
    targets = args.target or ["emulator", "px4"]
    backends = args.backend or ["pymavlink"]
    if "px4" in targets and px4_dir() is None:
        print(f"skipping PX4: {skip_reason()}", file=sys.stderr)
        targets = [t for t in targets if t != "px4"]
    head = ["target", "backend", "exit", "converged", "converge s", "H_h", "grid H_h", "min sep m", "outside Q m",
            "alt err m", "stream gap s", "wall s"]
    rows = []
    for target in targets:
        for backend in backends:
            for k in range(args.runs):
                print(f"flying {target} / {backend}, run {k + 1} of {args.runs} ...", file=sys.stderr, flush=True)
                f = fly_emulator(backend) if target == "emulator" else fly_px4(backend)
                rows.append(row(target, backend, f))
                print("  " + " | ".join(rows[-1]), file=sys.stderr, flush=True)
                print(f"  closest: {f.measured.closest}", file=sys.stderr, flush=True)
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
