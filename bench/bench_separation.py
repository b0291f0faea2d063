"""``covphoto fly --sim N`` on virtual time over start seeds and margins: does the fleet keep its separation,
and what does the margin cost in H_h?

Each run is the console script's own code (its default mission, world, Fleet, pymavlink backend) flying the
PX4-like emulator in memory on virtual time (``tests/mission/virtual_fleet.virtual_cli``), so a minute of
flight takes seconds and the figures do not depend on the machine's load.  For each start seed and margin:
the outcome and exit status, the smallest distance between airborne vehicles from take-off to touchdown (the
separation watch's record), its breaches, the final H_h against the uniform grid's, and the control phase's
length.  The last lines give, per margin, how many seeds kept d_min and the H_h ratio to the grid.

Run::

    python bench/bench_separation.py                         # --sim 9, seeds 0-3, the default margin
    python bench/bench_separation.py --seeds 8 --margin 0.8 --margin 1.4
    python bench/bench_separation.py --vehicles 16 --seeds 2

Nothing is asserted (``tests/mission/test_separation_property.py`` asserts the guarantee).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from pathlib import Path

import pytest

import covphoto  # noqa: F401,E402  (before tests/ joins the path: its covphoto/ and mission/ test folders
import mission  # noqa: F401,E402   would otherwise shadow the packages as namespace packages)
import mission.fly  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tests" / "mission"))

from virtual_fleet import virtual_cli  # noqa: E402

from covphoto.cli import main as cli  # noqa: E402
from tables import print_table  # noqa: E402

HEAD = ["vehicles", "margin m", "seed", "exit", "outcome", "min sep m", "breaches", "H_h", "grid H_h", "H_h / grid",
        "control s"]


def fly(n: int, seed: int, margin: float | None, runs_dir: Path) -> dict:
    """One ``fly --sim n --start-seed seed --json`` on virtual time; its JSON and exit status."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("COVPHOTO_RUNS_DIR", str(runs_dir))
        virtual_cli(mp)
        if margin is not None:
            base = mission.fly.sim_mission
            mp.setattr(mission.fly, "sim_mission", lambda: base().with_overrides(margin=margin))
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            rc = cli(["fly", "--sim", str(n), "--start-seed", str(seed), "--json", "--capture", "none", "--no-rrd"])
    text = out.getvalue()
    res = json.loads(text[text.index("{"):]) if "{" in text else {}
    res["exit"] = rc
    return res


def row(n: int, margin: float, seed: int, r: dict) -> list[str]:
    c = r.get("costs") or {}
    b = r.get("breaches") or []
    said = "-" if not b else f"{len(b)}: {b[0]['kind']} {b[0]['distance']:.2f} m ({b[0]['phase']})"
    h, g = c.get("H_h"), c.get("grid_H_h")
    ms = r.get("min_separation")
    return [str(n), f"{margin:.2f}", str(seed), str(r["exit"]), str(r.get("outcome")),
            "-" if ms is None else f"{ms:.2f}", said, "-" if h is None else f"{h:.1f}", "-" if g is None else f"{g:.1f}",
            "-" if not (h and g) else f"{h / g:.2f}", f"{r.get('flight_s') or 0:.0f}"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, default=9)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--margin", type=float, action="append", help="default: the embedded mission's")
    ap.add_argument("--runs-dir", type=Path, default=Path("runs") / "bench-separation")
    args = ap.parse_args()
    default = mission.fly.sim_mission().margin
    rows, summary = [], []
    for margin in args.margin or [default]:
        kept, ratios = 0, []
        for seed in range(args.seeds):
            print(f"fly --sim {args.vehicles}, margin {margin} m, seed {seed} ...", file=sys.stderr, flush=True)
            r = fly(args.vehicles, seed, margin if margin != default else None, args.runs_dir)
            rows.append(row(args.vehicles, margin, seed, r))
            print("  " + " | ".join(rows[-1]), file=sys.stderr, flush=True)
            kept += r.get("outcome") != "breach" and (r.get("min_separation") or 0) >= mission.fly.sim_mission().min_separation
            c = r.get("costs") or {}
            if c.get("H_h") and c.get("grid_H_h"):
                ratios.append(c["H_h"] / c["grid_H_h"])
        span = "-" if not ratios else f"{min(ratios):.2f}-{max(ratios):.2f}"
        summary.append(f"margin {margin:.2f} m: kept d_min in {kept} of {args.seeds} seeds; H_h / grid {span}")
    print_table(HEAD, rows, summary)


if __name__ == "__main__":
    main()
