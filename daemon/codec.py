"""Sans-I/O MAVLink 2 codec: bytes in, messages out; messages in, frames out.

The codec owns no file descriptor and never blocks. Framing is done here and each
complete candidate frame is handed to pymavlink's ``MAVLink.decode`` for the CRC (with
CRC_EXTRA) check and payload unpacking. The framing differs from pymavlink's own
``robust_parsing`` in one respect that matters on a noisy UART: when a candidate frame
fails its CRC, the codec drops only the start byte and rescans, so a real frame hidden
inside the bogus length of a corrupt or truncated one is still found. pymavlink would
drop the whole bogus length (up to 280 bytes, almost three ticks of state at 100 Hz).

Partial input is not an error: bytes are buffered until a frame is complete.

With a :class:`daemon.signing.Signing` the codec signs every frame it encodes and hands out only
the CRC-valid frames the signing policy accepts (validly signed and fresh, or of a message id
allowed unsigned); the others are counted there (:attr:`MavlinkCodec.signing`) and dropped.

The hot path (issue 15): a message id in ``raw_ids`` (the daemon's: every known message it does
not handle as a message, ODOMETRY first) is not decoded into a pymavlink message. Its frame is
checked as pymavlink checks it — known incompat flags, the CRC with the id's CRC_EXTRA
(``fastcrc``'s MCRF4XX in C, as pymavlink uses), then the signing policy — and handed out as a
:class:`RawFrame` (the frame's bytes and its header's ids): the consumer unpacks only the fields
it needs (:func:`unpack_odometry`, one ``struct.unpack_from``), or just records it.
Outgoing, a :class:`FrameTemplate` packs one message id's frame in place (header fixed once,
payload by ``struct.pack_into``, sequence number and CRC per frame), byte for byte what
pymavlink's ``pack`` gives.
"""

from __future__ import annotations

import array
import logging
import os
import struct
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator import mavcrc

from daemon.signing import Signing, Verdict

try:  # the compiled framing of raw frames (daemon/_framing.c; setup.py, optional)
    from daemon import _framing  # type: ignore[attr-defined]
except ImportError:  # no C compiler at install: the Python loop does it all
    _framing = None
if os.environ.get("IHMPC_KERNELS", "").strip().lower() == "python":
    _framing = None  # as mpc._native: everything in Python

logger = logging.getLogger(__name__)

_STX_V2 = 0xFD
_STX_V1 = 0xFE
_HEADER_V2 = 10
_HEADER_V1 = 6
_CRC_LEN = 2
_SIG_LEN = 13
_IFLAG_SIGNED = 0x01
_MAX_BUFFER = 4096  # bytes kept while waiting for the rest of a frame
_MCRF4XX: Any = getattr(mavcrc, "mcrf4xx", None)  # fastcrc's C function; None without fastcrc

MSG_ODOMETRY = mavlink.MAVLINK_MSG_ID_ODOMETRY
_ODOMETRY = struct.Struct("<Q3f4f3f3f168xBBB")
"""ODOMETRY's payload up to ``reset_counter``, covariances skipped (MAVLink wire order)."""


_BYTE = tuple(bytes((k,)) for k in range(256))


def x25_crc(data: bytes | bytearray | memoryview, crc_extra: int) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data`` (the frame after its STX, up to the CRC) followed by
    the message's CRC_EXTRA byte."""
    if _MCRF4XX is not None:
        return int(_MCRF4XX(_BYTE[crc_extra], _MCRF4XX(data, 0xFFFF)))
    crc = mavcrc.x25crc_slow(data)
    crc.accumulate(_BYTE[crc_extra])
    return int(crc.crc)


class RawFrame:
    """A CRC-checked frame of one of the codec's ``raw_ids``, not decoded.

    Attributes
    ----------
    frame : bytes
        The whole frame as received (signature included).
    msg_id, system, component : int
        Its message id and source, from the header.

    It also answers pymavlink's ``get_msgId``, ``get_srcSystem``, ``get_srcComponent`` and
    ``get_msgbuf``, so code that only routes messages takes it as one.
    """

    __slots__ = ("component", "frame", "msg_id", "system")

    def __init__(self, frame: bytes, msg_id: int, system: int, component: int) -> None:
        self.frame = frame
        self.msg_id = msg_id
        self.system = system
        self.component = component

    def get_msgId(self) -> int:  # noqa: N802  (pymavlink's name)
        return self.msg_id

    def get_srcSystem(self) -> int:  # noqa: N802
        return self.system

    def get_srcComponent(self) -> int:  # noqa: N802
        return self.component

    def get_msgbuf(self) -> bytes:
        return self.frame

    def __repr__(self) -> str:
        return f"RawFrame(id {self.msg_id} from {self.system}/{self.component})"


