"""The separation guarantee on real PX4 SITL: N consecutive three-vehicle missions per backend, each judged by
an independent observer on PX4's own telemetry.

Each run starts a fresh PX4 SITL fleet (``../shared/px4-sitl`` or ``$COVPHOTO_PX4_SITL``; homes 3 m apart) and
flies ``mission/examples/px4_sitl.toml`` (a 6 m square, minimum separation 1.0 m plus a 0.8 m margin, 1 m/s) with
the real CLI (``covphoto fly ... --json`` in a subprocess).  For each run:

- ``exit`` / ``outcome``: covphoto's own verdict (a breach is outcome ``breach``, exit 4);
- ``own min m``, ``breaches``: covphoto's separation record (from take-off to touchdown) and its breaches;
- ``observer min m``: the smallest distance between two armed vehicles by the observer of
  ``tests/px4/observer.py``, from each vehicle's GLOBAL_POSITION_INT on PX4's GCS link; ``kept``: whether it
  is at least d_min; ``outside Q m``: the furthest any armed vehicle was outside Q by the observer;
- ``closest``: when and where the observer's closest moment was, in which modes.

The last lines say, per backend, how many runs kept d_min by the observer and by covphoto's record, and whether
every run that did not was reported as a breach.  Run::

    python bench/bench_px4_safety.py                     # 5 runs each, pymavlink and MAVSDK
    python bench/bench_px4_safety.py --runs 2 --backend mavsdk

Real time, about 80 s a run; nothing is asserted (the tests assert the separation of every PX4 flight).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import covphoto  # noqa: F401,E402  (before tests/ joins the path: its covphoto/ and mission/ test folders
import mission  # noqa: F401,E402   would otherwise shadow the packages as namespace packages)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "tests" / "px4"))

from px4_flying import FLEET, HOMES, MISSION, Flight, fly, px4_target  # noqa: E402
from px4sitl import Px4Sitl, px4_dir, skip_reason  # noqa: E402

from mission.config import load_mission  # noqa: E402
from tables import print_table  # noqa: E402

HEAD = ["backend", "run", "exit", "outcome", "own min m", "breaches", "observer min m", "kept", "outside Q m",
        "closest"]


def one(backend: str) -> Flight:
    with Px4Sitl(len(HOMES), **FLEET) as px4:
        return fly(px4_target(px4), backend)


def row(backend: str, k: int, f: Flight, d_min: float) -> list[str]:
    o = f.out or {}
    own = o.get("min_separation")
    breaches = o.get("breaches") or []
    first = breaches[0] if breaches else None
    said = "-" if not breaches else (f"{len(breaches)}: {first['kind']} {first['distance']:.2f} m "
                                    f"({first['phase']}, t={first['time']:.0f} s)")
    m = f.measured
    return [backend, str(k), str(f.returncode), str(o.get("outcome")), "-" if own is None else f"{own:.3f}", said,
            f"{m.min_separation:.3f}", "yes" if m.min_separation >= d_min else "NO", f"{m.max_outside:.3f}",
            m.closest]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--backend", action="append", choices=("pymavlink", "mavsdk"), help="default: both")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    if px4_dir() is None:
        sys.exit(f"no PX4 SITL: {skip_reason()}")
    d_min = load_mission(MISSION).min_separation
    backends = args.backend or ["pymavlink", "mavsdk"]
    rows, summary = [], []
    for backend in backends:
        kept_obs = kept_own = honest = 0
        for k in range(1, args.runs + 1):
            print(f"flying PX4 SITL / {backend}, run {k} of {args.runs} ...", file=sys.stderr, flush=True)
            f = one(backend)
            rows.append(row(backend, k, f, d_min))
            print("  " + " | ".join(rows[-1]), file=sys.stderr, flush=True)
            o = f.out or {}
            obs_ok = f.measured.min_separation >= d_min
            own_ok = o.get("min_separation") is not None and o["min_separation"] >= d_min
            kept_obs += obs_ok
            kept_own += own_ok
            # a run that did not keep d_min (by either judge) must say breach, with a non-zero exit
            honest += (obs_ok and own_ok) or (o.get("outcome") == "breach" and f.returncode != 0)
        summary.append(f"{backend}: kept d_min {d_min:.1f} m in {kept_obs} of {args.runs} runs by the observer, "
                       f"{kept_own} of {args.runs} by covphoto's record; {honest} of {args.runs} runs either kept it "
                       f"or said breach")
    print_table(HEAD, rows, summary)


if __name__ == "__main__":
    main()
