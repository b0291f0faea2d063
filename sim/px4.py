"""PX4 facts the simulated vehicles reproduce: modes, parameters, stream rates.

Kept in one table-like module so the behaviour is easy to audit against PX4.
"""

from __future__ import annotations

import struct

# Main modes (px4_custom_mode.h) and AUTO sub-modes.
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

#: The (main, sub) modes this simulator flies.  Sub is 0 for non-AUTO modes.
POSCTL = (MAIN_POSCTL, 0)
OFFBOARD = (MAIN_OFFBOARD, 0)
TAKEOFF = (MAIN_AUTO, SUB_TAKEOFF)
LOITER = (MAIN_AUTO, SUB_LOITER)
LAND = (MAIN_AUTO, SUB_LAND)
RTL = (MAIN_AUTO, SUB_RTL)
SUPPORTED_MODES = {POSCTL: "POSCTL", OFFBOARD: "OFFBOARD", TAKEOFF: "AUTO.TAKEOFF",
                   LOITER: "AUTO.LOITER", LAND: "AUTO.LAND", RTL: "AUTO.RTL"}


def custom_mode(mode: tuple[int, int]) -> int:
    """Encode (main, sub) as PX4's HEARTBEAT custom_mode: ``main << 16 | sub << 24``."""
    return (mode[0] << 16) | (mode[1] << 24)


def decode_custom_mode(value: int) -> tuple[int, int]:
    """Decode a PX4 custom_mode into (main, sub)."""
    return (value >> 16) & 0xFF, (value >> 24) & 0xFF


def mode_name(mode: tuple[int, int]) -> str:
    """Human name of a PX4 mode, e.g. ``"AUTO.LOITER"``."""
    return SUPPORTED_MODES.get(mode, f"MODE({mode[0]},{mode[1]})")


# MAV_PARAM_TYPE
PARAM_INT32 = 6
PARAM_REAL32 = 9

#: Parameters honoured by the simulator: name -> (default, MAV_PARAM_TYPE).
#: Defaults are PX4's, except COM_LOW_BAT_ACT (PX4: 0 = warn only), set to 3
#: (return at critical, land at emergency) so the battery-drain fault ends in a
#: failsafe as the issue asks; COM_OBL_RC_ACT 0-2 (modes needing RC) fall back to
#: Hold because the simulator has no RC, as PX4 does without manual control.
PARAM_DEFAULTS: dict[str, tuple[float, int]] = {
    "MAV_SYS_ID": (1, PARAM_INT32),
    "MIS_TAKEOFF_ALT": (2.5, PARAM_REAL32),
    "COM_OF_LOSS_T": (1.0, PARAM_REAL32),
    "COM_OBL_RC_ACT": (0, PARAM_INT32),
    "COM_DISARM_LAND": (2.0, PARAM_REAL32),
    "COM_DISARM_PRFLT": (10.0, PARAM_REAL32),
    "COM_LOW_BAT_ACT": (3, PARAM_INT32),
    "BAT_LOW_THR": (0.15, PARAM_REAL32),
    "BAT_CRIT_THR": (0.07, PARAM_REAL32),
    "BAT_EMERGEN_THR": (0.05, PARAM_REAL32),
    "MPC_XY_VEL_MAX": (12.0, PARAM_REAL32),
    "MPC_XY_CRUISE": (5.0, PARAM_REAL32),
    "MPC_Z_VEL_MAX_UP": (3.0, PARAM_REAL32),
    "MPC_Z_VEL_MAX_DN": (1.5, PARAM_REAL32),
    "MPC_ACC_HOR": (3.0, PARAM_REAL32),
    "MPC_TKO_SPEED": (1.5, PARAM_REAL32),
    "MPC_LAND_SPEED": (0.7, PARAM_REAL32),
    "RTL_RETURN_ALT": (60.0, PARAM_REAL32),
}


def param_to_wire(value: float, ptype: int) -> float:
    """PX4's bytewise encoding: an INT32's bits travel in PARAM_VALUE's float field."""
    if ptype == PARAM_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def param_from_wire(value: float, ptype: int) -> float:
    """Inverse of :func:`param_to_wire`."""
    if ptype == PARAM_INT32:
        return struct.unpack("<i", struct.pack("<f", value))[0]
    return float(value)


# Default stream rates (Hz) of PX4's mavlink modes: "onboard" is what SITL runs on
# the offboard API port (14540+i), "normal" on the ground station port (14550).
STREAM_RATES: dict[str, dict[str, float]] = {
    "onboard": {
        "HEARTBEAT": 1.0, "SYS_STATUS": 5.0, "EXTENDED_SYS_STATE": 5.0, "ATTITUDE": 100.0,
        "LOCAL_POSITION_NED": 30.0, "GLOBAL_POSITION_INT": 50.0, "HOME_POSITION": 0.5,
    },
    "normal": {
        "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 15.0,
        "LOCAL_POSITION_NED": 1.0, "GLOBAL_POSITION_INT": 5.0, "HOME_POSITION": 0.5,
    },
}
