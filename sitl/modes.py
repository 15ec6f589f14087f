"""PX4 flight modes the SITL knows, and how they pack into HEARTBEAT.custom_mode.

PX4 packs the main mode in bits 16–23 of ``custom_mode`` and the sub mode (AUTO only) in bits
24–31; the numbers are those of PX4's ``px4_custom_mode.h`` (main: MANUAL 1, ALTCTL 2, POSCTL 3,
AUTO 4, ACRO 5, OFFBOARD 6, STABILIZED 7; AUTO sub: READY 1, TAKEOFF 2, LOITER 3, MISSION 4,
RTL 5, LAND 6). HEARTBEAT.base_mode follows PX4's ``get_mavlink_mode_state``: CUSTOM_MODE_ENABLED
always; AUTO | GUIDED | STABILIZE in AUTO and OFFBOARD; MANUAL_INPUT | GUIDED | STABILIZE in
POSCTL; SAFETY_ARMED when armed.
"""

from __future__ import annotations

import enum

from pymavlink.dialects.v20 import common as mavlink2

PX4_MAIN_MODE_MANUAL = 1
PX4_MAIN_MODE_ALTCTL = 2
PX4_MAIN_MODE_POSCTL = 3
PX4_MAIN_MODE_AUTO = 4
PX4_MAIN_MODE_ACRO = 5
PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_STABILIZED = 7
PX4_SUB_MODE_AUTO_READY = 1
PX4_SUB_MODE_AUTO_TAKEOFF = 2
PX4_SUB_MODE_AUTO_LOITER = 3
PX4_SUB_MODE_AUTO_MISSION = 4
PX4_SUB_MODE_AUTO_RTL = 5
PX4_SUB_MODE_AUTO_LAND = 6


class FlightMode(enum.Enum):
    """Modes of the emulated PX4 as (main mode, sub mode): the ones it can fly."""

    AUTO_LOITER = (PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_LOITER)
    AUTO_LAND = (PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_LAND)
    AUTO_TAKEOFF = (PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_TAKEOFF)
    AUTO_RTL = (PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_RTL)
    POSCTL = (PX4_MAIN_MODE_POSCTL, 0)
    OFFBOARD = (PX4_MAIN_MODE_OFFBOARD, 0)

    @property
    def main_mode(self) -> int:
        """PX4 main mode number."""
        return self.value[0]

    @property
    def sub_mode(self) -> int:
        """PX4 sub mode number (0 outside AUTO)."""
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode: main mode in bits 16–23, sub mode in bits 24–31."""
        return (self.main_mode << 16) | (self.sub_mode << 24)

    @classmethod
    def from_main_sub(cls, main_mode: int, sub_mode: int) -> FlightMode | None:
        """The mode for a DO_SET_MODE request, or None if the SITL does not fly it.

        The sub mode only counts in AUTO (PX4 ignores it elsewhere); AUTO with sub mode 0 is
        AUTO_MISSION in PX4, which the SITL does not fly either.
        """
        for mode in cls:
            if mode.main_mode == main_mode and (
                main_mode != PX4_MAIN_MODE_AUTO or mode.sub_mode == sub_mode
            ):
                return mode
        return None


def is_auto_mission(main_mode: int, sub_mode: int) -> bool:
    """True for AUTO_MISSION (AUTO with sub mode MISSION, or 0 as PX4 reads it)."""
    return main_mode == PX4_MAIN_MODE_AUTO and sub_mode in (0, PX4_SUB_MODE_AUTO_MISSION)


def heartbeat_base_mode(mode: FlightMode, armed: bool) -> int:
    """HEARTBEAT.base_mode as PX4 sets it for ``mode``."""
    flags = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
    flags |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
    if mode is FlightMode.POSCTL:
        flags |= mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    else:
        flags |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
    if armed:
        flags |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    return int(flags)
