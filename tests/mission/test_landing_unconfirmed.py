"""A landing that is not confirmed is commanded again where the vehicle is, then reported: never sent to RTL.

PX4's RTL first climbs to its return altitude (a vehicle whose touchdown went unconfirmed on PX4 SITL was sent
RTL and said "RTL: start return at 546 m"), through whatever flies above it.  Flown by the real Fleet and
pymavlink backend over the PX4-like emulator on virtual time, with land detectors that never say landed.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from flying import fast_mission  # noqa: E402
from virtual_fleet import fly_virtual  # noqa: E402

from mission.core.outcome import EXIT_FAILED, exit_status  # noqa: E402


def test_a_touchdown_never_confirmed_is_landed_again_then_reported_not_landed_and_never_sent_home():
    from sim import VehicleOptions

    cfg = fast_mission(converge_timeout_s=30.0)
    layout = np.array([[1.5, 3.0], [4.5, 3.0]])
    result, fleet, _ = fly_virtual(cfg, layout, sim_kw={"options": VehicleOptions(land_detect_s=1e9)})
    for name, v in result.vehicles.items():
        assert v["step"] == "failed" and "landing not confirmed after two attempts" in v["error"], (name, v)
        assert any("landing again, here" in e for e in v["events"]), v["events"]
        assert not v["landed"]
    for v in fleet.vehicles:
        modes = [m for _, m in v.mode_log]
        assert "AUTO.RTL" not in modes and modes[-1] == "AUTO.LAND", modes
    landed = all(v["landed"] for v in result.vehicles.values())
    assert exit_status(result.outcome, landed) == EXIT_FAILED  # whatever the control phase said
