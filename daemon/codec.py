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
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from daemon.signing import Signing, Verdict

logger = logging.getLogger(__name__)

_STX_V2 = 0xFD
_STX_V1 = 0xFE
_HEADER_V2 = 10
_HEADER_V1 = 6
_CRC_LEN = 2
_SIG_LEN = 13
_IFLAG_SIGNED = 0x01
_MAX_BUFFER = 4096  # bytes kept while waiting for the rest of a frame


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
    """

    def __init__(
        self, *, system_id: int, component_id: int, signing: Signing | None = None
    ) -> None:
        if not 1 <= system_id <= 255 or not 0 <= component_id <= 255:
            raise ValueError(f"invalid MAVLink ids {system_id}/{component_id}")
        self.mav: Any = mavlink.MAVLink(None, system_id, component_id)
        self.signing = signing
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
        list of pymavlink messages
            Each message's raw frame is ``msg.get_msgbuf()``.
        """
        self._bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[Any] = []
        i = 0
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
        del buf[:i]
        if len(buf) > _MAX_BUFFER:  # cannot happen with valid lengths; defensive
            self._garbage += len(buf)
            buf.clear()
        return out

    def _decode(self, buf: bytearray, i: int, length: int) -> Any:
        """Decode the candidate frame ``buf[i:i+length]``; None if it is not valid."""
        try:
            if buf[i] == _STX_V2 and buf[i + 2] & ~_IFLAG_SIGNED:
                raise mavlink.MAVError("unknown incompat flags")
            msg = self.mav.decode(buf[i : i + length])
        except (mavlink.MAVError, struct.error, ValueError, IndexError):
            self._crc_errors += 1
            return None
        if isinstance(msg, mavlink.MAVLink_unknown):
            # No CRC_EXTRA for an unknown id, so its CRC cannot be checked: a random
            # 0xFD in garbage would otherwise swallow real frames.
            self._unknown += 1
            return None
        return msg

    def _valid_frame_after(self, buf: bytearray, start: int, n: int) -> int:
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