PyRawFrame = RawFrame
"""The Python class, kept under this name where the compiled one replaces it (tests)."""
if _framing is not None:  # the same class in C (daemon/_framing.c), built without an __init__
    RawFrame = _framing.RawFrame  # type: ignore[misc]


def unpack_payload(frame: bytes, layout: struct.Struct) -> tuple[Any, ...]:
    """The first ``layout.size`` payload bytes of a MAVLink 2 frame, unpacked; a payload
    MAVLink 2 cut short (trailing zeros) is padded with zeros, as pymavlink does."""
    plen = frame[1]
    if plen >= layout.size:
        return layout.unpack_from(frame, 10)
    return layout.unpack(frame[10 : 10 + plen] + bytes(layout.size - plen))


TIMESYNC = struct.Struct("<qq")
"""TIMESYNC's payload: ``tc1``, ``ts1`` (ns)."""


def unpack_odometry(frame: bytes) -> tuple[Any, ...]:
    """ODOMETRY's fields of a MAVLink 2 frame, as pymavlink decodes them
    (:func:`unpack_payload` for ODOMETRY, written out: every tick calls it).

    Returns
    -------
    tuple
        ``(time_usec, x, y, z, q1, q2, q3, q4, vx, vy, vz, rollspeed, pitchspeed, yawspeed,
        frame_id, child_frame_id, reset_counter)``: ints and the floats of the float32 fields.
        A payload MAVLink 2 cut short (trailing zeros) is padded with zeros, as pymavlink does.
    """
    plen = frame[1]
    if plen >= _ODOMETRY.size:
        return _ODOMETRY.unpack_from(frame, 10)
    return _ODOMETRY.unpack(frame[10 : 10 + plen] + bytes(_ODOMETRY.size - plen))


