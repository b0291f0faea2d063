"""A mission whose separation cannot hold is refused before any vehicle arms, with one line that says why.

Flown by the real Fleet and pymavlink backend over the PX4-like emulator on virtual time: the emulator reports
its estimate's accuracy in ESTIMATOR_STATUS as PX4 does (0.28 m by default, PX4 SIH 0.29-0.30 m at rest).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from flying import fast_mission  # noqa: E402
from virtual_fleet import fly_virtual  # noqa: E402

import sim  # noqa: E402
from mission.config import default_mission  # noqa: E402
from mission.core.outcome import EXIT_INPUT, Outcome, exit_status  # noqa: E402

#: three take-off points in the paper's 1.5 m square, 0.5 m apart (d_min 0.15 m + 0.05 m margin)
PAPER_LAYOUT = np.array([[0.4, 0.4], [0.9, 0.4], [0.65, 0.9]])


def nobody_took_off(result, fleet) -> bool:
    return (all(not any(e.startswith("arming") for e in v["events"]) for v in result.vehicles.values())
            and all(not {"AUTO.TAKEOFF", "OFFBOARD"} & {m for _, m in v.mode_log} for v in fleet.vehicles))


def test_take_off_points_closer_than_the_separation_are_refused_before_anyone_arms():
    # 0.4 m apart against 1.0 m: the emulator's PX4-like estimate (0.2 m sd per axis) cannot make it look far
    result, fleet, _ = fly_virtual(fast_mission(), np.array([[2.0, 3.0], [2.4, 3.0]]))
    assert result.outcome is Outcome.REFUSED and exit_status(result.outcome, landed=True) == EXIT_INPUT
    assert re.match(r"sys1 and sys2 take off 0\.\d\d m apart, closer than min_separation \+ margin 1\.80 m",
                    result.reason), \
        result.reason
    assert nobody_took_off(result, fleet) and result.captures == []


def test_the_paper_scene_with_px4_grade_positions_is_refused_naming_the_figures_and_the_remedies():
    result, fleet, _ = fly_virtual(default_mission(), PAPER_LAYOUT)
    assert result.outcome is Outcome.REFUSED, result.reason
    assert re.match(r"positions known to 0\.2\d m .*: a margin of 0\.05 m on min_separation 0\.15 m needs at least "
                    r"0\.5\d m", result.reason), result.reason
    assert "mocap-grade positioning" in result.reason
    assert nobody_took_off(result, fleet)


def test_the_paper_scene_with_mocap_grade_positions_flies():
    result, _, _ = fly_virtual(default_mission(), PAPER_LAYOUT, sim_kw={"options": sim.VehicleOptions(estimator=None)})
    assert result.outcome is not Outcome.REFUSED, result.reason
    assert result.converged, result.reason
