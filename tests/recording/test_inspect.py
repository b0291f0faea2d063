"""``covphoto inspect``: summaries agree with the runs' own output; cut and killed recordings still read."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from covphoto import cli, inspect, recording


def _recorder(path, command="fly"):
    parser = argparse.ArgumentParser()
    recording.add_args(parser)
    return recording.open(parser.parse_args(["--save", str(path)]), "covphoto", command)


def _run(capsys, argv):
    status = cli.main(argv)
    out = capsys.readouterr()
    return status, out.out, out.err


@pytest.fixture(scope="module")
def plan_run(tmp_path_factory):
    """A real ``covphoto plan --json`` run with its recording."""
    tmp = tmp_path_factory.mktemp("plan")
    rrd = tmp / "plan.rrd"
    argv = ["plan", "--agents", "5", "--density", "phi2", "--steps", "25", "--resolution", "60",
            "--seed", "4", "--json", "--save", str(rrd)]
    proc = subprocess.run([sys.executable, "-m", "covphoto.cli", *argv], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert f"recording: {rrd}" in proc.stderr  # the path is announced, stdout stays one JSON object
    return json.loads(proc.stdout), rrd


def test_inspect_json_agrees_with_plan_json(capsys, plan_run):
    planned, rrd = plan_run
    status, out, err = _run(capsys, ["inspect", str(rrd), "--json"])
    assert status == 0 and err == ""
    s = json.loads(out)
    assert s["complete"] and s["warnings"] == []
    assert s["command"] == "covphoto plan"
    assert s["steps"] == planned["steps"]
    assert s["agents"] == len(planned["final"])
    for name in ("H_h", "H_g", "upper"):
        assert s["final_costs"][name] == pytest.approx(planned["costs"][name], rel=1e-12)
    np.testing.assert_allclose(s["final_positions"], planned["final"], atol=2e-6)
    # The plan JSON has no trajectory: the minimum over the run is at most the final one.
    F = np.array(planned["final"])
    d = np.linalg.norm(F[:, None] - F[None], axis=-1)[np.triu_indices(len(F), 1)]
    assert 0.0 < s["min_separation_m"] <= d.min() + 1e-6
    assert s["vehicles"] == [] and s["captures"] == 0 and s["failsafes"] == [] and s["dropped"] == []


def test_inspect_text_output(capsys, plan_run):
    _, rrd = plan_run
    status, out, _ = _run(capsys, ["inspect", str(rrd)])
    assert status == 0
    assert "final costs H_h=" in out and "agents      5" in out


def test_truncated_recording_reads_as_far_as_it_goes(tmp_path, capsys, plan_run):
    _, rrd = plan_run
    data = rrd.read_bytes()
    whole = inspect.summarize(inspect.read(rrd))
    seen = []
    for fraction in (0.3, 0.6, 0.95):
        cut = tmp_path / f"cut{fraction}.rrd"
        cut.write_bytes(data[: int(len(data) * fraction)])
        status, out, err = _run(capsys, ["inspect", str(cut), "--json"])
        assert status == 0
        assert "warning: recording" in err
        s = json.loads(out)
        assert not s["complete"] and s["warnings"]
        assert s["steps"] <= whole["steps"]
        seen.append(s["steps"])
    assert seen == sorted(seen) and seen[-1] > 0


def test_killed_process_recording(tmp_path):
    """A recorder killed with SIGKILL mid-run leaves a file without footer that still reads."""
    rrd = tmp_path / "killed.rrd"
    code = f"""
import argparse, sys, time, numpy as np
from covphoto import recording
p = argparse.ArgumentParser(); recording.add_args(p)
rec = recording.open(p.parse_args(["--save", {str(rrd)!r}]), "covphoto", "fly")
k = 0
while True:
    rec.log_step(k, np.array([[0.0, 0.0], [1.0, 0.5 + 0.001 * k]]), costs={{"H_h": 1.0 / (k + 1)}}, time=0.05 * k)
    for v in (1, 2):
        rec.log_vehicle(0.05 * k, v, [v, 0.0, 1.0], 0.1, "OFFBOARD", True, True)
    if k == 50:
        rec.flush()
        print("ready", flush=True)
    k += 1
    time.sleep(0.002)
