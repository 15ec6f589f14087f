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
    check,
    decode_value,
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


def _role(px4: _Px4, got: list[Any]) -> MavlinkRole:
    link = MemoryLink(on_write=px4.on_write)
    role = MavlinkRole(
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
