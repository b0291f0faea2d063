"""The fleet's fault handling, flown by the real Fleet and pymavlink backend on virtual time.

Each test flies a whole mission (connect, pre-arm wait, take-off, OFFBOARD together, control, hold,
capture, land) against the PX4-like emulator in memory (``virtual_fleet.fly_virtual``): no sockets, no
sleeps, so the fault fires at a set moment of the flight however loaded the machine is.  What is about
real time (the setpoint stream under a stalled controller, SIGINT to the process over UDP) is flown in
real time in ``test_fly_sim.py``.  The Quick start command and ``--density learn`` run the console script's
own code on virtual time too (``virtual_fleet.virtual_cli``, ``tests/photo/``).
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from flying import fast_mission, fast_mission_file  # noqa: E402
from virtual_fleet import fly_virtual  # noqa: E402

from mission.config import build_coverage  # noqa: E402
from mission.fly import build_config, configure, sim_layout  # noqa: E402
from mission.core.outcome import EXIT_TIMEOUT, Outcome, exit_status  # noqa: E402

#: Virtual seconds after the start by which the PX4-like fleet flies under velocity control: the pre-arm
#: checks, the stream, OFFBOARD on the ground and the climb to 1 m take about 8 s of its time (OFFBOARD at
#: 5.2 s, measured), and the control phase of the fast mission lasts 15 s or so.
FLYING_S = 10.0


def assert_all_down(result, expect_dropped=()) -> None:
    for name, v in result.vehicles.items():
        if name in expect_dropped:
            assert v["step"] == "dropped", (name, v["events"])
            continue
        assert v["step"] == "done", (name, v["events"])
        assert v["landed"] and not v["armed"], (name, v)


def test_whole_mission_converges_captures_and_lands(monkeypatch):
    cfg = fast_mission()
    layout = sim_layout(cfg, 3, seed=4)
    result, fleet, _ = fly_virtual(cfg, layout, monkeypatch)
    assert result.outcome is Outcome.CONVERGED and result.converged and result.reason == "converged"
    assert_all_down(result)
    assert len(result.captures) == 3 and all(c.ok for c in result.captures)
    assert result.min_separation >= cfg.min_separation
    assert result.costs["H_h"] < 0.7 * build_coverage(cfg).evaluate(layout).H_h  # far better than at the start
    for v in fleet.vehicles:  # none fell out of OFFBOARD on its own: held and descended in it, then the
        modes = [m for _, m in v.mode_log]  # landing's hand-over to AUTO.LAND near the ground
        assert modes.count("OFFBOARD") == 1 and modes[modes.index("OFFBOARD") + 1] == "AUTO.LAND", modes


def test_killed_vehicle_is_dropped_and_the_rest_converge_and_capture(monkeypatch):
    """Was ``covphoto fly --sim 5 --kill 2@22`` in real time (test_fly_sim, now extended)."""
    cfg = fast_mission()
    layout = sim_layout(cfg, 5, seed=0)
    result, _, _ = fly_virtual(cfg, layout, monkeypatch, at=[(FLYING_S, lambda f: f.kill(2))])
    v = result.vehicles["sys3"]
    assert v["step"] == "dropped" and "no heartbeat" in v["error"], v
    assert result.outcome is Outcome.CONVERGED, result.reason
    assert sorted(result.active) == ["sys1", "sys2", "sys4", "sys5"]
    assert_all_down(result, expect_dropped={"sys3"})
    assert len(result.captures) == 4 and "sys3" not in {c.vehicle for c in result.captures}
    # kept from take-off to touchdown by the separation watch's record (a breach would be the outcome)
    assert result.min_separation >= cfg.min_separation and not result.breaches, result.breaches
    # the four re-covered Q: far better than where they started
    assert result.costs["H_h"] < 0.7 * build_coverage(cfg).evaluate(np.delete(layout, 2, axis=0)).H_h


def test_low_battery_sends_that_vehicle_home_and_the_rest_carry_on(monkeypatch):
    from sim import VehicleOptions

    cfg = fast_mission()
    layout = sim_layout(cfg, 4, seed=3)
    result, fleet, _ = fly_virtual(cfg, layout, monkeypatch, sim_kw={"options": VehicleOptions(params={"RTL_RETURN_ALT": 1.5})},
                                   at=[(FLYING_S, lambda f: f.drain_battery(1, 0.0, level=0.18))])
    v = result.vehicles["sys2"]
    assert any(e.startswith("returning") for e in v["events"]), v["events"]
    assert v["step"] == "done" and v["landed"] and not v["armed"]
    assert "AUTO.RTL" in [m for _, m in fleet.vehicles[1].mode_log]
    # it landed where it took off (to the PX4-like descent's drift)
    assert np.linalg.norm(np.array(v["position"]) - layout[1]) < 1.0
    assert result.converged and sorted(result.active) == ["sys1", "sys3", "sys4"]
    assert len(result.captures) == 3
    assert all(s["landed"] for s in result.vehicles.values())


def test_vehicle_that_leaves_offboard_is_put_back_once_then_held_and_landed(monkeypatch):
    # the vehicle's story, and the two left converge without it: they never did (to the 90 s timeout) while the
    # supervisor still awaited the restart of the vehicle it had given up
    cfg = fast_mission()
    layout = sim_layout(cfg, 3, seed=4)
    # a 1.6 s link cut: PX4 leaves OFFBOARD after COM_OF_LOSS_T = 1 s, the heartbeat gap stays under 3 s
    cut = (lambda f: f.cut_link(0, 1.6))
    result, fleet, _ = fly_virtual(cfg, layout, monkeypatch, at=[(FLYING_S, cut), (FLYING_S + 8.0, cut)])
    ev = result.vehicles["sys1"]["events"]
    assert any("switching back once" in e for e in ev), ev
    assert any("under velocity control again" in e for e in ev), ev
    assert any("left velocity control again: holding, then landing" in e for e in ev), ev
    assert result.vehicles["sys1"]["step"] == "done" and result.vehicles["sys1"]["landed"]
    modes = [m for _, m in fleet.vehicles[0].mode_log]
    assert modes.count("OFFBOARD") == 2 and "AUTO.LAND" in modes
    assert all(v["landed"] for v in result.vehicles.values())
    assert result.converged and sorted(result.active) == ["sys2", "sys3"], result.reason


def test_timeout_is_not_converged_holds_and_lands_everyone(monkeypatch, tmp_path):
    """``covphoto fly MISSION --timeout 2`` exits 3: the flag, the Fleet's outcome, the exit status."""
    ap = argparse.ArgumentParser()
    configure(ap)
    cfg = build_config(ap.parse_args([fast_mission_file(tmp_path / "m.toml"), "--timeout", "2"]))
    assert cfg.converge_timeout_s == 2.0
    result, _, _ = fly_virtual(cfg, sim_layout(cfg, 3, seed=0), monkeypatch)
    assert result.outcome is Outcome.TIMEOUT and not result.converged and result.reason == "timeout"
    assert result.captures == []
    assert_all_down(result)
    assert exit_status(result.outcome, all(v["landed"] for v in result.vehicles.values())) == EXIT_TIMEOUT