"""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.3)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    s = inspect.summarize(inspect.read(rrd))
    assert not s["complete"]
    assert s["steps"] >= 50
    assert s["agents"] == 2
    # The kill can fall between a step's agents and its cost: the last cost is of one of the last steps.
    k_cost = 1.0 / s["final_costs"]["H_h"] - 1.0
    assert k_cost == pytest.approx(round(k_cost)) and s["last_step"] - 5 <= round(k_cost) <= s["last_step"]


def test_flight_summary_counts_modes_failsafes_drops_and_separation(tmp_path):
    rrd = tmp_path / "fly.rrd"
    rec = _recorder(rrd)
    rng = np.random.default_rng(1)
    closest = np.inf
    for k, t in enumerate(np.arange(0.0, 6.0, 0.05)):
        alt = 0.0 if t < 0.5 else 1.5
        P = np.array([[0.2, 0.2, alt], [1.3, 0.2, alt], [0.2 + 0.15 * t, 1.2 - 0.1 * t, alt]])
        P[:, :2] += rng.normal(scale=0.001, size=(3, 2))
        live = [0, 1] if t >= 4.0 else [0, 1, 2]
        for i in live:
            mode = "OFFBOARD" if t >= 1.0 else "AUTO.LOITER"
            if i == 1 and t >= 3.0:
                mode = "AUTO.RTL"
            rec.log_vehicle(t, i + 1, P[i], 0.1, mode, True, not (i == 2 and t >= 3.5))
        Q = P[live]
        if t >= 0.5:  # airborne from here on; horizontal distances count
            Q = Q[:, :2]
            closest = min(closest, min(np.linalg.norm(Q[a] - Q[b]) for a in range(len(Q)) for b in range(a + 1, len(Q))))
    rec.log_event(3.0, "Failsafe enabled: low battery", "WARNING", vehicle=2, kind="statustext")
    rec.log_event(4.0, "vehicle 3 dropped: no heartbeat for 3 s", "WARN", vehicle=3, kind="dropped")
    rec.close(announce=False)

    s = inspect.summarize(inspect.read(rrd))
    assert s["vehicles"] == ["1", "2", "3"]
    assert s["duration_s"] == pytest.approx(5.95)
    changes = [(m["vehicle"], m["from"], m["to"]) for m in s["mode_changes"]]
    assert changes == [("1", "AUTO.LOITER", "OFFBOARD"), ("2", "AUTO.LOITER", "OFFBOARD"),
                       ("3", "AUTO.LOITER", "OFFBOARD"), ("2", "OFFBOARD", "AUTO.RTL")]
    assert [f["vehicle"] for f in s["failsafes"]] == ["2"]
    assert s["dropped"] == ["3"]
    assert s["vehicle_states"]["3"]["link_ok"] is False
    assert s["vehicle_states"]["2"]["mode"] == "AUTO.RTL"
    assert s["min_separation_source"] == "vehicles"
    assert s["min_separation_m"] == pytest.approx(closest, abs=1e-6)  # float32 positions


def test_not_a_recording(tmp_path, capsys):
    bad = tmp_path / "x.rrd"
    bad.write_text("hello")
    status, _, err = _run(capsys, ["inspect", str(bad)])
    assert status == 2 and "not a rerun recording" in err
    status, _, err = _run(capsys, ["inspect", str(tmp_path / "missing.rrd")])
    assert status == 2 and "no such file" in err


def test_stdout_recording_pipes_and_keeps_the_text_off_it(tmp_path):
    """``--stdout``: the recording owns standard output; the plan's table goes to stderr."""
    proc = subprocess.run([sys.executable, "-m", "covphoto.cli", "plan", "--steps", "5", "--resolution", "60",
                           "--stdout"], capture_output=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout[:4] == b"RRF2" and b"agents, r =" in proc.stderr
    rrd = tmp_path / "piped.rrd"
    rrd.write_bytes(proc.stdout)
    s = inspect.summarize(inspect.read(rrd))
    assert s["command"] == "covphoto plan" and s["steps"] == 5 and s["agents"] == 9
