"""The PX4 parameters the daemon reads: bytewise INT32 decoding, the checks, and the role's read
over an in-memory link with a pymavlink autopilot that answers as PX4 does."""

from __future__ import annotations

import asyncio
import math
import struct
from typing import Any

import pytest
from pymavlink.dialects.v20 import common

from daemon.config import MavlinkConfig
from daemon.mavlink_role import MavlinkRole
from daemon.memlink import MemoryLink
from daemon.px4_params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    WANTED,
    ParamReader,
    RotorGeometry,
    check,
    check_geometry,
    decode_value,
    geometry_wanted,
)


def _bytewise(i: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", i))[0])


def test_int32_is_decoded_bytewise_and_reals_as_they_are() -> None:
    for i in (0, 1, 2, 6, 255, 1_000_000, -1, -21196, 2**31 - 1):
        assert decode_value(_bytewise(i), MAV_PARAM_TYPE_INT32) == i
    assert decode_value(0.5, MAV_PARAM_TYPE_REAL32) == 0.5
    r = ParamReader()
    assert not r.on_param_value("SYS_AUTOSTART", 4001.0, MAV_PARAM_TYPE_INT32)
    assert r.on_param_value("COM_OF_LOSS_T\x00\x00", 1.0, MAV_PARAM_TYPE_REAL32)
    assert r.values == {"COM_OF_LOSS_T": 1.0} and "COM_OF_LOSS_T" not in r.missing()


def test_checks_name_the_disagreements() -> None:
    assert (
        check({"COM_OF_LOSS_T": 0.2, "MAV_SYS_ID": 1}, hold_max_s=0.3, autopilot_system_id=1) == []
    )
    (f,) = check({"COM_OF_LOSS_T": 1.0}, hold_max_s=0.3, autopilot_system_id=1)
    assert f.param == "COM_OF_LOSS_T" and "COM_OF_LOSS_T <= 0.3" in f.text
    assert len(f.short) <= 42
    (f,) = check({"COM_OF_LOSS_T": math.nan}, hold_max_s=0.3, autopilot_system_id=1)
    assert f.param == "COM_OF_LOSS_T"
    (f,) = check({"MAV_SYS_ID": 2}, hold_max_s=0.3, autopilot_system_id=1)
    assert f.param == "MAV_SYS_ID" and len(f.short) <= 42
    assert check({}, hold_max_s=0.3, autopilot_system_id=1) == []


class _Px4:
    """Answers PARAM_REQUEST_READ by name as PX4 does (unknown names: no answer)."""

    def __init__(self, params: dict[str, tuple[float | int, int]]) -> None:
        self.params = params
        self.mav = common.MAVLink(None, 1, 1)
        self.rx = common.MAVLink(None)
        self.requests: list[str] = []
        self.role: MavlinkRole | None = None

    def on_write(self, frame: bytes) -> None:
        for m in self.rx.parse_buffer(frame) or []:
            if m.get_type() != "PARAM_REQUEST_READ":
                continue
            self.requests.append(m.param_id)
            if m.param_id not in self.params:
                continue
            value, kind = self.params[m.param_id]
            wire = _bytewise(int(value)) if kind == MAV_PARAM_TYPE_INT32 else float(value)
            msg = self.mav.param_value_encode(m.param_id.encode(), wire, kind, 300, 7)
            frame_out = bytes(msg.pack(self.mav))
            self.mav.seq = (self.mav.seq + 1) % 256
            assert self.role is not None
            self.role.feed(frame_out, 100.0)


def _role(px4: _Px4, got: list[Any], extra: dict[str, int] | None = None) -> MavlinkRole:
    link = MemoryLink(on_write=px4.on_write)
    role = MavlinkRole(
        extra_params=extra,
        config=MavlinkConfig(command_timeout_s=0.01, command_retries=2),
        link=link,
        link_timeout_s=3.0,
        healthy=lambda now_s: True,
        record=lambda frame, t: None,
        on_state=lambda t: None,
        on_position_target=lambda *a: None,
        clock=lambda: 100.0,
        on_params=lambda values, missing: got.append((values, missing)),
    )
    px4.role = role
    return role


def _run(role: MavlinkRole, px4: _Px4, got: list[Any]) -> None:
    async def main() -> None:
        task = asyncio.create_task(role.params_loop())
        hb = px4.mav.heartbeat_encode(2, 12, 1, 0, 4)
        frame = bytes(hb.pack(px4.mav))
        px4.mav.seq += 1
        role.feed(frame, 100.0)  # link up: the parameters are asked for
        async with asyncio.timeout(5.0):
            while not got:
                await asyncio.sleep(0.001)
        task.cancel()

    asyncio.run(main())


def test_the_role_reads_the_wanted_parameters_on_link_up() -> None:
    px4 = _Px4(
        {
            "COM_OF_LOSS_T": (1.0, MAV_PARAM_TYPE_REAL32),
            "COM_OBL_ACT": (0, MAV_PARAM_TYPE_INT32),
            "COM_OBL_RC_ACT": (4, MAV_PARAM_TYPE_INT32),
            "MAV_SYS_ID": (1, MAV_PARAM_TYPE_INT32),
        }
    )
    got: list[Any] = []
    _run(_role(px4, got), px4, got)
    ((values, missing),) = got
    assert values == {"COM_OF_LOSS_T": 1.0, "COM_OBL_ACT": 0, "COM_OBL_RC_ACT": 4, "MAV_SYS_ID": 1}
    assert missing == [] and sorted(px4.requests) == sorted(WANTED)


def test_unanswered_names_are_retried_then_reported_missing() -> None:
    px4 = _Px4({"COM_OF_LOSS_T": (0.2, MAV_PARAM_TYPE_REAL32)})
    got: list[Any] = []
    _run(_role(px4, got), px4, got)
    ((values, missing),) = got
    assert values == {"COM_OF_LOSS_T": pytest.approx(0.2)}
    assert missing == ["COM_OBL_ACT", "COM_OBL_RC_ACT", "MAV_SYS_ID"]
    assert px4.requests.count("COM_OF_LOSS_T") == 1  # answered: not asked again
    assert px4.requests.count("MAV_SYS_ID") == 3  # once and two retries


# --- a multirotor's geometry (PX4 >= 1.14 CA_ROTOR_*) ---------------------------------------

# A quad X geometry (positions FRD, m; KM: yaw torque per N of thrust, sign as PX4 gives it).
X500 = [
    RotorGeometry((0.13, 0.22, 0.0), 0.016),
    RotorGeometry((-0.13, -0.20, 0.0), 0.016),
    RotorGeometry((0.13, -0.22, 0.0), -0.016),
    RotorGeometry((-0.13, 0.20, 0.0), -0.016),
]


def _px4_geometry(rotors: list[RotorGeometry], *, axes: bool = True) -> dict[str, float | int]:
    values: dict[str, float | int] = {"CA_ROTOR_COUNT": len(rotors)}
    for i, r in enumerate(rotors):
        fields = (*r.position_frd_m, r.km, *r.axis_frd)
        for name, v in zip(("PX", "PY", "PZ", "KM", "AX", "AY", "AZ"), fields, strict=True):
            if axes or name[0] != "A":
                values[f"CA_ROTOR{i}_{name}"] = v
    return values


def test_a_matching_geometry_passes_and_one_off_names_the_rotor_and_field() -> None:
    assert check_geometry(_px4_geometry(X500), X500) == []
    values = _px4_geometry(X500)
    values["CA_ROTOR2_PY"] = -0.25  # 3 cm off
    values["CA_ROTOR3_KM"] = 0.016  # the spin reversed
    findings = check_geometry(values, X500)
    assert [(f.param, f.blocking) for f in findings] == [
        ("CA_ROTOR2_PY", True),
        ("CA_ROTOR3_KM", True),
    ]
    assert "rotor 2 PY = -0.22 m" in findings[0].text and "-0.25" in findings[0].text
    assert all(len(f.short) <= 42 for f in findings)
    values["CA_ROTOR2_PY"] = -0.215  # within 1 cm
    values["CA_ROTOR3_KM"] = -0.0165
    assert check_geometry(values, X500) == []


def test_a_count_unanswered_or_non_finite_field_blocks_and_no_ca_rotor_is_only_said() -> None:
    (f,) = check_geometry({**_px4_geometry(X500), "CA_ROTOR_COUNT": 6}, X500)
    assert f.blocking and "CA_ROTOR_COUNT = 6" in f.text and "4 rotors" in f.text
    values = _px4_geometry(X500)
    del values["CA_ROTOR1_PZ"]
    values["CA_ROTOR0_PX"] = math.nan
    assert [(f.param, f.blocking) for f in check_geometry(values, X500)] == [
        ("CA_ROTOR0_PX", True),
        ("CA_ROTOR1_PZ", True),
    ]
    (f,) = check_geometry({"COM_OF_LOSS_T": 0.2}, X500)  # PX4 <= 1.13: no CA_ROTOR_COUNT
    assert f.param == "CA_ROTOR_COUNT" and not f.blocking and "not checked" in f.text


def test_the_role_reads_the_geometry_with_the_other_parameters() -> None:
    wanted = geometry_wanted(4)
    assert len(wanted) == 1 + 4 * 7 and wanted["CA_ROTOR_COUNT"] == MAV_PARAM_TYPE_INT32
    params = {name: (v, wanted[name]) for name, v in _px4_geometry(X500).items()} | {
        "COM_OF_LOSS_T": (0.2, MAV_PARAM_TYPE_REAL32)
    }
    px4 = _Px4(params)
    got: list[Any] = []
    _run(_role(px4, got, wanted), px4, got)
    ((values, missing),) = got
    assert values["CA_ROTOR_COUNT"] == 4 and values["CA_ROTOR3_KM"] == pytest.approx(-0.016)
    assert check_geometry(values, X500) == []
    assert missing == ["COM_OBL_ACT", "COM_OBL_RC_ACT", "MAV_SYS_ID"]


def test_a_model_with_rotors_gives_the_geometry_to_check_and_others_none() -> None:
    from types import SimpleNamespace

    import numpy as np

    from daemon.app import rotor_geometry

    model = SimpleNamespace(
        rotor_positions_frd_m=np.array([r.position_frd_m for r in X500]),
        moment_ratios_m=np.array([r.km for r in X500]),
    )
    assert rotor_geometry(model) == X500
    assert rotor_geometry(SimpleNamespace(n_inputs=9)) is None  # the Flying Platform: no rotors
    assert rotor_geometry(None) is None


def test_a_tilted_axis_is_checked_and_a_missing_axis_is_px4s_default() -> None:
    values = _px4_geometry(X500, axes=False)  # no CA_ROTORi_AX/AY/AZ: PX4's default (0, 0, -1)
    assert check_geometry(values, X500) == []
    values["CA_ROTOR1_AX"], values["CA_ROTOR1_AZ"] = 0.1, -0.995  # rotor 1 tilted 5.7 deg
    (f,) = check_geometry(values, X500)
    assert f.param == "CA_ROTOR1_AX" and f.blocking


def test_rotor_fields_without_the_count_block() -> None:
    """A lost CA_ROTOR_COUNT answer from a PX4 that has CA_ROTOR_* is not a PX4 <= 1.13."""
    values = _px4_geometry(X500)
    del values["CA_ROTOR_COUNT"]
    (f,) = check_geometry(values, X500)
    assert f.blocking and f.param == "CA_ROTOR_COUNT" and "refusing to fly" in f.text