class FrameTemplate:
    """One message id's MAVLink 2 frames, ``count`` at a time, packed in place with the codec's
    sequence numbers.

    Parameters
    ----------
    codec : MavlinkCodec
        Whose ids, sequence numbers, counters and signing the frames use.
    message : pymavlink message class
        The message (its id, CRC_EXTRA and payload struct, e.g.
        ``mavlink.MAVLink_set_actuator_control_target_message``).
    count : int
        Frames per :meth:`frames` call (the tick's two SET_ACTUATOR_CONTROL_TARGET groups).

    :meth:`frames` takes each frame's payload fields in wire order (pymavlink's
    ``ordered_fieldnames``, arrays flattened) and gives what ``codec.encode(msg)`` gives for
    the same messages one after the other, joined: MAVLink 2 cuts a payload's trailing zeros
    (then the frame is packed on its own), header, CRC and, with signing, the signature.
    """

    __slots__ = ("_buf", "_codec", "_count", "_crc_extra", "_frames_at", "_header", "_pack",
                 "_payload", "_size", "_view")  # fmt: skip

    def __init__(self, codec: MavlinkCodec, message: Any, count: int = 1) -> None:
        if count < 1:
            raise ValueError(f"count must be >= 1, not {count}")
        self._codec = codec
        self._count = count
        self._payload: struct.Struct = message.unpacker
        self._crc_extra = int(message.crc_extra)
        self._size = size = self._payload.size
        mid = int(message.id)
        self._header = bytes(
            (_STX_V2, size, 0, 0, 0, codec.mav.srcSystem, codec.mav.srcComponent,
             mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16)
        )  # fmt: skip
        # Each frame: the header as 10 bytes (its sequence number set after), the payload,
        # the CRC's place.
        one = f"{_HEADER_V2}s{self._payload.format.lstrip('<')}{_CRC_LEN}x"
        self._pack = struct.Struct("<" + one * count).pack_into
        self._buf = bytearray((_HEADER_V2 + size + _CRC_LEN) * count)
        step = _HEADER_V2 + size + _CRC_LEN
        # What each frame's CRC covers: the header after STX, the payload, and CRC_EXTRA, put
        # for the computation where the CRC goes (the buffer never changes size).
        self._view = view = memoryview(self._buf)
        # Per frame: that view, where its sequence number goes, where its CRC goes.
        self._frames_at = tuple(
            (view[k * step + 1 : (k + 1) * step - 1], k * step + 4, (k + 1) * step - 2)
            for k in range(count)
        )

    def frame(self, *fields: Any) -> bytes:
        """One frame of this message (``count`` must be 1), its payload's trailing zeros cut
        in place (a TIMESYNC's nanoseconds end in zero bytes)."""
        if self._count != 1:
            raise ValueError(f"frame() packs one frame; this template packs {self._count}")
        buf = self._buf
        view = self._view
        self._pack(buf, 0, self._header, *fields)
        # The payload without its trailing zeros (one byte at least), where the CRC goes.
        end = _HEADER_V2 + max(
            1, len(view[_HEADER_V2 : _HEADER_V2 + self._size].tobytes().rstrip(b"\0"))
        )
        codec = self._codec
        mav = codec.mav
        buf[1] = end - _HEADER_V2
        buf[4] = mav.seq
        if _MCRF4XX is not None:  # CRC_EXTRA where the CRC goes: one call over a view
            buf[end] = self._crc_extra
            crc = _MCRF4XX(view[1 : end + 1], 0xFFFF)
        else:
            crc = x25_crc(buf[1:end], self._crc_extra)
        buf[end] = crc & 0xFF
        buf[end + 1] = crc >> 8
        frame = view[: end + _CRC_LEN].tobytes()
        if codec.signing is not None:
            frame = codec.signing.sign(frame)
        mav.seq = (mav.seq + 1) % 256
        codec._frames_out += 1
        return frame

    def frames(self, *payloads: tuple[Any, ...]) -> bytes:
        """The next ``count`` frames, one payload (a tuple of its fields) each, joined."""
        if len(payloads) != self._count:
            raise ValueError(f"{self._count} payloads expected, got {len(payloads)}")
        header = self._header
        buf = self._buf
        if len(payloads) == 2:  # the tick's pair, without building the arguments in a loop
            self._pack(buf, 0, header, *payloads[0], header, *payloads[1])
        else:
            args: list[Any] = []
            for fields in payloads:
                args.append(header)
                args.extend(fields)
            self._pack(buf, 0, *args)
        codec = self._codec
        mav = codec.mav
        seq = mav.seq
        extra = self._crc_extra
        crc16 = _MCRF4XX
        for view, seq_at, crc_at in self._frames_at:
            if buf[crc_at - 1] == 0:  # a trailing zero: MAVLink 2 cuts it, sizes change
                return self._one_by_one(payloads)
            buf[seq_at] = seq & 0xFF
            seq += 1
            buf[crc_at] = extra
            crc = crc16(view, 0xFFFF) if crc16 is not None else x25_crc(view[:-1], extra)
            buf[crc_at] = crc & 0xFF
            buf[crc_at + 1] = crc >> 8
        step = _HEADER_V2 + self._size + _CRC_LEN
        mav.seq = seq % 256
        codec._frames_out += self._count
        if codec.signing is None:
            return bytes(buf)
        sign = codec.signing.sign
        return b"".join(sign(bytes(buf[k * step : (k + 1) * step])) for k in range(self._count))

    def _one_by_one(self, payloads: tuple[tuple[Any, ...], ...]) -> bytes:
        """The frames of :meth:`frames` packed each on its own (a payload's zeros cut)."""
        out = b""
        codec = self._codec
        for fields in payloads:
            payload = self._payload.pack(*fields)
            plen = len(payload)
            while plen > 1 and payload[plen - 1] == 0:
                plen -= 1
            head = bytearray(self._header)
            head[1] = plen
            head[4] = codec.mav.seq
            frame = bytes(head) + payload[:plen]
            crc = x25_crc(frame[1:], self._crc_extra)
            frame += bytes((crc & 0xFF, crc >> 8))
            if codec.signing is not None:
                frame = codec.signing.sign(frame)
            codec.mav.seq = (codec.mav.seq + 1) % 256
            codec._frames_out += 1
            out += frame
        return out


@dataclass(frozen=True, slots=True)
class CodecCounters:
    """Snapshot of the codec's counters (all counts since construction).

    Attributes
    ----------
    bytes_in : int
        Bytes fed to :meth:`MavlinkCodec.feed`.
    frames_ok : int
        Frames that passed the CRC check and decoded.
    unknown : int
        Candidate frames with a message id outside the common dialect; their CRC
        cannot be checked, so they are treated like garbage and rescanned.
    crc_errors : int
        Candidate frames that failed the CRC or length check.
    garbage_bytes : int
        Bytes skipped while resynchronising (not part of any good frame).
    frames_out : int
        Frames produced by :meth:`MavlinkCodec.encode`.
    """

    bytes_in: int
    frames_ok: int
    unknown: int
    crc_errors: int
    garbage_bytes: int
    frames_out: int