def test_a_stop_while_a_vehicle_is_still_silent_ends_the_wait_at_once(monkeypatch):
    """A stop request (SIGINT / SIGTERM) while the fleet still waits for a vehicle's first heartbeat ends that
    wait then, not at the connect timeout: nothing took off, and the outcome is "interrupted"."""
    import sim

    stop = threading.Event()
    cfg = fast_mission()
    result, _, _ = fly_virtual(cfg, sim_layout(cfg, 2, seed=0), monkeypatch, stop=stop,
                                   sim_kw={"faults": {1: sim.Faults(die_at=0.0)}}, at=[(2.0, lambda f: stop.set())])
    assert result.outcome is Outcome.ABORTED and result.reason == "interrupted", (result.outcome, result.reason)
    assert exit_status(result.outcome, all(v["landed"] for v in result.vehicles.values())) == 130
    silent = result.vehicles["sys2"]
    assert any("stopped while waiting for its heartbeat" in e for e in silent["events"]), silent["events"]
    assert not any(v["armed"] for v in result.vehicles.values())
    # the connect timeout is 20 s of this clock: the wait ended at the stop, 2 s in
    assert result.duration_s < 10.0, result.duration_s


def test_stop_request_holds_and_lands_everyone(monkeypatch):
    """What SIGINT / SIGTERM set (mission.fly.stop_on_signals): the real signal is test_fly_sim's."""
    stop = threading.Event()
    cfg = fast_mission()
    result, _, _ = fly_virtual(cfg, sim_layout(cfg, 4, seed=0), monkeypatch, stop=stop,
                               at=[(FLYING_S + 1.0, lambda f: stop.set())])
    assert result.outcome is Outcome.ABORTED and result.reason == "interrupted" and not result.converged
    assert result.captures == []
    assert_all_down(result)
    for v in result.vehicles.values():
        assert any("holding" in e for e in v["events"]), v["events"]  # held before landing

