"""Three ``covphoto agent`` processes flying three PX4 SITL instances through MAVProxy (marker px4: skipped
with its reason where PX4 is absent).  PX4 SITL has no camera: the agents agree on the capture time and
each reports its trigger with its geotag and no image."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "px4"))
from px4_flying import FLEET  # noqa: E402
from agents import capture_spread, fast_mission, min_pair_distance, run_agents  # noqa: E402

TIMEOUT_S = 150.0


@pytest.mark.extended  # passes 2 runs in 3: separation on PX4 not yet held (issue 15)
@pytest.mark.px4
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_three_agents_fly_px4_sitl_over_mavproxy(px4_sitl, mavproxy):
    px4 = px4_sitl(3, **FLEET)  # homes 3 m apart: PX4's own take-off swings 0.4-1.3 m (README, PX4 SITL)
    cfg = fast_mission()
    run = run_agents([i.offboard_port for i in px4.instances], [i.sysid for i in px4.instances],
                     ",".join(str(x) for x in px4.origin), TIMEOUT_S, mavproxy=mavproxy)
    for k, r in enumerate(run.results):
        assert run.returncodes[k] == 0 and r is not None, run.logs[k][-3000:]
        assert r["outcome"] == "converged" and r["landed"] and r["step"] == "done", (r["reason"], r["events"])
        assert r["min_separation"] >= cfg.min_separation, r["min_separation"]
        assert "refining H_h (stage 2)" in run.logs[k]
        c = r["capture"]
        assert c is not None and c["lat"] is not None and c["image"] is None  # no camera: no image
        assert abs(c["utc"] - c["agreed_utc"]) < 0.25
    assert capture_spread(run.results) < 0.5
    assert min_pair_distance(np.array([r["final"] for r in run.results])) >= cfg.min_separation
