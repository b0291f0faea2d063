"""The fleet on real UDP sockets (127.0.0.1, free ports), checked with pymavlink."""

from __future__ import annotations

import math
import os
import socket
import time

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as ml

from sim import Faults, Router, SimFleet, px4
from sim.vehicle import signing_timestamp

KEY = bytes(range(32))


class Client:
    """A MAVLink 2 client on the vehicle's offboard API port, built on pymavlink's codec."""

    def __init__(self, ep, key: bytes | None = None, sysid: int = 245, bind_port: int | None = None) -> None:
        self.ep = ep
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", ep.client_port if bind_port is None else bind_port))
        self.sock.settimeout(0.05)
        self.mav = ml.MAVLink(None, srcSystem=sysid, srcComponent=190)
        self.parser = ml.MAVLink(None, srcSystem=sysid, srcComponent=190)
        self.parser.robust_parsing = True
        if key is not None:
            for m in (self.mav, self.parser):
                m.signing.secret_key = key
                m.signing.timestamp = signing_timestamp()
            self.mav.signing.sign_outgoing = True
        self.dest = ("127.0.0.1", ep.vehicle_port)
        self.bad = 0

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.sock.sendto(buf, self.dest)
        return buf

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def collect(self, seconds: float, until=None) -> list:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data = self.sock.recv(65535)
            except socket.timeout:
                continue
            for m in self.parser.parse_buffer(data) or []:
                if m.get_msgId() < 0:
                    self.bad += 1
                    continue
                out.append(m)
                if until is not None and until(m):
                    return out
        return out

    def wait(self, mtype: str, timeout: float = 3.0, cond=lambda m: True):
        got = self.collect(timeout, until=lambda m: m.get_type() == mtype and cond(m))
        hits = [m for m in got if m.get_type() == mtype and cond(m)]
        return hits[-1] if hits else None

    def command(self, cmd: int, *p: float, comp: int = 1, timeout: float = 2.0, sysid: int | None = None):
        p = list(p) + [0.0] * (7 - len(p))
        self.send(self.mav.command_long_encode(sysid or self.ep.sysid, comp, cmd, 0, *p))
        ack = self.wait("COMMAND_ACK", timeout, lambda m: m.command == cmd)
        return None if ack is None else ack.result

    def setpoints(self, seconds: float, vn=0.0, ve=0.0, vd=0.0, rate: float = 20.0) -> list:
        got, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            self.send(self.mav.set_position_target_local_ned_encode(0, self.ep.sysid, 1, ml.MAV_FRAME_LOCAL_NED,
                                                                    0x0DC7, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0))
            got += self.collect(1.0 / rate)
        return got


@pytest.fixture
def fleet():
    with SimFleet(2, params={"COM_DISARM_LAND": 0.5, "MPC_TKO_SPEED": 3.0, "MPC_LAND_SPEED": 3.0}) as f:
        yield f
        assert f.error is None


@pytest.fixture
def client(fleet):
    c = Client(fleet.endpoints[0])
    assert c.wait("HEARTBEAT") is not None
    yield c
    c.close()


def test_streams_at_px4_onboard_rates(client):
    msgs = client.collect(2.0)
    count = {}
    for m in msgs:
        if m.get_srcComponent() == 1:
            count[m.get_type()] = count.get(m.get_type(), 0) + 1
    for name, hz in px4.STREAM_RATES["onboard"].items():
        if hz >= 1.0:
            assert count.get(name, 0) == pytest.approx(2.0 * hz, rel=0.3, abs=1), (name, count)
    assert all(m.get_srcSystem() == 1 for m in msgs)


def test_every_command_is_acked_truthfully(client):
    assert client.command(31999) == ml.MAV_RESULT_UNSUPPORTED  # nonsense command id
    assert client.command(ml.MAV_CMD_DO_FLIGHTTERMINATION, 1) == ml.MAV_RESULT_UNSUPPORTED
    assert client.command(ml.MAV_CMD_IMAGE_START_CAPTURE, 0, 0, 1, comp=1) == ml.MAV_RESULT_UNSUPPORTED
    assert client.command(ml.MAV_CMD_DO_SET_MODE, 129, px4.MAIN_ACRO) == ml.MAV_RESULT_UNSUPPORTED
    assert client.command(ml.MAV_CMD_DO_SET_MODE, 129, px4.MAIN_AUTO, px4.SUB_LOITER) == ml.MAV_RESULT_ACCEPTED
    assert client.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED
    hb = client.wait("HEARTBEAT", cond=lambda m: m.get_srcComponent() == 1 and m.base_mode & 128)
    assert hb is not None and px4.decode_custom_mode(hb.custom_mode) == px4.LOITER


