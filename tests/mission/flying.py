"""Helpers shared by the flight tests: short missions against the in-process simulator."""

from __future__ import annotations

import threading

import numpy as np

from mission.config import MissionConfig, VehicleConfig, build_coverage, default_mission
from mission.vehicle import GeoPoint

#: Test missions fly low and fast so each takes tens of seconds.
FAST = dict(altitude=1.0, gain=2.0, max_speed=1.0, converge_timeout_s=60.0)


def fast_mission(**kw) -> MissionConfig:
    return default_mission().with_overrides(**{**FAST, **kw})


def fly_centralised(cfg: MissionConfig, layout: np.ndarray, backend: str = "pymavlink", *, sim_kw=None, at=(),
                    **fleet_kw):
    """Fly ``cfg`` with a Fleet over a SimFleet started at ``layout``; returns (FleetResult, SimFleet).

    ``at``: ``[(seconds, fn(sim_fleet)), ...]`` fault drills run on timers during the flight.
    """
    import sim
    from mission.backends import open_vehicles
    from mission.clock import MonotonicClock
    from mission.fleet import Fleet

    with sim.SimFleet(len(layout), layout=layout, gcs_port=False, **(sim_kw or {})) as fleet:
        timers = [threading.Timer(t, fn, (fleet,)) for t, fn in at]
        for tm in timers:
            tm.start()
        vcs = tuple(VehicleConfig(f"udpin://127.0.0.1:{e.client_port}", e.sysid) for e in fleet.endpoints)
        cfg = cfg.with_overrides(vehicles=vcs, origin=GeoPoint(*fleet.home), backend=backend)
        clock = MonotonicClock()
        vehicles, close = open_vehicles(cfg, clock)
        try:
            return Fleet(vehicles, cfg, build_coverage(cfg), clock=clock, **fleet_kw).run(), fleet
        finally:
            for tm in timers:
                tm.cancel()
            close()


def fly_decentralised(cfg: MissionConfig, layout: np.ndarray):
    """N ``run_agent`` instances (threads), each on its own link to a router that forwards every vehicle."""
    import sim
    from sim import free_udp_ports
    from mission.agent import NeighbourTable, run_agent
    from mission.clock import MonotonicClock
    from mission.link import MavLink
    from mission.mavlink_vehicle import MavlinkVehicle

    n = len(layout)
    ports = free_udp_ports(n)
    clock = MonotonicClock()
    stop = threading.Event()
    fleet = sim.SimFleet(n, layout=layout, gcs_port=False)
    router = sim.Router.for_fleet(fleet, [("127.0.0.1", p) for p in ports])
    results: list = [None] * n
    links = [MavLink(f"udpin://127.0.0.1:{p}", source_component=191) for p in ports]
    with router, fleet:
        origin = GeoPoint(*fleet.home)
        cov = build_coverage(cfg)

        def agent(k: int) -> None:
            sid = fleet.endpoints[k].sysid
            v = MavlinkVehicle(links[k], sid, origin=origin, clock=clock)
            table = NeighbourTable(links[k], sid, clock)
            results[k] = run_agent(cfg, cov, v, table, origin, clock=clock, stop=stop)
            v.close()

        threads = [threading.Thread(target=agent, args=(k,)) for k in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    for lk in links:
        lk.close()
    return results
