"""MAVLink 2 message signing, sans-I/O: sign outgoing frames, verify and filter incoming ones.

The MAVLink 2 signature (mavlink.io/en/guide/message_signing.html) is 13 bytes after the CRC::

    link_id    1 byte    the sender's link (channel) number
    timestamp  6 bytes   little-endian, units of 10 µs since 2015-01-01 00:00:00 UTC
    signature  6 bytes   first 6 bytes of SHA-256(secret_key ‖ header ‖ payload ‖ CRC ‖
                         link_id ‖ timestamp)

and the header's incompat flag 0x01 says it is there (the flag is covered by the CRC).

Receiving (:meth:`Signing.verify`): a frame is *signed* when its signature matches the key and
its timestamp is newer than the last one accepted from the same (link id, system, component)
stream; a new stream is accepted only when its timestamp is at most one minute behind our own
(the spec's rule; it stops a recorded session being replayed later). Everything else — no
signature, a wrong one, an old timestamp — is handled as unsigned: accepted only when its message
id is in the ``accept_unsigned`` set (PX4 does the same for RADIO_STATUS). A stream's timestamp is
advanced only once its signature has been checked, so a forged frame with a far-future timestamp
cannot lock out the real sender (pymavlink's ``check_signature`` records the timestamp *before*
comparing the signature; that is one reason this is not pymavlink's code — the SITL, the other
end of the link, uses pymavlink's signing, so the two ends are independent implementations).

Sending (:meth:`Signing.sign`): our timestamp is ``max(last + 1, now, newest accepted)``, so it
strictly increases even when the wall clock steps back. The incompat flag is set in a frame that
pymavlink packed unsigned, and the CRC corrected without recomputing it: the X.25 CRC is affine
in its input, so flipping one bit changes it by a constant that depends only on the frame length
(a table of at most 256 entries, filled on first use).

The key file (``[mavlink] signing_key_file``) holds the 32-byte key, raw or as 64 hex digits, and
must not be readable or writable by group or others (mode 0600 or stricter), like an SSH key.
"""

from __future__ import annotations

import enum
import hashlib
import logging
import os
import stat
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from daemon.errors import ConfigError

logger = logging.getLogger(__name__)

KEY_BYTES = 32
SIGNATURE_BYTES = 13
IFLAG_SIGNED = 0x01
#: 2015-01-01 00:00:00 UTC, s since the Unix epoch (the signing timestamp's epoch).
EPOCH_2015_UNIX_S = 1_420_070_400
#: Timestamp units per second (10 µs).
TICKS_PER_S = 100_000
#: How far behind our clock a new stream's first timestamp may be: one minute, in 10 µs.
NEW_STREAM_WINDOW = 60 * TICKS_PER_S

_HEADER_V2 = 10
_TS = struct.Struct("<Q")


class Verdict(enum.IntEnum):
    """What :meth:`Signing.verify` made of a frame."""

    SIGNED = 0
    """Valid signature, fresh timestamp: accepted."""
    UNSIGNED_ACCEPTED = 1
    """Not validly signed, but its message id may come unsigned: accepted."""
    UNSIGNED = 2
    """No signature: refused."""
    BAD_SIGNATURE = 3
    """Signature does not match the key: refused."""
    REPLAYED = 4
    """Signature matches, timestamp not newer than the stream's last (or a stale new stream):
    refused."""

    @property
    def accepted(self) -> bool:
        """Whether the frame is to be used."""
        return self.value <= 1


@dataclass(frozen=True, slots=True)
class SigningCounters:
    """Counts since construction.

    Attributes
    ----------
    signed : int
        Frames accepted with a valid signature.
    unsigned_accepted : int
        Frames accepted unsigned (their id in ``accept_unsigned``).
    unsigned, bad_signature, replayed : int
        Frames refused, by reason.
    signed_out : int
        Frames we signed.
    """

    signed: int
    unsigned_accepted: int
    unsigned: int
    bad_signature: int
    replayed: int
    signed_out: int

    @property
    def refused(self) -> int:
        """All refused frames."""
        return self.unsigned + self.bad_signature + self.replayed


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a 32-byte signing key: raw bytes, or 64 hex digits (whitespace ignored).

    Parameters
    ----------
    path : path-like
        The key file; it must be a regular file not accessible to group or others.

    Raises
    ------
    ConfigError
        One line naming the file: unreadable, wrong mode, wrong length or not hex.
    """
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{p}: signing key: not a regular file")
        if st.st_mode & 0o077:
            raise ConfigError(
                f"{p}: signing key: mode {stat.S_IMODE(st.st_mode):04o} lets group or others"
                " access it (chmod 600)"
            )
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: signing key: cannot read: {exc.strerror or exc}") from None
    if len(data) == KEY_BYTES:
        return data
    text = b"".join(data.split())
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ConfigError(
        f"{p}: signing key: expected {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex digits,"
        f" found {len(data)} bytes"
    )


def timestamp_of(unix_s: float) -> int:
    """The signing timestamp of a wall-clock time (10 µs units since 2015-01-01 UTC)."""
    return max(0, int((unix_s - EPOCH_2015_UNIX_S) * TICKS_PER_S))


def _crc_bytes(crc: int, data: Iterable[int]) -> int:
    """X.25 (CRC-16/MCRF4XX) update, as MAVLink's checksum.h."""
    for b in data:
        tmp = (b ^ crc) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
    return crc & 0xFFFF


