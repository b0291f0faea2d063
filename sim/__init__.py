"""Simulated vehicles for covphoto: PX4-like MAVLink multicopters on UDP.

Public API
----------
- :class:`SimFleet` -- N emulated PX4 vehicles in-process (one background thread),
  a context manager; ``fleet.endpoints`` says where to connect.
- :class:`Faults` -- per-vehicle scripted faults (loss, latency, link cut, death,
  battery drain, no GPS).
- :class:`Vehicle` -- one vehicle, sans I/O (drive it with a manual clock in tests).
- :class:`Router` -- a small mavlink-router-like UDP forwarder (``sim.router``).
- :func:`placeholder_renderer` -- the default camera image.
"""

from sim.clock import ManualClock, RealClock
from sim.fleet import DEFAULT_HOME, Endpoint, Faults, SimFleet, free_udp_ports, layout_positions
from sim.render import placeholder_renderer
from sim.router import Router
from sim.vehicle import CaptureRequest, Vehicle, VehicleOptions

__all__ = [
    "CaptureRequest", "DEFAULT_HOME", "Endpoint", "Faults", "ManualClock", "RealClock", "Router", "SimFleet",
    "Vehicle", "VehicleOptions", "free_udp_ports", "layout_positions", "placeholder_renderer",
]
