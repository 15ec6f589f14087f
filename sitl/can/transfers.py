"""DroneCAN transfers for the emulated nodes, on the ``dronecan`` package; no bus, no I/O.

The SITL is the other end of the daemon's CAN link, so it must not share the daemon's codec
(``daemon.can``): a misreading of the protocol shared by both ends would never show. Message
classes, their DSDL serialisation, the frame layout and the multi-frame CRC are pydronecan's
(``dronecan.uavcan.*``, :class:`dronecan.transport.Transfer`); only the reassembly buffer and
the per-type transfer ids are here. The wire format, for reference::

    29-bit id   28..24 priority   23..8 data type id   7 = 0 (message)   6..0 source node
    tail byte   7 start   6 end   5 toggle   4..0 transfer id (mod 32 per type and source)

pydronecan's ``Node`` is not used (its python-can driver has bugs with python-can's buses,
pydronecan #77, #79), nor its ``TransferManager``: it stamps frames with ``time.monotonic()``
(the SITL runs on sim time, lockstep included), keys partial transfers by transfer id, so a
frame that breaks a sequence leaves a partial transfer that never completes, and it counts
nothing. :class:`MessageDecoder` keeps one partial transfer per (data type, source) on sim time,
counts what it drops, and hands every complete frame sequence to ``Transfer.from_frames``, which
checks the tail bytes and the CRC again and deserialises the payload.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import dronecan
from dronecan.transport import Frame, Transfer, TransferError

logger = logging.getLogger(__name__)

__all__ = [
    "ACTUATOR_STATUS",
    "ARRAY_COMMAND",
    "COMMAND_TYPE_POSITION",
    "COMMAND_TYPE_UNITLESS",
    "ESC_STATUS",
    "HEALTH_OK",
    "HEALTH_WARNING",
    "MODE_OPERATIONAL",
    "NODE_STATUS",
    "RAW_COMMAND",
    "RAW_COMMAND_MAX",
    "DecoderCounters",
    "MessageDecoder",
    "MessageEncoder",
    "PayloadError",
    "Received",
    "finite",
]

Message = Any
"""A pydronecan message object (``dronecan.transport.CompoundValue``; the package has no types)."""

_uavcan = dronecan.uavcan
RAW_COMMAND = _uavcan.equipment.esc.RawCommand
"""uavcan.equipment.esc.RawCommand (1030): ``saturated int14[<=20] cmd``, received."""
ARRAY_COMMAND = _uavcan.equipment.actuator.ArrayCommand
"""uavcan.equipment.actuator.ArrayCommand (1010): ``Command[<=15] commands``, received."""
NODE_STATUS = _uavcan.protocol.NodeStatus
"""uavcan.protocol.NodeStatus (341), sent by every node at 1 Hz."""
ESC_STATUS = _uavcan.equipment.esc.Status
"""uavcan.equipment.esc.Status (1034), sent."""
ACTUATOR_STATUS = _uavcan.equipment.actuator.Status
"""uavcan.equipment.actuator.Status (1011), sent."""
_COMMAND = _uavcan.equipment.actuator.Command


def _constant(dsdl_type: Any, name: str) -> int:
    """A constant of a DSDL type, as the definition states it."""
    return int(next(c.value for c in dsdl_type.constants if c.name == name))


COMMAND_TYPE_UNITLESS = _constant(_COMMAND, "COMMAND_TYPE_UNITLESS")
COMMAND_TYPE_POSITION = _constant(_COMMAND, "COMMAND_TYPE_POSITION")
HEALTH_OK = _constant(NODE_STATUS, "HEALTH_OK")
HEALTH_WARNING = _constant(NODE_STATUS, "HEALTH_WARNING")
MODE_OPERATIONAL = _constant(NODE_STATUS, "MODE_OPERATIONAL")
BUS_TYPES = (RAW_COMMAND, ARRAY_COMMAND, NODE_STATUS, ESC_STATUS, ACTUATOR_STATUS)
"""The message types on the actuator bus; frames of any other type are foreign."""

RAW_COMMAND_MAX = 8191
"""Largest esc.RawCommand value (int14): full throttle."""
MAX_PRIORITY = 31
MAX_NODE_ID = 127


class PayloadError(ValueError):
    """A transfer arrived whole (CRC right) but its payload is not a valid message of its type."""


def finite(name: str, value: float) -> float:
    """``value`` as a float, refusing NaN and ±inf: pydronecan would put a float16 NaN on the bus.

    Raises
    ------
    ValueError
        For a non-finite value.
    """
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"non-finite {name} {value!r}: not sent")
    return v


@dataclass(frozen=True, slots=True)
class Received:
    """One message transfer, reassembled and deserialised.

    Attributes
    ----------
    data_type_id : int
        Message data type id.
    source_node_id : int
        1 … 127.
    transfer_id : int
        0 … 31.
    priority : int
        0 … 31.
    message : pydronecan message
        Fields as attributes (``message.cmd``, ``message.commands``).
    t_s : float
        Receive time of the first frame, s (the caller's clock).
    frames : int
        How many CAN frames carried it.
    """

    data_type_id: int
    source_node_id: int
    transfer_id: int
    priority: int
    message: Message
    t_s: float
    frames: int


@dataclass
class DecoderCounters:
    """What the decoder saw; every frame lands in one of the drop buckets or completes or
    continues a transfer.

    Attributes
    ----------
    frames : int
        Frames fed.
    transfers : int
        Transfers completed (including those whose payload then failed to deserialise).
    foreign : int
        Frames ignored as not ours to decode: 11-bit ids, service or anonymous frames, data types
        not on this bus.
    malformed : int
        Frames ignored as broken: no data, more than 8 bytes, a frame that continues no transfer,
        wrong toggle or transfer id, payload too long, a partial transfer gone stale.
    crc_errors : int
        Multi-frame transfers dropped for a CRC mismatch.
    timeouts : int
        Partial transfers dropped because their next frame came too late (also in ``malformed``).
    """

    frames: int = 0
    transfers: int = 0
    foreign: int = 0
    malformed: int = 0
    crc_errors: int = 0
    timeouts: int = 0


@dataclass
class _Partial:
    transfer_id: int
    toggle: int
    t_last_s: float
    body_bytes: int
    frames: list[Frame] = field(default_factory=list)


class MessageDecoder:
    """Frames → deserialised message transfers of the bus's types.

    Parameters
    ----------
    transfer_timeout_s : float
        A partial transfer whose next frame comes later than this is dropped, s.
    max_payload_bytes : int
        Longest accepted payload, bytes.
    """

    def __init__(self, *, transfer_timeout_s: float = 1.0, max_payload_bytes: int = 256) -> None:
        self._types = {int(t.default_dtid) for t in BUS_TYPES}
        self._timeout_s = transfer_timeout_s
        self._max_body = max_payload_bytes + 2  # + the transfer CRC
        self._partial: dict[tuple[int, int], _Partial] = {}
        self.counters = DecoderCounters()

    def feed(
        self, can_id: int, data: bytes, t_s: float, *, extended: bool = True
    ) -> Received | None:
        """One received frame; the transfer it completes, if any.

        Parameters
        ----------
        can_id : int
            Frame identifier.
        data : bytes
            Data bytes.
        t_s : float
            Receive time, s.
        extended : bool
            Whether the id is 29-bit (DroneCAN uses only extended ids).

        Raises
        ------
        PayloadError
            The frame completed a transfer whose payload pydronecan cannot deserialise (too
            short for its type); counted in ``transfers``, nothing else.
        """
        c = self.counters
        c.frames += 1
        if not extended or can_id >> 29 or can_id & 0x80 or not can_id & 0x7F:
            c.foreign += 1  # 11-bit, service frame, or anonymous (source 0)
            return None
        source = can_id & 0x7F
        dtid = (can_id >> 8) & 0xFFFF
        if dtid not in self._types:
            c.foreign += 1
            return None
        if not 1 <= len(data) <= 8:
            c.malformed += 1
            return None
        tail = data[-1]
        start, end, toggle, tid = tail & 0x80, tail & 0x40, (tail >> 5) & 1, tail & 0x1F
        key = (dtid, source)
        frame = Frame(can_id, data, ts_monotonic=t_s)
        if start:
            if toggle:
                c.malformed += 1
                return None
            if end:
                self._partial.pop(key, None)
                return self._complete([frame])
            self._partial[key] = _Partial(tid, 1, t_s, len(data) - 1, [frame])
            return None
        p = self._partial.get(key)
        if p is None:
            c.malformed += 1
            return None
        if t_s - p.t_last_s > self._timeout_s:
            del self._partial[key]
            c.timeouts += 1
            c.malformed += 1
            return None
        if tid != p.transfer_id or toggle != p.toggle or (len(data) < 2 and not end):
            del self._partial[key]
            c.malformed += 1
            return None
        p.frames.append(frame)
        p.body_bytes += len(data) - 1
        p.toggle ^= 1
        p.t_last_s = t_s
        if p.body_bytes > self._max_body:
            del self._partial[key]
            c.malformed += 1
            return None
        if not end:
            return None
        del self._partial[key]
        if p.body_bytes < 3:  # the CRC and at least one payload byte
            c.malformed += 1
            return None
        return self._complete(p.frames)

    def _complete(self, frames: list[Frame]) -> Received | None:
        c = self.counters
        tr = Transfer()
        try:
            tr.from_frames(frames)
        except TransferError:
            # The tail bytes were checked frame by frame above and the type is known, so what
            # from_frames still refuses is the CRC of a multi-frame transfer.
            c.crc_errors += 1
            return None
        except (ValueError, IndexError) as exc:  # pydronecan's unpacking: "Not enough bits"
            c.transfers += 1
            what = f"data type {tr.data_type_id} from node {tr.source_node_id}"
            raise PayloadError(f"{what}: {exc}") from exc
        c.transfers += 1
        return Received(
            data_type_id=int(tr.data_type_id),
            source_node_id=int(tr.source_node_id),
            transfer_id=int(tr.transfer_id),
            priority=int(tr.transfer_priority),
            message=tr.payload,
            t_s=float(frames[0].ts_monotonic),
            frames=len(frames),
        )


class MessageEncoder:
    """Message objects → frames for one source node, with a transfer id per data type.

    Parameters
    ----------
    source_node_id : int
        The node's id, 1 … 127.
    """

    def __init__(self, *, source_node_id: int) -> None:
        if not 1 <= source_node_id <= MAX_NODE_ID:
            raise ValueError(f"source node id must be in [1, 127], got {source_node_id}")
        self.source_node_id = source_node_id
        self._tid: dict[int, int] = {}
        self.transfers = 0
        self.frames = 0

    def encode(self, message: Message, *, priority: int) -> list[tuple[int, bytes]]:
        """``(29-bit id, data)`` of each frame of the next transfer of the message's type
        (advances its transfer id)."""
        if not 0 <= priority <= MAX_PRIORITY:
            raise ValueError(f"priority must be in [0, 31], got {priority}")
        tr = Transfer(
            source_node_id=self.source_node_id, payload=message, transfer_priority=priority
        )
        tid = self._tid.get(tr.data_type_id, 0)
        self._tid[tr.data_type_id] = (tid + 1) & 0x1F
        tr.transfer_id = tid
        frames = [(int(f.message_id), bytes(f.bytes)) for f in tr.to_frames()]
        self.transfers += 1
        self.frames += len(frames)
        return frames