class Signing:
    """One endpoint's signing state: the key, our link id and timestamp, the streams seen.

    Parameters
    ----------
    key : bytes
        The 32-byte secret key.
    link_id : int
        Our link id in outgoing signatures (0–255).
    accept_unsigned : iterable of int
        Message ids accepted without a valid signature.
    unix_clock : callable
        Wall clock, s since the epoch (the timestamps' source).
    """

    def __init__(
        self,
        key: bytes,
        *,
        link_id: int = 0,
        accept_unsigned: Iterable[int] = (),
        unix_clock: Callable[[], float] = time.time,
    ) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"signing key must be {KEY_BYTES} bytes, not {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must lie in 0..255, not {link_id}")
        self._key = bytes(key)
        self.link_id = link_id
        self.accept_unsigned = frozenset(accept_unsigned)
        self._unix_clock = unix_clock
        self._timestamp = timestamp_of(unix_clock())
        self._streams: dict[tuple[int, int, int], int] = {}
        self._crc_fix: dict[int, int] = {}
        self._n = [0, 0, 0, 0, 0]  # by Verdict
        self._signed_out = 0

    @property
    def counters(self) -> SigningCounters:
        """Counts now (a frozen snapshot)."""
        n = self._n
        return SigningCounters(n[0], n[1], n[2], n[3], n[4], self._signed_out)

    @property
    def timestamp(self) -> int:
        """The last timestamp used or accepted (10 µs units since 2015)."""
        return self._timestamp

    # ------------------------------------------------------------------ receive
    def verify(
        self, frame: bytes | bytearray | memoryview, msg_id: int, system: int, component: int
    ) -> Verdict:
        """Judge one CRC-valid frame (MAVLink 1 frames are never signed).

        Parameters
        ----------
        frame : bytes-like
            The whole frame, signature included when it has one.
        msg_id, system, component : int
            Its message id and source, from the decoded header.
        """
        verdict = self._judge(frame, system, component)
        if not verdict.accepted and msg_id in self.accept_unsigned:
            verdict = Verdict.UNSIGNED_ACCEPTED
        self._n[verdict] += 1
        return verdict

    def _judge(self, frame: bytes | bytearray | memoryview, system: int, component: int) -> Verdict:
        if frame[0] != 0xFD or not frame[2] & IFLAG_SIGNED or len(frame) < SIGNATURE_BYTES + 12:
            return Verdict.UNSIGNED
        sig_at = len(frame) - SIGNATURE_BYTES
        link_id = frame[sig_at]
        (ts,) = _TS.unpack(bytes(frame[sig_at + 1 : sig_at + 7]) + b"\0\0")
        digest = hashlib.sha256(self._key)
        digest.update(frame[: sig_at + 7])
        if digest.digest()[:6] != bytes(frame[sig_at + 7 :]):
            return Verdict.BAD_SIGNATURE
        stream = (link_id, system, component)
        last = self._streams.get(stream)
        if last is None:
            # A new stream: not more than a minute behind us (our clock or the newest seen).
            if ts + NEW_STREAM_WINDOW < max(self._timestamp, timestamp_of(self._unix_clock())):
                return Verdict.REPLAYED
        elif ts <= last:
            return Verdict.REPLAYED
        self._streams[stream] = ts
        if ts > self._timestamp:
            self._timestamp = ts
        return Verdict.SIGNED

    # ------------------------------------------------------------------ send
    def sign(self, frame: bytes) -> bytes:
        """Sign an unsigned MAVLink 2 frame packed by pymavlink.

        Parameters
        ----------
        frame : bytes
            Header, payload and CRC, incompat flags 0.

        Returns
        -------
        bytes
            The frame with the signed flag, its corrected CRC and the 13-byte signature.
        """
        if frame[0] != 0xFD or frame[2] & IFLAG_SIGNED:
            raise ValueError("sign() takes an unsigned MAVLink 2 frame")
        buf = bytearray(frame)
        buf[2] |= IFLAG_SIGNED
        n = len(buf) - 2  # CRC input: the 9 header bytes after STX, payload, CRC_EXTRA
        fix = self._crc_fix.get(n)
        if fix is None:
            fix = self._crc_fix[n] = self._flag_crc_delta(n)
        crc = (buf[-2] | buf[-1] << 8) ^ fix
        buf[-2] = crc & 0xFF
        buf[-1] = crc >> 8
        ts = max(self._timestamp + 1, timestamp_of(self._unix_clock()))
        self._timestamp = ts
        buf.append(self.link_id)
        buf += _TS.pack(ts)[:6]
        digest = hashlib.sha256(self._key)
        digest.update(buf)
        buf += digest.digest()[:6]
        self._signed_out += 1
        return bytes(buf)

    @staticmethod
    def _flag_crc_delta(n: int) -> int:
        """CRC change from setting bit 0 of byte 1 of an ``n``-byte CRC input.

        The CRC is affine: crc(m ⊕ d) = crc(m) ⊕ crc₀(d), with crc₀ the CRC from a zero
        initial value.
        """
        return _crc_bytes(0, (0, IFLAG_SIGNED, *([0] * (n - 2))))
