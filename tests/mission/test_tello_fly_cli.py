"""`covphoto fly --backend tello` end to end: the console script flies three emulated Tellos.

The mission file is the one ``covphoto sim-tello --mission-out`` writes (its
``[tello]`` table validated by :func:`mission.tello.validate_tello_options`);
``mission.backends`` opens the drones through :func:`mission.tello.open_tello_vehicles`.
"""

from __future__ import annotations

import json
import math

import pytest

from covphoto.cli import main
from sim.tello import EmulatedTello, TelloEmulator, grid_pads
from sim.tello_cli import mission_toml
from sim.tello_video import FloorRenderer

BOUNDS = (0.0, 0.0, 1.5, 1.5)
STARTS = [(0.3, 0.3), (1.2, 0.3), (0.75, 1.2)]


@pytest.mark.slow
def test_covphoto_fly_backend_tello(tmp_path, capsys) -> None:
    pads = grid_pads(BOUNDS)
    drones = [EmulatedTello(east=e, north=n, pads=pads, index=k) for k, (e, n) in enumerate(STARTS)]
    renderer = FloorRenderer(BOUNDS, pads=[(p.id, p.east, p.north, p.heading) for p in pads])
    with TelloEmulator(drones, [("127.0.0.1", 0)] * 3, state_port=9, video_port=9, renderer=renderer, fps=5) as emu:
        text = mission_toml(BOUNDS, emu.addresses, STARTS, pads, state_port=0, video_port=0)
        text = text.replace("radius = 0.5", 'radius = 0.5\ncontroller = "paper"')
        text = text.replace("[tello]", f'[tello]\ncapture_dir = "{(tmp_path / "photos").as_posix()}"')
        path = tmp_path / "mission.toml"
        path.write_text(text + "\n[convergence]\ntimeout_s = 40\n")
        status = main(["fly", str(path), "--backend", "tello", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert status == 0 and out["converged"] and out["mission"]["backend"] == "tello"
    assert all(v["step"] == "done" and v["landed"] for v in out["vehicles"].values())
    assert [d.landings for d in drones] == [1, 1, 1] and not any(d.auto_landings for d in drones)
    assert len(out["captures"]) == 3 and all(c["ok"] for c in out["captures"])
    photos = sorted(p.name for p in (tmp_path / "photos").glob("*.png"))
    assert photos == ["tello1_001.png", "tello2_001.png", "tello3_001.png"]
    final = out["final"]
    d = min(math.dist(final[i], final[j]) for i in range(3) for j in range(i + 1, 3))
    assert d >= 0.18