def test_command_int_takeoff_and_land_with_auto_disarm(fleet, client):
    client.send(client.mav.command_int_encode(1, 1, 0, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0))
    assert client.wait("COMMAND_ACK").result == ml.MAV_RESULT_ACCEPTED
    client.send(client.mav.command_int_encode(1, 1, 0, ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 488.0 + 3.0))
    assert client.wait("COMMAND_ACK").result == ml.MAV_RESULT_ACCEPTED
    gp = client.wait("GLOBAL_POSITION_INT", 5.0, lambda m: m.relative_alt > 2900)
    assert gp is not None
    assert client.wait("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1
                       and px4.decode_custom_mode(m.custom_mode) == px4.LOITER) is not None
    assert client.command(ml.MAV_CMD_NAV_LAND) == ml.MAV_RESULT_ACCEPTED
    ess = client.wait("EXTENDED_SYS_STATE", 5.0, lambda m: m.landed_state == ml.MAV_LANDED_STATE_ON_GROUND)
    assert ess is not None
    hb = client.wait("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1 and not m.base_mode & 128)
    assert hb is not None, "auto-disarm after touchdown"


def test_locks_onto_first_partner(fleet, client):
    assert client.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_HOME_POSITION) == ml.MAV_RESULT_ACCEPTED
    other = Client(fleet.endpoints[0], sysid=200, bind_port=0)
    try:
        other.send(other.mav.command_long_encode(1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        # The later sender is heard (the vehicle arms), but the reply and the stream stay with the first partner.
        ack = client.wait("COMMAND_ACK", 2.0, lambda m: m.target_system == 200)
        assert ack is not None and ack.result == ml.MAV_RESULT_ACCEPTED
        assert other.collect(0.5) == []
        assert fleet.vehicles[0].armed
    finally:
        other.close()


def test_param_protocol(client):
    client.send(client.mav.param_request_list_encode(1, 1))
    values = client.collect(1.5)
    params = {m.param_id: m for m in values if m.get_type() == "PARAM_VALUE"}
    assert set(px4.PARAM_DEFAULTS) <= set(params)
    assert {m.param_count for m in params.values()} == {len(params)}
    assert sorted(m.param_index for m in params.values()) == list(range(len(params)))
    assert params["MIS_TAKEOFF_ALT"].param_type == px4.PARAM_REAL32
    assert params["MIS_TAKEOFF_ALT"].param_value == pytest.approx(2.5)
    obl = params["COM_OBL_RC_ACT"]
    assert obl.param_type == px4.PARAM_INT32 and px4.param_from_wire(obl.param_value, px4.PARAM_INT32) == 0
    # set: echoed with the new value; int32 travels bytewise as PX4 does
    client.send(client.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", px4.param_to_wire(4, px4.PARAM_INT32),
                                            px4.PARAM_INT32))
    echo = client.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert px4.param_from_wire(echo.param_value, px4.PARAM_INT32) == 4
    client.send(client.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert client.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "MIS_TAKEOFF_ALT") is not None
    client.send(client.mav.param_request_read_encode(1, 1, b"", params["MPC_XY_VEL_MAX"].param_index))
    assert client.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "MPC_XY_VEL_MAX").param_value == 12.0


