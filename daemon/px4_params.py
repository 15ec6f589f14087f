"""The PX4 parameters the daemon's safety depends on, and what it makes of their values.

Sans-I/O: :class:`ParamReader` keeps which parameters are wanted and decodes PARAM_VALUE answers
(PX4 sends an INT32 parameter's bytes in the float field: the "bytewise" encoding, advertised by
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), and :func:`check` compares them with the
daemon's own timings. The MAVLink role asks for them (PARAM_REQUEST_READ by name) when the link
comes up and after an autopilot reboot; the daemon logs and announces what :func:`check` says.

Why these: when the daemon stops sending (FAILSAFE, a crash, a cut cable), PX4 keeps applying
the last actuator setpoint until ``COM_OF_LOSS_T`` has passed and only then runs its offboard-loss
action. The daemon's own limit for flying open loop is ``[supervisor] hold_max_s`` (0.3 s: an
open-loop prediction of the unstable vehicle, docs/daemon.md); a last setpoint held *unchanged*
is worse than that prediction, so PX4's timeout should not be longer. ``COM_OBL_ACT`` (no RC) and
``COM_OBL_RC_ACT`` (with RC) say what PX4 then does; ``MAV_SYS_ID`` should be the system the
daemon listens to.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

#: Parameter → its MAVLink type as PX4 declares it.
WANTED: dict[str, int] = {
    "COM_OF_LOSS_T": MAV_PARAM_TYPE_REAL32,
    "COM_OBL_ACT": MAV_PARAM_TYPE_INT32,
    "COM_OBL_RC_ACT": MAV_PARAM_TYPE_INT32,
    "MAV_SYS_ID": MAV_PARAM_TYPE_INT32,
}


def decode_value(value: float, param_type: int) -> float | int:
    """A PARAM_VALUE's value as PX4 means it: INT32 (and smaller ints) bytewise, reals as is."""
    if param_type == MAV_PARAM_TYPE_REAL32:
        return float(value)
    raw = struct.pack("<f", value)
    if param_type == MAV_PARAM_TYPE_INT32:
        return int(struct.unpack("<i", raw)[0])
    return int(struct.unpack("<I", raw)[0])  # UINT32 and the 8/16-bit types, bytewise


@dataclass(frozen=True, slots=True)
class Finding:
    """One disagreement between the autopilot's parameters and the daemon's configuration."""

    param: str
    text: str
    """One line for the log."""
    short: str
    """At most 42 characters, for a STATUSTEXT after ``ihmpcd: ``."""


class ParamReader:
    """What has been read of :data:`WANTED` (the role sends the requests)."""

    def __init__(self) -> None:
        self.values: dict[str, float | int] = {}

    def missing(self) -> list[str]:
        """Names not read yet, in :data:`WANTED`'s order."""
        return [n for n in WANTED if n not in self.values]

    def reset(self) -> None:
        """Forget everything (a reboot: the values may have changed)."""
        self.values.clear()

    def on_param_value(self, name: str, value: float, param_type: int) -> bool:
        """Take one PARAM_VALUE; True when it was a wanted parameter."""
        name = name.rstrip("\x00")
        if name not in WANTED:
            return False
        self.values[name] = decode_value(value, param_type)
        return True


def check(
    values: dict[str, float | int], *, hold_max_s: float, autopilot_system_id: int
) -> list[Finding]:
    """The disagreements between the autopilot's parameters and the daemon's settings.

    Parameters
    ----------
    values : dict
        Decoded parameters (:attr:`ParamReader.values`); absent ones are not judged.
    hold_max_s : float
        ``[supervisor] hold_max_s``, s.
    autopilot_system_id : int
        ``[mavlink] autopilot_system_id``.
    """
    out: list[Finding] = []
    loss = values.get("COM_OF_LOSS_T")
    if loss is not None:
        loss = float(loss)
        if not math.isfinite(loss) or loss > hold_max_s:
            out.append(
                Finding(
                    "COM_OF_LOSS_T",
                    f"PX4 COM_OF_LOSS_T = {loss:g} s: once ihmpcd stops sending, PX4 applies the"
                    f" last actuator setpoint for that long before its offboard-loss action,"
                    f" longer than ihmpcd's own open-loop limit hold_max_s = {hold_max_s:g} s;"
                    f" set COM_OF_LOSS_T <= {hold_max_s:g}",
                    f"COM_OF_LOSS_T {loss:g}s > hold_max {hold_max_s:g}s",
                )
            )
    sysid = values.get("MAV_SYS_ID")
    if sysid is not None and int(sysid) != autopilot_system_id:
        out.append(
            Finding(
                "MAV_SYS_ID",
                f"PX4 MAV_SYS_ID = {int(sysid)} but [mavlink] autopilot_system_id ="
                f" {autopilot_system_id}",
                f"MAV_SYS_ID {int(sysid)} != config {autopilot_system_id}",
            )
        )
    return out
