"""An agent's geotag at the capture: its GLOBAL_POSITION_INT as the network carries it, else its own link's
position taken to geodetic (once, through MAVProxy on PX4 SITL, an agent never heard its own vehicle on the
network and reported its capture without a position)."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as ml

from covphoto.geodesy import geodetic_to_enu
from mission.backends.vehicle import GeoPoint, VehicleState
from mission.shell.agent import _AgentRecord
from mission.shell.neighbours import NeighbourTable

ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)


class Clock:
    """A clock that stands still (nothing here waits)."""

    def now(self) -> float:
        return 100.0

    def sleep(self, seconds: float) -> None:
        pass


class Link:
    def subscribe_all(self, handler) -> None:
        self.handler = handler


class Vehicle:
    name = "sys2"

    def state(self) -> VehicleState:
        return VehicleState(name="sys2", position=np.array([3.0, 4.0]), altitude=2.5)


class Runner:
    vehicle = Vehicle()
    name = "sys2"


def record(link: Link) -> _AgentRecord:
    table = NeighbourTable(link, own_id=2, clock=Clock())
    return _AgentRecord(Runner(), table, ORIGIN, Clock(), None, 0.0, 0.0, None)


def test_without_its_own_global_position_on_the_network_the_geotag_is_its_own_links_position():
    lat, lon, alt = record(Link()).geotag(Vehicle().state())
    assert np.allclose(geodetic_to_enu(lat, lon, alt, ORIGIN), [3.0, 4.0, 2.5], atol=1e-6)


def test_heard_on_the_network_the_geotag_is_its_global_position_int():
    link = Link()
    rec = record(link)
    mav = ml.MAVLink(None, srcSystem=2, srcComponent=1)
    msg = ml.MAVLink_global_position_int_message(1000, int(47.3978 * 1e7), int(8.5457 * 1e7), 491000, 3000,
                                                 0, 0, 0, 0)
    msg.pack(mav)  # stamps its source: system 2, our own
    link.handler(msg)
    lat, lon, alt = rec.geotag(Vehicle().state())
    assert (lat, lon, alt) == pytest.approx((47.3978, 8.5457, 491.0))
