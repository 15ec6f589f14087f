"""Bit-level DroneCAN (UAVCAN v0) serialisation of the messages ihmpcd uses; no I/O.

DSDL v0 packs fields back to back with no padding, in declaration order. A field of ``n`` bits
is written as its little-endian bytes, each byte's bits most-significant first, the last
(partial) chunk holding the remaining ``n mod 8`` high bits. A dynamic array that is the last
field of a message has no length prefix ("tail array optimisation"): its length follows from
the payload size. ``float16`` is IEEE 754 binary16.

=========================  =====  =======================================================
message                    id     layout (bits)
=========================  =====  =======================================================
esc.RawCommand             1030   ``int14[<=20] cmd`` (tail array)
actuator.ArrayCommand      1010   ``Command[<=15]``: ``uint8 actuator_id, uint8 command_type,
                                  float16 command_value`` (tail array, 32 bits each)
protocol.NodeStatus        341    ``uint32 uptime_sec, uint2 health, uint3 mode,
                                  uint3 sub_mode, uint16 vendor_specific_status_code``
esc.Status                 1034   ``uint32 error_count, float16 voltage, float16 current,
                                  float16 temperature, int18 rpm, uint7 power_rating_pct,
                                  uint5 esc_index``
actuator.Status            1011   ``uint8 actuator_id, float16 position, float16 force,
                                  float16 speed, void1, uint7 power_rating_pct``
=========================  =====  =======================================================

Every message is a frozen dataclass with ``encode() -> bytes`` and ``decode(bytes)``; the
encoders saturate integers to their range (DSDL's ``saturated`` cast mode) and refuse
non-finite floats, so nothing undefined can be put on the bus.

Length: one dataclass per DSDL message with its bit layout; splitting them would scatter one
specification.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass
from typing import ClassVar, Protocol

logger = logging.getLogger(__name__)

__all__ = [
    "RAW_COMMAND_MAX",
    "ActuatorCommand",
    "ActuatorStatus",
    "ArrayCommand",
    "DsdlError",
    "EscStatus",
    "Message",
    "NodeStatus",
    "RawCommand",
    "float16_bits",
    "float16_value",
]

RAW_COMMAND_MAX = 8191
"""Largest esc.RawCommand value (int14): full throttle."""
FLOAT16_MAX = 65504.0


class DsdlError(ValueError):
    """A payload cannot be encoded (non-finite float, too many elements) or decoded (too short)."""


class Message(Protocol):
    """What every message class here provides."""

    DATA_TYPE_ID: ClassVar[int]
    SIGNATURE: ClassVar[int]

    def encode(self) -> bytes: ...


# ----------------------------------------------------------------------- bits
class _Writer:
    __slots__ = ("acc", "n")

    def __init__(self) -> None:
        self.acc = 0
        self.n = 0

    def _raw(self, value: int, bits: int) -> None:
        self.acc = (self.acc << bits) | (value & ((1 << bits) - 1))
        self.n += bits

    def uint(self, value: int, bits: int) -> None:
        v = value & ((1 << bits) - 1)
        while bits >= 8:
            self._raw(v & 0xFF, 8)
            v >>= 8
            bits -= 8
        if bits:
            self._raw(v, bits)

    def int(self, value: int, bits: int) -> None:
        self.uint(value & ((1 << bits) - 1), bits)

    def f16(self, value: float) -> None:
        self.uint(float16_bits(value), 16)

    def tobytes(self) -> bytes:
        pad = -self.n % 8
        return (self.acc << pad).to_bytes((self.n + pad) // 8, "big") if self.n else b""


class _Reader:
    __slots__ = ("bits", "pos", "value")

    def __init__(self, data: bytes) -> None:
        self.value = int.from_bytes(data, "big")
        self.bits = 8 * len(data)
        self.pos = 0

    @property
    def remaining(self) -> int:
        return self.bits - self.pos

    def _raw(self, bits: int) -> int:
        if self.pos + bits > self.bits:
            raise DsdlError(f"payload too short: need {self.pos + bits} bits, have {self.bits}")
        shift = self.bits - self.pos - bits
        self.pos += bits
        return (self.value >> shift) & ((1 << bits) - 1)

    def uint(self, bits: int) -> int:
        out = 0
        shift = 0
        while bits >= 8:
            out |= self._raw(8) << shift
            shift += 8
            bits -= 8
        if bits:
            out |= self._raw(bits) << shift
        return out

    def int(self, bits: int) -> int:
        v = self.uint(bits)
        return v - (1 << bits) if v & (1 << (bits - 1)) else v

    def f16(self) -> float:
        return float16_value(self.uint(16))


def _saturate(value: int, bits: int, signed: bool) -> int:
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    return min(max(int(value), lo), hi)


def float16_bits(value: float) -> int:
    """IEEE binary16 bits of ``value`` (round to nearest even; saturated to ±65504).

    Raises
    ------
    DsdlError
        For NaN or ±inf: a non-finite value never goes on the bus.
    """
    if not math.isfinite(value):
        raise DsdlError(f"non-finite float16 value {value!r}")
    v = min(max(float(value), -FLOAT16_MAX), FLOAT16_MAX)
    return int(struct.unpack("<H", struct.pack("<e", v))[0])


def float16_value(bits: int) -> float:
    """The float of IEEE binary16 ``bits``."""
    return float(struct.unpack("<e", struct.pack("<H", bits & 0xFFFF))[0])


# ----------------------------------------------------------------------- messages
@dataclass(frozen=True, slots=True)
class RawCommand:
    """uavcan.equipment.esc.RawCommand (1030): one command per ESC index.

    Attributes
    ----------
    cmd : tuple of int
        Per ESC index, −8192 … 8191; 0 stops the motor, 8191 is full throttle, negative is
        reverse. Saturated on encode. At most 20.
    """

    DATA_TYPE_ID: ClassVar[int] = 1030
    SIGNATURE: ClassVar[int] = 0x217F5C87D7EC951D
    cmd: tuple[int, ...]

    def encode(self) -> bytes:
        """Payload bytes (tail array: no length prefix)."""
        if len(self.cmd) > 20:
            raise DsdlError(f"RawCommand holds at most 20 commands, got {len(self.cmd)}")
        w = _Writer()
        for c in self.cmd:
            w.int(_saturate(c, 14, True), 14)
        return w.tobytes()

    @classmethod
    def decode(cls, payload: bytes) -> RawCommand:
        """From payload bytes."""
        r = _Reader(payload)
        n = min(r.remaining // 14, 20)
        return cls(tuple(r.int(14) for _ in range(n)))


@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """uavcan.equipment.actuator.Command: one actuator's set-point.

    Attributes
    ----------
    actuator_id : int
        0 … 255.
    command_type : int
        0 unitless (−1 … 1), 1 position (rad or m), 2 force (N or N·m), 3 speed (rad/s or m/s),
        4 PWM (µs).
    command_value : float
        In the unit of ``command_type`` (carried as float16).
    """

    UNITLESS: ClassVar[int] = 0
    POSITION: ClassVar[int] = 1
    actuator_id: int
    command_type: int
    command_value: float


@dataclass(frozen=True, slots=True)
class ArrayCommand:
    """uavcan.equipment.actuator.ArrayCommand (1010).

    Attributes
    ----------
    commands : tuple of ActuatorCommand
        At most 15.
    """

    DATA_TYPE_ID: ClassVar[int] = 1010
    SIGNATURE: ClassVar[int] = 0xD8A7486238EC3AF3
    commands: tuple[ActuatorCommand, ...]

    def encode(self) -> bytes:
        """Payload bytes (tail array of 4-byte elements)."""
        if len(self.commands) > 15:
            raise DsdlError(f"ArrayCommand holds at most 15 commands, got {len(self.commands)}")
        w = _Writer()
        for c in self.commands:
            w.uint(_saturate(c.actuator_id, 8, False), 8)
            w.uint(_saturate(c.command_type, 8, False), 8)
            w.f16(c.command_value)
        return w.tobytes()

    @classmethod
    def decode(cls, payload: bytes) -> ArrayCommand:
        """From payload bytes."""
        r = _Reader(payload)
        out = []
        for _ in range(min(r.remaining // 32, 15)):
            out.append(ActuatorCommand(r.uint(8), r.uint(8), r.f16()))
        return cls(tuple(out))


@dataclass(frozen=True, slots=True)
class NodeStatus:
    """uavcan.protocol.NodeStatus (341), the 1 Hz heartbeat of every node.

    Attributes
    ----------
    uptime_sec : int
        Seconds since the node started.
    health : int
        0 OK, 1 WARNING, 2 ERROR, 3 CRITICAL.
    mode : int
        0 OPERATIONAL, 1 INITIALIZATION, 2 MAINTENANCE, 3 SOFTWARE_UPDATE, 7 OFFLINE.
    sub_mode : int
        0 … 7, node-specific (ihmpcd: its supervisor mode).
    vendor_specific_status_code : int
        0 … 65535 (ihmpcd: bit mask of silent ESC indices, bits 0–7, and actuators, 8–15).
    """

    DATA_TYPE_ID: ClassVar[int] = 341
    SIGNATURE: ClassVar[int] = 0x0F0868D0C1A7C6F1
    HEALTH_OK: ClassVar[int] = 0
    HEALTH_WARNING: ClassVar[int] = 1
    HEALTH_ERROR: ClassVar[int] = 2
    HEALTH_CRITICAL: ClassVar[int] = 3
    MODE_OPERATIONAL: ClassVar[int] = 0
    MODE_INITIALIZATION: ClassVar[int] = 1
    uptime_sec: int
    health: int
    mode: int
    sub_mode: int = 0
    vendor_specific_status_code: int = 0

    def encode(self) -> bytes:
        """Payload bytes (7: a single frame)."""
        w = _Writer()
        w.uint(_saturate(self.uptime_sec, 32, False), 32)
        w.uint(_saturate(self.health, 2, False), 2)
        w.uint(_saturate(self.mode, 3, False), 3)
        w.uint(_saturate(self.sub_mode, 3, False), 3)
        w.uint(_saturate(self.vendor_specific_status_code, 16, False), 16)
        return w.tobytes()

    @classmethod
    def decode(cls, payload: bytes) -> NodeStatus:
        """From payload bytes."""
        r = _Reader(payload)
        return cls(r.uint(32), r.uint(2), r.uint(3), r.uint(3), r.uint(16))


@dataclass(frozen=True, slots=True)
class EscStatus:
    """uavcan.equipment.esc.Status (1034).

    Attributes
    ----------
    error_count : int
        Resets with the ESC.
    voltage : float
        Supply voltage, V.
    current : float
        Current, A.
    temperature : float
        K.
    rpm : int
        Rotor speed, rpm (int18).
    power_rating_pct : int
        0 … 127 (127: unknown).
    esc_index : int
        Which RawCommand element this ESC follows, 0 … 31.
    """

    DATA_TYPE_ID: ClassVar[int] = 1034
    SIGNATURE: ClassVar[int] = 0xA9AF28AEA2FBB254
    error_count: int
    voltage: float
    current: float
    temperature: float
    rpm: int
    power_rating_pct: int
    esc_index: int

    def encode(self) -> bytes:
        """Payload bytes (14: a multi-frame transfer)."""
        w = _Writer()
        w.uint(_saturate(self.error_count, 32, False), 32)
        w.f16(self.voltage)
        w.f16(self.current)
        w.f16(self.temperature)
        w.int(_saturate(self.rpm, 18, True), 18)
        w.uint(_saturate(self.power_rating_pct, 7, False), 7)
        w.uint(_saturate(self.esc_index, 5, False), 5)
        return w.tobytes()

    @classmethod
    def decode(cls, payload: bytes) -> EscStatus:
        """From payload bytes."""
        r = _Reader(payload)
        return cls(r.uint(32), r.f16(), r.f16(), r.f16(), r.int(18), r.uint(7), r.uint(5))


@dataclass(frozen=True, slots=True)
class ActuatorStatus:
    """uavcan.equipment.actuator.Status (1011).

    Attributes
    ----------
    actuator_id : int
        0 … 255.
    position : float
        rad (or m).
    force : float
        N·m (or N).
    speed : float
        rad/s (or m/s).
    power_rating_pct : int
        0 … 127 (127: unknown).
    """

    DATA_TYPE_ID: ClassVar[int] = 1011
    SIGNATURE: ClassVar[int] = 0x5E9BBA44FAF1EA04
    actuator_id: int
    position: float
    force: float
    speed: float
    power_rating_pct: int

    def encode(self) -> bytes:
        """Payload bytes (8: a multi-frame transfer)."""
        w = _Writer()
        w.uint(_saturate(self.actuator_id, 8, False), 8)
        w.f16(self.position)
        w.f16(self.force)
        w.f16(self.speed)
        w.uint(0, 1)
        w.uint(_saturate(self.power_rating_pct, 7, False), 7)
        return w.tobytes()

    @classmethod
    def decode(cls, payload: bytes) -> ActuatorStatus:
        """From payload bytes."""
        r = _Reader(payload)
        aid, pos, force, speed = r.uint(8), r.f16(), r.f16(), r.f16()
        r.uint(1)
        return cls(aid, pos, force, speed, r.uint(7))


MESSAGE_TYPES: dict[int, type[RawCommand | ArrayCommand | NodeStatus | EscStatus | ActuatorStatus]]
MESSAGE_TYPES = {
    cls.DATA_TYPE_ID: cls
    for cls in (RawCommand, ArrayCommand, NodeStatus, EscStatus, ActuatorStatus)
}
"""Data type id → message class."""
SIGNATURES: dict[int, int] = {dtid: cls.SIGNATURE for dtid, cls in MESSAGE_TYPES.items()}
"""Data type id → data type signature (seeds the multi-frame CRC)."""
