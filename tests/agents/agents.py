"""Helpers of the agents' tests and benchmark: N ``covphoto agent`` processes over MAVProxy, and the
centralised ``covphoto fly`` (its Fleet, in-process) from the same start, on the emulator."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "mission"))

from flying import fast_mission, fast_mission_file, fly_centralised  # noqa: E402
from mavproxy import MavProxy  # noqa: E402


def mission_file(path: Path, timeout_s: float, altitude: float | None = None) -> str:
    """The flight tests' 6 m phi1 mission as a file, with its convergence timeout (and altitude, if given)."""
    p = fast_mission_file(path)
    text = re.sub(r"timeout_s = [0-9.]+", f"timeout_s = {timeout_s}", Path(p).read_text())
    if altitude is not None:
        text = re.sub(r"altitude = [0-9.]+", f"altitude = {altitude}", text)
    Path(p).write_text(text)
    return p


@dataclass
class AgentsRun:
    results: list[dict | None]
    returncodes: list[int]
    logs: list[str]
    duration_s: float
    cpu_s: list[float] = field(default_factory=list)
    killed: int | None = None


def run_agents(masters: list[int], sysids: list[int], origin: str, timeout_s: float, *, kill: int | None = None,
               kill_after: str = "refining H_h", kill_delay_s: float = 2.0, mavproxy=None,
               altitude: float | None = None) -> AgentsRun:
    """``covphoto agent`` processes, one per vehicle (``sysids``), over a MAVProxy routing ``masters``.

    ``kill``: index of an agent SIGKILLed (by PID) ``kill_delay_s`` after another agent logs ``kill_after``.
    ``mavproxy``: the test fixture's factory (stops it by PID); default a MavProxy stopped here.
    ``altitude``: the mission's flight altitude instead of the fast missions' 1 m.
    """
    import sim

    n = len(sysids)
    work = Path(tempfile.mkdtemp(prefix="covphoto-agents-"))
    mission = mission_file(work / "mission.toml", timeout_s, altitude)
    ports = sim.free_udp_ports(n)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    t0 = time.monotonic()
    mp = mavproxy(masters, ports) if mavproxy is not None else MavProxy(masters, ports).start()
    try:
        errs = [open(work / f"agent{k}.log", "w+") for k in range(n)]
        procs = [subprocess.Popen(
            [sys.executable, "-m", "covphoto.cli", "agent", mission, "--connect", f"udpin://127.0.0.1:{p}",
             "--system-id", str(sid), "--origin", origin, "--json", "--no-rrd"],
            stdout=subprocess.PIPE, stderr=errs[k], text=True, env=env)
            for k, (p, sid) in enumerate(zip(ports, sysids))]
        if kill is not None:
            watch = work / f"agent{(kill + 1) % n}.log"
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and kill_after not in watch.read_text(errors="replace"):
                time.sleep(0.2)
            time.sleep(kill_delay_s)
            os.kill(procs[kill].pid, signal.SIGKILL)
        outs, cpu = [], []
        for p in procs:
            # wait4: the agent's CPU time, its coverage worker's included (it reaps it)
            pid, status, usage = os.wait4(p.pid, 0)
            p.returncode = os.waitstatus_to_exitcode(status)
            cpu.append(usage.ru_utime + usage.ru_stime)
            outs.append(p.stdout.read())
            p.stdout.close()
        for f in errs:
            f.close()
    finally:
        if mavproxy is None:
            mp.stop()
    logs = [(work / f"agent{k}.log").read_text(errors="replace") for k in range(n)]
    results = []
    for o in outs:
        try:
            results.append(json.loads(o.strip().splitlines()[-1]))
        except (ValueError, IndexError):
            results.append(None)
    return AgentsRun(results, [p.returncode for p in procs], logs, time.monotonic() - t0, cpu, kill)


def fly_agents(cfg, layout: np.ndarray, timeout_s: float, *, sim_kw=None, **kw) -> AgentsRun:
    """:func:`run_agents` on a SimFleet started at ``layout`` (the emulator, real time, UDP)."""
    import sim

    with sim.SimFleet(len(layout), layout=layout, gcs_port=False, **(sim_kw or {})) as fleet:
        origin = ",".join(str(x) for x in fleet.home)
        return run_agents([e.client_port for e in fleet.endpoints], [e.sysid for e in fleet.endpoints], origin,
                          timeout_s, **kw)


def capture_spread(results: list[dict]) -> float:
    times = [r["capture"]["utc"] for r in results]
    return max(times) - min(times)


def min_pair_distance(P: np.ndarray) -> float:
    d = np.linalg.norm(P[:, None] - P[None], axis=2)
    return float(d[np.triu_indices(len(P), 1)].min())


def centralised(cfg, layout: np.ndarray, sim_kw=None, monkeypatch=None):
    """``covphoto fly``'s Fleet over a SimFleet from the same start: (FleetResult, final (n, 2) in sysid order).

    With pytest's ``monkeypatch`` the Fleet flies on virtual time (``virtual_fleet.fly_virtual``: the same
    Fleet and backend, the emulator in memory), in seconds; without it, in real time over UDP.
    """
    if monkeypatch is not None:
        from virtual_fleet import fly_virtual

        res, _, _ = fly_virtual(cfg, layout, monkeypatch, sim_kw=sim_kw)
    else:
        res, _ = fly_centralised(cfg, layout, sim_kw=sim_kw)
    names = sorted(res.final, key=lambda s: int(s[3:]))
    return res, np.array([res.final[k] for k in names])


__all__ = ["AgentsRun", "capture_spread", "centralised", "fast_mission", "fly_agents", "min_pair_distance",
           "mission_file", "run_agents"]