def test_honoured_param_changes_behaviour(fleet, client):
    client.send(client.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 4.0, px4.PARAM_REAL32))
    client.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert client.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED
    assert client.command(ml.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == ml.MAV_RESULT_ACCEPTED
    hb = client.wait("HEARTBEAT", 6.0, lambda m: m.get_srcComponent() == 1
                     and px4.decode_custom_mode(m.custom_mode) == px4.LOITER)
    assert hb is not None
    assert client.wait("LOCAL_POSITION_NED").z == pytest.approx(-4.0, abs=0.15)


def test_message_intervals(client):
    att = ml.MAVLINK_MSG_ID_ATTITUDE
    assert client.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, att, 100_000) == ml.MAV_RESULT_ACCEPTED
    client.collect(0.2)
    n = sum(m.get_type() == "ATTITUDE" for m in client.collect(2.0))
    assert n == pytest.approx(20, abs=4)
    assert client.command(ml.MAV_CMD_GET_MESSAGE_INTERVAL, att) == ml.MAV_RESULT_ACCEPTED
    client.send(client.mav.command_long_encode(1, 1, ml.MAV_CMD_GET_MESSAGE_INTERVAL, 0, att, 0, 0, 0, 0, 0, 0))
    assert client.wait("MESSAGE_INTERVAL", 2.0, lambda m: m.message_id == att).interval_us == 100_000
    assert client.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, att, -1) == ml.MAV_RESULT_ACCEPTED
    client.collect(0.2)
    assert not any(m.get_type() == "ATTITUDE" for m in client.collect(1.0))
    assert client.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0) == ml.MAV_RESULT_ACCEPTED  # back to default
    assert sum(m.get_type() == "ATTITUDE" for m in client.collect(1.0)) > 50
    assert client.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100_000) == ml.MAV_RESULT_DENIED