class MavlinkCodec:
    """MAVLink 2 parser and encoder with sequence numbers and error counters.

    Parameters
    ----------
    system_id : int
        Source system id of outgoing frames (the autopilot's, for a companion).
    component_id : int
        Source component id of outgoing frames (191, MAV_COMP_ID_ONBOARD_COMPUTER).
    signing : Signing, optional
        Sign outgoing frames and filter incoming ones by it (default: no signing).
    raw_ids : iterable of int
        Message ids handed out as :class:`RawFrame` (checked, not decoded; MAVLink 2 only).
    compiled : bool, optional
        Split the raw frames with the compiled scanner (``daemon._framing``): None when it
        is built (and ``IHMPC_KERNELS`` is not ``python``), True requires it, False never.
        The same frames and counters either way; never with ``signing``.
    """

    def __init__(
        self,
        *,
        system_id: int,
        component_id: int,
        signing: Signing | None = None,
        raw_ids: frozenset[int] | set[int] | tuple[int, ...] = (),
        compiled: bool | None = None,
    ) -> None:
        if not 1 <= system_id <= 255 or not 0 <= component_id <= 255:
            raise ValueError(f"invalid MAVLink ids {system_id}/{component_id}")
        self.mav: Any = mavlink.MAVLink(None, system_id, component_id)
        self.signing = signing
        self._raw_extra: dict[int, int] = {
            int(i): int(mavlink.mavlink_map[i].crc_extra) for i in raw_ids
        }
        if compiled and _framing is None:
            raise ImportError("daemon._framing is not built (or IHMPC_KERNELS=python)")
        self._scanner: Any = None
        if self._raw_extra and _framing is not None and compiled is not False:
            table = array.array("h", [-1]) * (1 << 16)
            for msg_id, extra in self._raw_extra.items():
                if msg_id < len(table):  # a larger id goes through the Python loop
                    table[msg_id] = extra
            self._scanner = _framing.Scanner(table)
        self._buf = bytearray()
        self._bytes_in = 0
        self._frames_ok = 0
        self._unknown = 0
        self._crc_errors = 0
        self._garbage = 0
        self._frames_out = 0

    @property
    def counters(self) -> CodecCounters:
        """The counters now (a frozen snapshot)."""
        return CodecCounters(
            self._bytes_in,
            self._frames_ok,
            self._unknown,
            self._crc_errors,
            self._garbage,
            self._frames_out,
        )

    @property
    def buffered(self) -> int:
        """Bytes held while waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (call after the link was reopened)."""
        self._garbage += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes) -> list[Any]:
        """Parse bytes and return the complete, CRC-checked messages, in order.

        Parameters
        ----------
        data : bytes
            Any number of bytes from the link; frames may be split arbitrarily.

        Returns
        -------
        list of pymavlink messages (and :class:`RawFrame` of the ``raw_ids``)
            Each message's raw frame is ``msg.get_msgbuf()``.
        """
        self._bytes_in += len(data)
        pending = self._buf
        # Nothing held back (the usual read: whole frames): parse ``data`` itself, no copy.
        if pending:
            pending += data
            buf: bytes | bytearray = pending
        else:
            buf = data if data.__class__ is bytes else bytes(data)
        raw_extra = self._raw_extra
        mcrf4xx = _MCRF4XX
        scanner = self._scanner if self.signing is None else None
        out: list[Any]
        i: int
        if scanner is not None:  # the leading raw frames, compiled (the usual read: all)
            out, i = scanner.scan(buf, 0)
            self._frames_ok += len(out)
        else:
            out, i = [], 0
        n = len(buf)
        while i < n:
            stx = buf[i]
            if stx != _STX_V2 and stx != _STX_V1:
                j = i + 1
                while j < n and buf[j] != _STX_V2 and buf[j] != _STX_V1:
                    j += 1
                self._garbage += j - i
                i = j
                continue
            if stx == _STX_V2:
                if n - i < 3:
                    break
                length = _HEADER_V2 + buf[i + 1] + _CRC_LEN
                if buf[i + 2] & _IFLAG_SIGNED:
                    length += _SIG_LEN
            else:
                if n - i < 2:
                    break
                length = _HEADER_V1 + buf[i + 1] + _CRC_LEN
            if n - i < length:
                # Incomplete. If a complete valid frame starts later in the buffer, this
                # start byte was garbage with a bogus length: skip it now instead of
                # holding good frames back until the bogus length has arrived.
                j = self._valid_frame_after(buf, i + 1, n)
                if j < 0:
                    break
                self._crc_errors += 1
                self._garbage += j - i
                i = j
                continue
            if raw_extra and stx == _STX_V2:
                msg_id = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
                extra = raw_extra.get(msg_id)
                if extra is not None:
                    # A raw id: checked as _decode checks it (known incompat flags, the CRC
                    # with CRC_EXTRA), not decoded.
                    end = i + _HEADER_V2 + buf[i + 1]  # the CRC's offset
                    if buf[i + 2] & ~_IFLAG_SIGNED or (
                        (buf[end] | buf[end + 1] << 8)
                        != (
                            mcrf4xx(_BYTE[extra], mcrf4xx(buf[i + 1 : end], 0xFFFF))
                            if mcrf4xx is not None
                            else x25_crc(buf[i + 1 : end], extra)
                        )
                    ):
                        self._crc_errors += 1
                        self._garbage += 1
                        i += 1  # resync, as for a frame pymavlink refuses
                        continue
                    frame = buf[i : i + length]  # the read itself when it is this one frame
                    raw = RawFrame(
                        frame if frame.__class__ is bytes else bytes(frame),
                        msg_id,
                        buf[i + 5],
                        buf[i + 6],
                    )
                    self._frames_ok += 1
                    i += length
                    signing = self.signing
                    if (
                        signing is not None
                        and signing.verify(raw.frame, msg_id, raw.system, raw.component)
                        > Verdict.UNSIGNED_ACCEPTED
                    ):
                        continue  # refused (counted by the signing state)
                    out.append(raw)
                    continue
            msg = self._decode(buf, i, length)
            if msg is None:
                self._garbage += 1
                i += 1  # resync: drop only the start byte and rescan
                continue
            self._frames_ok += 1
            i += length
            signing = self.signing
            if (
                signing is not None
                and signing.verify(
                    msg.get_msgbuf(), msg.get_msgId(), msg.get_srcSystem(), msg.get_srcComponent()
                )
                > Verdict.UNSIGNED_ACCEPTED
            ):
                continue  # refused (counted by the signing state)
            out.append(msg)
            if scanner is not None and i < n:  # raw frames after a decoded one
                more, i = scanner.scan(buf, i)
                self._frames_ok += len(more)
                out += more
        if buf is pending:
            del pending[:i]
        elif i < n:
            pending += buf[i:]
        if len(pending) > _MAX_BUFFER:  # cannot happen with valid lengths; defensive
            self._garbage += len(pending)
            pending.clear()
        return out

    def _decode(self, buf: bytes | bytearray, i: int, length: int) -> Any:
        """Decode the candidate frame ``buf[i:i+length]``; None if it is not valid."""
        try:
            if buf[i] == _STX_V2 and buf[i + 2] & ~_IFLAG_SIGNED:
                raise mavlink.MAVError("unknown incompat flags")
            frame = buf[i : i + length]
            msg = self.mav.decode(frame if frame.__class__ is bytearray else bytearray(frame))
        except (mavlink.MAVError, struct.error, ValueError, IndexError):
            self._crc_errors += 1
            return None
        if isinstance(msg, mavlink.MAVLink_unknown):
            # No CRC_EXTRA for an unknown id, so its CRC cannot be checked: a random
            # 0xFD in garbage would otherwise swallow real frames.
            self._unknown += 1
            return None
        return msg

    def _valid_frame_after(self, buf: bytes | bytearray, start: int, n: int) -> int:
        """Index of the first complete, CRC-valid frame in ``buf[start:n]``, or −1."""
        j = start - 1
        while True:
            a = buf.find(_STX_V2, j + 1, n)
            b = buf.find(_STX_V1, j + 1, n)
            j = a if b < 0 or 0 <= a < b else b
            if j < 0:
                return -1
            stx = buf[j]
            if stx == _STX_V2:
                if n - j < 3:
                    return -1
                length = _HEADER_V2 + buf[j + 1] + _CRC_LEN
                if buf[j + 2] & _IFLAG_SIGNED:
                    length += _SIG_LEN
            else:
                length = _HEADER_V1 + buf[j + 1] + _CRC_LEN if n - j >= 2 else n + 1
            if n - j < length:
                continue
            saved = (self._crc_errors, self._unknown)
            ok = self._decode(buf, j, length) is not None
            self._crc_errors, self._unknown = saved
            if ok:
                return j

    def encode(self, msg: Any) -> bytes:
        """Pack a message as a MAVLink 2 frame and advance the sequence number.

        Parameters
        ----------
        msg : pymavlink message
            Built with e.g. ``codec.mav.heartbeat_encode(...)``.

        Returns
        -------
        bytes
            The complete frame, ready to write.
        """
        frame: bytes = msg.pack(self.mav)
        if self.signing is not None:
            frame = self.signing.sign(frame)
        self.mav.seq = (self.mav.seq + 1) % 256
        self._frames_out += 1
        return frame
