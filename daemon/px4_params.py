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

A multirotor's geometry (PX4 ≥ 1.14's control allocation): ``CA_ROTOR_COUNT`` and, per rotor i,
``CA_ROTORi_PX/PY/PZ`` (position in the body FRD frame, m) and ``CA_ROTORi_KM`` (moment
coefficient: yaw torque = KM · thrust). The MPC allocates rotor thrusts itself, so a vehicle whose
rotors are not where the configuration says would be flown with a wrong model:
:func:`check_geometry` compares them rotor by rotor and field by field, and a disagreement beyond
the tolerance is *blocking* (the daemon refuses to fly). An autopilot without ``CA_ROTOR_COUNT``
(PX4 ≤ 1.13, geometry in its mixer files) cannot be checked: said once, not blocking.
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
    blocking: bool = False
    """The daemon must not fly (a geometry that disagrees)."""


GEOMETRY_FIELDS = ("PX", "PY", "PZ", "KM", "AX", "AY", "AZ")
"""Per rotor: position in body FRD (x, y, z), m, the moment coefficient and the thrust axis."""
AXIS_TOLERANCE = 0.02
"""Rotor axis (unit vector) component disagreement tolerated (≈ 1.1°)."""


def geometry_wanted(n_rotors: int) -> dict[str, int]:
    """The geometry parameters of an ``n_rotors`` multirotor, with their MAVLink types."""
    out = {"CA_ROTOR_COUNT": MAV_PARAM_TYPE_INT32}
    for i in range(n_rotors):
        out.update({f"CA_ROTOR{i}_{f}": MAV_PARAM_TYPE_REAL32 for f in GEOMETRY_FIELDS})
    return out


class ParamReader:
    """What has been read of the wanted parameters (the role sends the requests).

    Parameters
    ----------
    wanted : dict, optional
        Name → MAVLink type; default :data:`WANTED` (plus :func:`geometry_wanted` for a
        multirotor).
    """

    def __init__(self, wanted: dict[str, int] | None = None) -> None:
        self.wanted = dict(WANTED if wanted is None else wanted)
        self.values: dict[str, float | int] = {}

    def missing(self, names: list[str] | None = None) -> list[str]:
        """Names not read yet, of ``names`` (default: every wanted one), in their order."""
        return [n for n in (self.wanted if names is None else names) if n not in self.values]

    def reset(self) -> None:
        """Forget everything (a reboot: the values may have changed)."""
        self.values.clear()

    def on_param_value(self, name: str, value: float, param_type: int) -> bool:
        """Take one PARAM_VALUE; True when it was a wanted parameter."""
        name = name.rstrip("\x00")
        if name not in self.wanted:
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


@dataclass(frozen=True, slots=True)
class RotorGeometry:
    """One rotor as the configuration has it (PX4's ``CA_ROTORi_*`` convention).

    Attributes
    ----------
    position_frd_m : tuple of 3 floats
        Position in the body FRD frame, m.
    km : float
        Moment coefficient: yaw torque about body z = ``km`` · thrust, m (sign as PX4's).
    """

    position_frd_m: tuple[float, float, float]
    km: float
    axis_frd: tuple[float, float, float] = (0.0, 0.0, -1.0)
    """Unit thrust direction in FRD (PX4's ``CA_ROTORi_AX/AY/AZ``; default: up)."""


POSITION_TOLERANCE_M = 0.01
"""Rotor position disagreement tolerated between the autopilot and the configuration, m."""
KM_TOLERANCE = 0.002
"""Moment coefficient disagreement tolerated (PX4 defaults are 0.05, x500's 0.016), m."""


def check_geometry(
    values: dict[str, float | int],
    rotors: list[RotorGeometry],
    *,
    position_tolerance_m: float = POSITION_TOLERANCE_M,
    km_tolerance: float = KM_TOLERANCE,
) -> list[Finding]:
    """The autopilot's rotor geometry against the configuration's, rotor by rotor.

    Returns nothing when they agree or the autopilot has no ``CA_ROTOR_COUNT`` (a non-blocking
    finding says it was not checked); otherwise one blocking finding per disagreement, naming
    the rotor (PX4's index, from 0) and the field: a count that differs, a field the autopilot
    did not answer, a non-finite value, a position off by more than ``position_tolerance_m``
    or a moment coefficient (sign included) off by more than ``km_tolerance``.
    """
    count = values.get("CA_ROTOR_COUNT")
    if count is None and any(k.startswith("CA_ROTOR") for k in values):
        return [
            Finding(
                "CA_ROTOR_COUNT",
                "PX4 answered CA_ROTORi_* but not CA_ROTOR_COUNT: the geometry cannot be"
                " checked; refusing to fly",
                "CA_ROTOR_COUNT unreadable",
                blocking=True,
            )
        ]
    if count is None:
        return [
            Finding(
                "CA_ROTOR_COUNT",
                "the autopilot has no CA_ROTOR_COUNT (PX4 < 1.14, geometry in its mixer): the"
                " rotor geometry is not checked against the configuration",
                "rotor geometry not checked (no CA_ROTOR_*)",
            )
        ]
    if int(count) != len(rotors):
        return [
            Finding(
                "CA_ROTOR_COUNT",
                f"PX4 CA_ROTOR_COUNT = {int(count)} but the configuration has {len(rotors)}"
                " rotors: refusing to fly",
                f"CA_ROTOR_COUNT {int(count)} != config {len(rotors)}",
                blocking=True,
            )
        ]
    out: list[Finding] = []
    for i, rotor in enumerate(rotors):
        expected = (*rotor.position_frd_m, rotor.km, *rotor.axis_frd)
        for field_name, want in zip(GEOMETRY_FIELDS, expected, strict=True):
            name = f"CA_ROTOR{i}_{field_name}"
            got = values.get(name)
            if field_name[0] == "A" and got is None and f"CA_ROTOR{i}_PX" in values:
                got = (0.0, 0.0, -1.0)["XYZ".index(field_name[1])]  # PX4's default axis
            if field_name == "KM":
                tol = km_tolerance
            elif field_name[0] == "A":
                tol = AXIS_TOLERANCE
            else:
                tol = position_tolerance_m
            unit = " m" if field_name[0] == "P" else ""
            if got is None or not math.isfinite(float(got)):
                what = "no answer" if got is None else f"{got}"
                out.append(
                    Finding(
                        name,
                        f"PX4 {name}: {what}; the configuration's rotor {i} {field_name} ="
                        f" {want:g}{unit}: refusing to fly",
                        f"{name} unreadable",
                        blocking=True,
                    )
                )
            elif abs(float(got) - want) > tol:
                out.append(
                    Finding(
                        name,
                        f"PX4 {name} = {float(got):g}{unit} but the configuration's rotor {i}"
                        f" {field_name} = {want:g}{unit} (tolerance {tol:g}{unit}): refusing to"
                        " fly",
                        f"{name} {float(got):.3g} != {want:.3g}",
                        blocking=True,
                    )
                )
    return out
