"""Sans-IO tests of one simulated PX4 vehicle, driven by a manual clock (deterministic)."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as ml

from sim import px4
from sim.vehicle import Vehicle, VehicleOptions

CLIENT = ("127.0.0.1", 40000)
HOME = (47.397742, 8.545594, 488.0)


class Bench:
    """A vehicle plus a client-side encoder/decoder, on a manual time line."""

    def __init__(self, start=(0.0, 0.0), params=None, **kw) -> None:
        self.t = 0.0
        self.v = Vehicle(1, start, HOME, [("onboard", CLIENT)], self.t,
                         options=VehicleOptions(params=params or {}, **kw))
        self.tx = ml.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = ml.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx.robust_parsing = True
        self.inbox: list = []

    def send(self, msg) -> None:
        self.v.receive(0, msg.pack(self.tx), CLIENT, self.t)
        self._collect()

    def _collect(self) -> None:
        for _, buf, _dest in self.v.drain():
            self.inbox.extend(self.rx.parse_buffer(buf) or [])

    def run(self, seconds: float, setpoint=None, sp_rate: float = 20.0) -> None:
        end = self.t + seconds
        next_sp = self.t
        while self.t < end - 1e-9:
            self.t = round(self.t + 0.01, 6)
            if setpoint is not None and self.t >= next_sp:
                self.send(setpoint())
                next_sp += 1.0 / sp_rate
            self.v.update(self.t)
            self._collect()

    def command(self, cmd, *p, comp=1):
        p = list(p) + [0.0] * (7 - len(p))
        self.inbox.clear()
        self.send(self.tx.command_long_encode(1, comp, cmd, 0, *p))
        acks = [m for m in self.inbox if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        assert len(acks) == 1, f"expected exactly one ack for {cmd}, got {acks}"
        return acks[0].result

    def take(self, mtype):
        return [m for m in self.inbox if m.get_type() == mtype]


def vel_sp(vn, ve, vd, mask=0x0DC7, frame=ml.MAV_FRAME_LOCAL_NED, yaw=0.0, yaw_rate=0.0, x=0.0, y=0.0, z=0.0):
    def make():
        return ml.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, x, y, z, vn, ve, vd,
                                                                 0, 0, 0, yaw, yaw_rate)
    return make


def fly_to_offboard(b: Bench, alt=3.0) -> None:
    b.send(b.tx.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", alt, px4.PARAM_REAL32))
    assert b.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED
    assert b.command(ml.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == ml.MAV_RESULT_ACCEPTED
    b.run(6.0)
    assert b.v.mode == px4.LOITER and abs(b.v.alt - alt) < 0.15
    hold = vel_sp(0, 0, 0)
    b.run(1.2, hold)
    b.inbox.clear()
    b.send(b.tx.command_long_encode(1, 1, ml.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0))
    assert b.take("COMMAND_ACK")[0].result == ml.MAV_RESULT_ACCEPTED
    assert b.v.mode == px4.OFFBOARD


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds_and_lands_and_disarms():
    b = Bench(params={"COM_DISARM_LAND": 1.0})
    fly_to_offboard(b, alt=4.0)
    assert b.v.landed_state == ml.MAV_LANDED_STATE_IN_AIR
    assert b.command(ml.MAV_CMD_NAV_LAND) == ml.MAV_RESULT_ACCEPTED
    b.run(4.0)
    assert b.v.landed_state == ml.MAV_LANDED_STATE_LANDING
    b.run(4.0)
    assert b.v.alt == 0.0 and not b.v.in_air
    assert not b.v.armed, "auto-disarm after COM_DISARM_LAND on the ground"
    assert any("Disarmed" in s for _, _, s in b.v.statustexts)


def test_type_mask_velocity_only_moves_at_the_commanded_velocity():
    b = Bench()
    fly_to_offboard(b)
    n0, e0, d0 = b.v.n, b.v.e, b.v.d
    b.run(4.0, vel_sp(1.0, -0.5, 0.0))
    assert b.v.vn == pytest.approx(1.0, abs=0.02) and b.v.ve == pytest.approx(-0.5, abs=0.02)
    assert b.v.n - n0 == pytest.approx(4.0 - 0.25, abs=0.3)  # minus the lag
    assert b.v.d == pytest.approx(d0, abs=0.05)


def test_type_mask_position_only_converges_and_velocity_fields_are_ignored():
    b = Bench()
    fly_to_offboard(b)
    # position-only mask 0x0DF8; the velocity fields carry junk that must be ignored
    b.run(12.0, vel_sp(50.0, 50.0, 50.0, mask=0x0DF8, x=5.0, y=-3.0, z=-6.0))
    assert (b.v.n, b.v.e, b.v.d) == pytest.approx((5.0, -3.0, -6.0), abs=0.05)


def test_type_mask_position_and_velocity_and_yaw():
    b = Bench()
    fly_to_offboard(b)
    b.run(10.0, vel_sp(0.0, 0.0, 0.0, mask=0x09C0, x=2.0, y=2.0, z=-3.0, yaw=1.0))
    assert (b.v.n, b.v.e) == pytest.approx((2.0, 2.0), abs=0.05)
    assert b.v.yaw == pytest.approx(1.0, abs=0.01)


def test_type_mask_yaw_rate_turns_and_yaw_ignored_keeps_heading():
    b = Bench()
    fly_to_offboard(b)
    b.run(1.0, vel_sp(0, 0, 0, mask=0x05C7, yaw=2.5, yaw_rate=0.5))  # yaw ignored, rate used
    assert b.v.yaw == pytest.approx(0.5, abs=0.05)
    y = b.v.yaw
    b.run(1.0, vel_sp(0, 0, 0, mask=0x0DC7, yaw=2.5, yaw_rate=0.5))  # both ignored: hold heading
    assert b.v.yaw == pytest.approx(y, abs=1e-9)


def test_body_ned_velocity_is_rotated_by_heading():
    b = Bench()
    fly_to_offboard(b)
    b.run(4.0, vel_sp(0, 0, 0, mask=0x09C7, yaw=math.pi / 2))  # face east
    b.run(4.0, vel_sp(1.0, 0.0, 0.0, mask=0x0DC7, frame=ml.MAV_FRAME_BODY_NED))
    assert b.v.ve == pytest.approx(1.0, abs=0.03) and b.v.vn == pytest.approx(0.0, abs=0.03)


def test_unsupported_frame_setpoints_are_rejected_and_do_not_keep_offboard_alive():
    b = Bench()
    b.run(1.5, vel_sp(1, 0, 0, frame=ml.MAV_FRAME_GLOBAL_INT))
    assert b.v.stats["rx_setpoints_rejected"] > 0 and not b.v.offboard_available(b.t)


def test_offboard_requires_a_setpoint_stream_for_about_a_second():
    b = Bench()
    assert b.command(ml.MAV_CMD_DO_SET_MODE, 129, 6) == ml.MAV_RESULT_DENIED
    b.run(0.4, vel_sp(0, 0, 0))
    assert b.command(ml.MAV_CMD_DO_SET_MODE, 129, 6) == ml.MAV_RESULT_DENIED
    b.run(0.7, vel_sp(0, 0, 0))
    assert b.command(ml.MAV_CMD_DO_SET_MODE, 129, 6) == ml.MAV_RESULT_ACCEPTED


def test_a_stream_slower_than_2hz_does_not_enable_offboard():
    b = Bench()
    b.run(3.0, vel_sp(0, 0, 0), sp_rate=1.5)
    assert b.command(ml.MAV_CMD_DO_SET_MODE, 129, 6) == ml.MAV_RESULT_DENIED


@pytest.mark.parametrize("action,mode", [(0, px4.LOITER), (5, px4.LOITER), (4, px4.LAND), (3, px4.RTL)])
def test_offboard_loss_failsafe_follows_com_obl_rc_act(action, mode):
    b = Bench(params={"COM_OBL_RC_ACT": action, "COM_OF_LOSS_T": 0.5})
    fly_to_offboard(b)
    b.inbox.clear()
    b.run(0.45)
    assert b.v.mode == px4.OFFBOARD
    b.run(0.2)
    assert b.v.mode == mode
    texts = [m.text for m in b.take("STATUSTEXT")]
    assert any("offboard" in t.lower() for t in texts), texts


def test_arming_denied_without_valid_position():
    b = Bench()
    b.v.gps_ok = False
    assert b.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_TEMPORARILY_REJECTED
    assert not b.v.armed
    assert any("Arming denied" in m.text for m in b.take("STATUSTEXT"))
    b.v.gps_ok = True
    assert b.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED


def test_disarm_in_air_is_refused_unless_forced():
    b = Bench()
    fly_to_offboard(b)
    assert b.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ml.MAV_RESULT_TEMPORARILY_REJECTED
    assert b.v.armed


def test_preflight_auto_disarm_when_armed_but_never_taking_off():
    b = Bench(params={"COM_DISARM_PRFLT": 2.0})
    assert b.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED
    b.run(1.9)
    assert b.v.armed
    b.run(0.2)
    assert not b.v.armed


def test_rtl_climbs_returns_home_and_lands():
    b = Bench(params={"RTL_RETURN_ALT": 5.0, "COM_DISARM_LAND": 0.5})
    fly_to_offboard(b)
    b.run(5.0, vel_sp(2.0, 1.0, 0.0))
    assert math.hypot(b.v.n, b.v.e) > 5
    assert b.command(ml.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ml.MAV_RESULT_ACCEPTED
    b.run(30.0)
    assert math.hypot(b.v.n, b.v.e) < 0.5 and not b.v.in_air and not b.v.armed


def test_battery_drain_triggers_return_then_land():
    b = Bench(params={"RTL_RETURN_ALT": 3.0})
    fly_to_offboard(b)
    b.v.battery, b.v.battery_drain = 0.16, 0.05
    b.run(1.0, vel_sp(0, 0, 0))
    assert b.v.mode == px4.OFFBOARD  # low: a warning only
    b.run(1.0, vel_sp(0, 0, 0))
    texts = [s for _, _, s in b.v.statustexts]
    assert "Low battery level!" in texts and "Critical battery level!" in texts
    assert b.v.mode == px4.RTL  # critical: COM_LOW_BAT_ACT 3 returns
    b.run(0.6)
    assert b.v.mode == px4.LAND  # emergency: lands where it is
    assert b.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED  # already armed


def test_heartbeat_encodes_px4_custom_mode_and_armed_flag():
    b = Bench()
    b.run(1.05)
    hb = [m for m in b.take("HEARTBEAT") if m.get_srcComponent() == 1][-1]
    assert hb.autopilot == ml.MAV_AUTOPILOT_PX4 and hb.type == ml.MAV_TYPE_QUADROTOR
    assert hb.base_mode & ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 3 << 16  # POSCTL
    cam = [m for m in b.take("HEARTBEAT") if m.get_srcComponent() == 100]
    assert cam and cam[0].type == ml.MAV_TYPE_CAMERA
    fly_to_offboard(b)
    b.inbox.clear()
    b.run(1.05, vel_sp(0, 0, 0))
    hb = [m for m in b.take("HEARTBEAT") if m.get_srcComponent() == 1][-1]
    assert hb.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 6 << 16


def test_local_origin_is_the_start_and_global_position_is_home_plus_offset():
    b = Bench(start=(30.0, 40.0))
    b.run(0.1)
    lp = b.take("LOCAL_POSITION_NED")[-1]
    gp = b.take("GLOBAL_POSITION_INT")[-1]
    assert (lp.x, lp.y, lp.z) == (0.0, 0.0, 0.0)
    north = math.radians(gp.lat / 1e7 - HOME[0]) * 6378137.0
    east = math.radians(gp.lon / 1e7 - HOME[1]) * 6378137.0 * math.cos(math.radians(HOME[0]))
    assert (east, north) == pytest.approx((30.0, 40.0), abs=0.02)
    assert gp.alt == 488000 and gp.relative_alt == 0


def test_position_noise_is_seeded():
    def reports(seed):
        b = Bench(position_noise=0.1, seed=seed)
        b.run(0.5)
        return [m.x for m in b.take("LOCAL_POSITION_NED")]
    assert reports(3) == reports(3) != reports(4)
    assert any(abs(x) > 0 for x in reports(3))


def test_dynamics_respect_speed_and_acceleration_limits():
    b = Bench(params={"MPC_XY_VEL_MAX": 2.0, "MPC_ACC_HOR": 1.0})
    fly_to_offboard(b)
    speeds = []
    for _ in range(100):
        b.run(0.05, vel_sp(10.0, 0.0, 0.0))
        speeds.append(b.v.vn)
        assert math.hypot(b.v.an, b.v.ae) <= 1.0 + 1e-9
    assert speeds[int(1.8 / 0.05)] < 2.0 - 0.1  # 1 m/s^2 cannot reach 2 m/s in 1.8 s
    assert max(speeds) <= 2.0 + 1e-6 and speeds[-1] == pytest.approx(2.0, abs=0.05)


def test_same_inputs_same_trajectory():
    def trajectory():
        b = Bench()
        fly_to_offboard(b)
        b.run(2.0, vel_sp(1.0, 2.0, -0.5))
        return b.v.n, b.v.e, b.v.d
    assert trajectory() == trajectory()


@pytest.mark.parametrize("main,sub,mode", [
    (px4.MAIN_POSCTL, 0, px4.POSCTL), (px4.MAIN_AUTO, px4.SUB_LOITER, px4.LOITER),
    (px4.MAIN_AUTO, px4.SUB_LAND, px4.LAND), (px4.MAIN_AUTO, px4.SUB_RTL, px4.RTL),
])
def test_do_set_mode_switches_to_the_px4_modes(main, sub, mode):
    b = Bench()
    fly_to_offboard(b)
    assert b.command(ml.MAV_CMD_DO_SET_MODE, 129, main, sub) == ml.MAV_RESULT_ACCEPTED
    assert b.v.mode == mode
    b.inbox.clear()
    b.run(1.05)
    hb = [m for m in b.take("HEARTBEAT") if m.get_srcComponent() == 1][-1]
    assert px4.decode_custom_mode(hb.custom_mode) == mode


def test_do_set_mode_auto_takeoff_climbs_and_mode_without_custom_flag_is_unsupported():
    b = Bench()
    assert b.command(ml.MAV_CMD_DO_SET_MODE, 0, px4.MAIN_POSCTL) == ml.MAV_RESULT_UNSUPPORTED
    assert b.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED
    assert b.command(ml.MAV_CMD_DO_SET_MODE, 129, px4.MAIN_AUTO, px4.SUB_TAKEOFF) == ml.MAV_RESULT_ACCEPTED
    b.run(0.5)
    assert b.v.landed_state == ml.MAV_LANDED_STATE_TAKEOFF
    b.run(5.0)
    assert b.v.mode == px4.LOITER and b.v.alt == pytest.approx(2.5, abs=0.1)


def test_sys_status_health_bits_follow_gps_and_battery():
    b = Bench()
    b.run(0.05)
    ss = b.take("SYS_STATUS")[-1]
    gps, prearm = ml.MAV_SYS_STATUS_SENSOR_GPS, ml.MAV_SYS_STATUS_PREARM_CHECK
    for bit in (ml.MAV_SYS_STATUS_SENSOR_3D_GYRO, ml.MAV_SYS_STATUS_SENSOR_3D_ACCEL, ml.MAV_SYS_STATUS_SENSOR_3D_MAG,
                gps, prearm):
        assert ss.onboard_control_sensors_present & bit and ss.onboard_control_sensors_health & bit
    assert ss.battery_remaining == 100
    b.v.gps_ok = False
    b.inbox.clear()
    b.run(0.25)
    ss = b.take("SYS_STATUS")[-1]
    assert not ss.onboard_control_sensors_health & gps and not ss.onboard_control_sensors_health & prearm
    assert ss.onboard_control_sensors_present & gps


def test_home_position_is_the_start():
    b = Bench(start=(-12.0, 7.0))
    b.run(0.05)
    hp = b.take("HOME_POSITION")[-1]
    gp = b.take("GLOBAL_POSITION_INT")[-1]
    assert (hp.latitude, hp.longitude, hp.altitude) == (gp.lat, gp.lon, 488000)
    assert (hp.x, hp.y, hp.z) == (0.0, 0.0, 0.0)


def test_commands_for_other_systems_are_counted_and_ignored():
    b = Bench()
    b.send(b.tx.command_long_encode(9, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert not b.v.armed and b.v.stats["rx_other_system"] == 1 and not b.take("COMMAND_ACK")
    b.send(b.tx.command_long_encode(1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert b.v.armed


def test_global_int_setpoints_fly_to_a_geodetic_point():
    b = Bench(start=(10.0, 20.0))
    fly_to_offboard(b)
    # region-frame target (16, 17) at 5 m above home: local NED (-3, 6, -5) from the start
    lat = HOME[0] + math.degrees(17.0 / 6378137.0)
    lon = HOME[1] + math.degrees(16.0 / (6378137.0 * math.cos(math.radians(HOME[0]))))

    def sp():
        return ml.MAVLink_set_position_target_global_int_message(
            0, 1, 1, ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0x0DF8, int(round(lat * 1e7)), int(round(lon * 1e7)),
            5.0, 0, 0, 0, 0, 0, 0, 0, 0)
    b.run(12.0, sp)
    assert (b.v.east, b.v.north, b.v.alt) == pytest.approx((16.0, 17.0, 5.0), abs=0.05)
    assert (b.v.n, b.v.e) == pytest.approx((-3.0, 6.0), abs=0.05)
