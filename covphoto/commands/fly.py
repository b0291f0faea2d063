"""``covphoto fly``: the command-line layer of :mod:`mission.fly`.

``mission`` never imports ``sim``; this CLI-layer module is where ``covphoto fly --sim N``
wires the two together: it starts N simulated PX4 vehicles of ``sim/`` in this process
and hands them to :func:`mission.fly.run`.
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

from covphoto.errors import InputError
from mission import fly as _fly

HELP = _fly.HELP
configure = _fly.configure


@contextlib.contextmanager
def simulated_fleet(n: int, cfg: Any, **sim_kw: Any) -> Iterator[tuple[Any, Any]]:
    """Start ``n`` simulated PX4 vehicles and point the mission config ``cfg`` at them.

    The vehicles start on the ground at seeded random positions inside Q
    (:func:`mission.fly.sim_layout`); the region frame's origin is the simulator's home.
    Yields ``(sim_fleet, cfg)``.
    """
    import sim
    from mission.config import VehicleConfig
    from mission.vehicle import GeoPoint

    if n < 2:
        raise InputError("--sim needs at least 2 vehicles")
    sim_kw.setdefault("layout", _fly.sim_layout(cfg, n))
    sim_kw.setdefault("gcs_port", False)
    with sim.SimFleet(n, **sim_kw) as fleet:
        vehicles = tuple(VehicleConfig(connect=f"udpin://{e.host}:{e.client_port}", system_id=e.sysid)
                         for e in fleet.endpoints)
        yield fleet, replace(cfg, vehicles=vehicles, origin=GeoPoint(*fleet.home))


def run(args: argparse.Namespace) -> int:
    return _fly.run(args, simulator=simulated_fleet)