def test_request_message(client):
    client.send(client.mav.command_long_encode(1, 1, ml.MAV_CMD_REQUEST_MESSAGE, 0,
                                               ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
    got = client.collect(2.0, until=lambda m: m.get_type() == "COMMAND_ACK")
    av = [m for m in got if m.get_type() == "AUTOPILOT_VERSION"]
    assert av and av[0].capabilities & ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av[0].capabilities & ml.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert got[-1].result == ml.MAV_RESULT_ACCEPTED
    assert client.command(ml.MAV_CMD_REQUEST_MESSAGE, 9999) == ml.MAV_RESULT_DENIED
    client.send(client.mav.command_long_encode(1, 100, ml.MAV_CMD_REQUEST_MESSAGE, 0,
                                               ml.MAVLINK_MSG_ID_CAMERA_INFORMATION, 0, 0, 0, 0, 0, 0))
    info = client.wait("CAMERA_INFORMATION")
    assert info is not None and info.get_srcComponent() == 100 and info.flags & ml.CAMERA_CAP_FLAGS_CAPTURE_IMAGE


def test_offboard_denied_without_setpoints_then_failsafe_when_they_stop(fleet, client):
    assert client.command(ml.MAV_CMD_DO_SET_MODE, 129, px4.MAIN_OFFBOARD) == ml.MAV_RESULT_DENIED
    assert client.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED
    assert client.command(ml.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == ml.MAV_RESULT_ACCEPTED
    client.wait("HEARTBEAT", 5.0, lambda m: m.get_srcComponent() == 1
                and px4.decode_custom_mode(m.custom_mode) == px4.LOITER)
    client.setpoints(1.3)
    assert client.command(ml.MAV_CMD_DO_SET_MODE, 129, px4.MAIN_OFFBOARD) == ml.MAV_RESULT_ACCEPTED
    client.setpoints(0.5, vn=1.0)
    t_stop = time.monotonic()
    msgs = client.collect(2.5)
    texts = [m for m in msgs if m.get_type() == "STATUSTEXT" and "offboard" in m.text.lower()]
    assert texts, "failsafe announced"
    modes = [px4.decode_custom_mode(m.custom_mode) for m in msgs
             if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    assert modes[-1] == px4.LOITER
    assert time.monotonic() - t_stop >= 1.0


def test_garbage_and_foreign_messages_change_nothing(fleet, client):
    assert client.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED
    rng = np.random.default_rng(0)
    good = client.mav.command_long_encode(1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0).pack(client.mav)
    for k in range(200):
        client.send_raw(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
        client.send_raw(good[: int(rng.integers(1, len(good)))])  # truncated: must not disarm
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        client.send_raw(bytes(bad_crc))
        if k % 20 == 19:
            time.sleep(0.02)  # stay within the socket's receive buffer
    # a perfectly valid disarm, but for system 7
    client.send(client.mav.command_long_encode(7, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0))
    time.sleep(0.3)
    st = fleet.stats(0)
    assert st["rx_bad"] >= 200 and st["rx_other_system"] >= 1
    assert fleet.vehicles[0].armed
    assert client.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_HOME_POSITION) == ml.MAV_RESULT_ACCEPTED
    assert client.wait("ATTITUDE") is not None and fleet.error is None


def test_signing_accepts_only_signed_fresh_messages():
    with SimFleet(1, signing_key=KEY) as fleet:
        ep = fleet.endpoints[0]
        signed = Client(ep, key=KEY)
        try:
            # everything the vehicle sends is signed with the key: a keyed parser accepts it
            assert signed.wait("HEARTBEAT") is not None and signed.bad == 0
            assert signed.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_HOME_POSITION) == 0
            unsigned = ml.MAVLink(None, srcSystem=245, srcComponent=190)
            arm = unsigned.command_long_encode(1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            signed.send_raw(arm.pack(unsigned))
            assert signed.wait("COMMAND_ACK", 1.0) is None and not fleet.vehicles[0].armed
            wrong = ml.MAVLink(None, srcSystem=245, srcComponent=190)
            wrong.signing.secret_key, wrong.signing.sign_outgoing = bytes(32), True
            wrong.signing.timestamp = signing_timestamp()
            signed.send_raw(arm.pack(wrong))
            assert signed.wait("COMMAND_ACK", 1.0) is None and not fleet.vehicles[0].armed
            # a correctly signed arm works once; the same bytes replayed are refused
            frame = signed.send(signed.mav.command_long_encode(1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0,
                                                               0, 0, 0))
            assert signed.wait("COMMAND_ACK").result == ml.MAV_RESULT_ACCEPTED
            assert signed.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ml.MAV_RESULT_ACCEPTED
            signed.send_raw(frame)
            assert signed.wait("COMMAND_ACK", 1.0) is None and not fleet.vehicles[0].armed
            assert fleet.stats(0)["rx_bad_signature"] >= 3
        finally:
            signed.close()


def test_camera_capture_writes_an_image_and_reports_its_geotag(tmp_path):
    calls = []

    def renderer(east, north, alt, yaw):
        calls.append((east, north, alt, yaw))
        img = np.zeros((48, 64, 3), np.uint8)
        img[..., 0] = 200  # pure red in the renderers' RGB
        return img

    with SimFleet(2, layout=[[0.0, 0.0], [10.0, 20.0]], image_dir=str(tmp_path), renderer=renderer) as fleet:
        c = Client(fleet.endpoints[1])
        try:
            c.wait("HEARTBEAT")
            assert c.command(ml.MAV_CMD_IMAGE_START_CAPTURE, 0, 0, 1, 1, comp=100) == ml.MAV_RESULT_ACCEPTED
            cap = c.wait("CAMERA_IMAGE_CAPTURED", 3.0)
            gp = c.wait("GLOBAL_POSITION_INT")
            assert cap.get_srcComponent() == 100 and cap.capture_result == 1 and cap.image_index == 0
            assert (cap.lat, cap.lon) == (gp.lat, gp.lon) and cap.relative_alt == 0
            assert list(cap.q) == pytest.approx([1, 0, 0, 0])
            assert calls[0][:3] == pytest.approx((10.0, 20.0, 0.0))
            path = cap.file_url.removeprefix("file://")
            assert cap.file_url.startswith("file://") and os.path.dirname(path) == str(tmp_path)
            written = cv2.imread(path)  # OpenCV reads BGR: red is the last channel
            assert written.shape == (48, 64, 3)
            assert written[..., 2].min() == 200 and written[..., :2].max() == 0
            # interval capture: 3 images 0.2 s apart
            assert c.command(ml.MAV_CMD_IMAGE_START_CAPTURE, 0, 0.2, 3, comp=100) == ml.MAV_RESULT_ACCEPTED
            caps = [m for m in c.collect(1.5) if m.get_type() == "CAMERA_IMAGE_CAPTURED"]
            assert [m.image_index for m in caps] == [1, 2, 3]
        finally:
            c.close()


def test_faults_kill_cut_loss_latency():
    faults = {1: Faults(loss=0.5), 2: Faults(latency=0.3)}
    with SimFleet(4, faults=faults, seed=1) as fleet:
        cs = [Client(e) for e in fleet.endpoints]
        try:
            for c in cs:
                assert c.wait("HEARTBEAT") is not None
            for c in cs:
                c.collect(0.1)  # drop the backlog
            n_full = n_lossy = 0
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                n_full += len(cs[0].collect(0.01))
                n_lossy += len(cs[1].collect(0.01))
            assert 0.35 < n_lossy / n_full < 0.65
            t = time.monotonic()
            assert cs[2].command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_HOME_POSITION) == 0
            assert time.monotonic() - t >= 0.6  # 0.3 s each way
            fleet.cut_link(3, duration=0.8)
            cs[3].collect(0.1)
            assert cs[3].collect(0.5) == []
            assert len(cs[3].collect(1.0)) > 50  # back after the cut
            fleet.kill(0)
            cs[0].collect(0.1)
            assert cs[0].collect(1.0) == []
            assert cs[0].command(ml.MAV_CMD_REQUEST_MESSAGE, 242, timeout=1.0) is None
        finally:
            for c in cs:
                c.close()


def test_scripted_link_cut_and_death_times():
    with SimFleet(2, faults={0: Faults(cut_at=0.5, cut_for=0.7), 1: Faults(die_at=0.6)}) as fleet:
        cs = [Client(e) for e in fleet.endpoints]
        try:
            arrivals = [[], []]
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                for k, c in enumerate(cs):
                    if c.collect(0.01):
                        arrivals[k].append(time.monotonic() - end + 2.0)
            gaps0 = np.diff(arrivals[0])
            assert gaps0.max() > 0.5 and arrivals[0][-1] > 1.5
            assert arrivals[1][-1] < 0.9
        finally:
            for c in cs:
                c.close()


def test_router_lets_one_client_hear_every_vehicle():
    fleet = SimFleet(3)
    listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listen.bind(("127.0.0.1", 0))
    listen.settimeout(0.05)
    router = Router.for_fleet(fleet, [listen.getsockname()])
    with router, fleet:
        parser = ml.MAVLink(None, 245, 190)
        parser.robust_parsing = True
        seen, end = {}, time.monotonic() + 1.5
        while time.monotonic() < end:
            try:
                data, addr = listen.recvfrom(65535)
            except socket.timeout:
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "GLOBAL_POSITION_INT":
                    seen[m.get_srcSystem()] = m
        assert set(seen) == {1, 2, 3}
        assert seen[2].lon > seen[1].lon  # grid: vehicle 2 starts 3 m east
        # a command through the router reaches only its target system
        enc = ml.MAVLink(None, 245, 190)
        listen.sendto(enc.command_long_encode(2, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc),
                      ("127.0.0.1", router.client_port))
        time.sleep(0.5)
        assert [v.armed for v in fleet.vehicles] == [False, True, False]
        assert router.forwarded["to_clients"] > 100
    listen.close()


def test_layouts():
    from covphoto import Region, grid_configuration

    from sim import layout_positions

    region = Region.rectangle(0.0, 0.0, 1.5, 1.5)
    assert np.allclose(layout_positions(4, "grid", region=region), grid_configuration(region, 4))
    rnd = layout_positions(5, "random", seed=3, region=region)
    assert region.contains(rnd).all() and np.allclose(rnd, layout_positions(5, "random", seed=3, region=region))
    assert layout_positions(4, "grid", spacing=2.0).tolist() == [[0, 0], [2, 0], [0, 2], [2, 2]]
    with pytest.raises(ValueError):
        layout_positions(3, [[0, 0], [1, 1]])
    with pytest.raises(ValueError):
        layout_positions(2, "spiral")


def test_runtime_battery_drain_and_gps_loss_through_the_fleet():
    with SimFleet(2, params={"RTL_RETURN_ALT": 3.0, "MPC_TKO_SPEED": 3.0}) as fleet:
        cs = [Client(e) for e in fleet.endpoints]
        try:
            for c in cs:
                c.wait("HEARTBEAT")
            fleet.set_gps(1, False)
            assert cs[1].command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_TEMPORARILY_REJECTED
            c = cs[0]
            assert c.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED
            assert c.command(ml.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == ml.MAV_RESULT_ACCEPTED
            c.wait("HEARTBEAT", 4.0, lambda m: m.get_srcComponent() == 1
                   and px4.decode_custom_mode(m.custom_mode) == px4.LOITER)
            fleet.drain_battery(0, 0.2, level=0.2)
            msgs = c.collect(1.5)
            texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
            assert "Critical battery level!" in texts
            modes = [px4.decode_custom_mode(m.custom_mode) for m in msgs
                     if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
            assert modes[-1] in (px4.RTL, px4.LAND)
            ss = [m for m in msgs if m.get_type() == "SYS_STATUS"][-1]
            assert ss.battery_remaining < 10
        finally:
            for c in cs:
                c.close()
