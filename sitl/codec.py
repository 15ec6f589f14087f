"""Sans-I/O MAVLink 2 codec: bytes in → messages out, messages in → frames out, with counters.

A thin layer over pymavlink's ``common`` dialect with ``robust_parsing`` on, so garbage, frames with
a bad CRC and unknown message ids are counted and skipped instead of raising.

Signing (``--signing-key``) is pymavlink's own (``MAVLink.signing``), as a PX4 or a ground
station would do it, so the daemon's independent implementation is checked against it: outgoing
frames signed with a timestamp from the wall clock, incoming frames refused unless validly signed
and fresh, but for the message ids allowed unsigned (RADIO_STATUS, as PX4).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

logger = logging.getLogger(__name__)

_EPOCH_2015 = 1_420_070_400  # the signing timestamp counts 10 µs from 2015-01-01 UTC


def read_signing_key(path: Path) -> bytes:
    """A 32-byte signing key from a file of 32 raw bytes or 64 hex digits.

    Raises
    ------
    ValueError
        With the file name and what is wrong.
    """
    raw = path.read_bytes()
    if len(raw) != 32:
        try:
            raw = bytes.fromhex(raw.decode("ascii").strip())
        except (UnicodeDecodeError, ValueError):
            raw = b""
    if len(raw) != 32:
        raise ValueError(f"{path}: a signing key is 32 bytes or 64 hex digits")
    return raw


@dataclass
class CodecStats:
    """Receive counters."""

    rx_messages: int = 0
    rx_bad_data: int = 0  # garbage, bad CRC, bad header: resynchronised
    rx_unknown: int = 0  # valid frame, message id not in the dialect
    rx_parser_errors: int = 0  # pymavlink raised: the buffer was discarded
    rx_signed: int = 0  # signing on: accepted with a good signature (pymavlink's count)
    rx_refused: int = 0  # signing on: unsigned, badly signed or replayed (pymavlink's count)


class MavlinkCodec:
    """Encoder and decoder for one MAVLink identity.

    Parameters
    ----------
    system_id, component_id : int
        The identity frames are sent with.
    signing_key : bytes, optional
        Sign and check with this 32-byte key.
    link_id : int
        Link id of our signatures.
    unix_clock : callable
        Wall clock, s (signing timestamps).
    """

    def __init__(
        self,
        system_id: int,
        component_id: int,
        *,
        signing_key: bytes | None = None,
        link_id: int = 0,
        unix_clock: Callable[[], float] = time.time,
    ) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.stats = CodecStats()
        self._unix_clock = unix_clock
        self.signing = signing_key is not None
        if signing_key is not None:
            sig = self.mav.signing
            sig.secret_key = signing_key
            sig.link_id = link_id
            sig.sign_outgoing = True
            sig.timestamp = self._now_ticks()
            allowed = {mavlink2.MAVLINK_MSG_ID_RADIO_STATUS}
            sig.allow_unsigned_callback = lambda mav, msg_id: msg_id in allowed

    def _now_ticks(self) -> int:
        return int((self._unix_clock() - _EPOCH_2015) * 100_000)

    def pack(self, msg: mavlink2.MAVLink_message) -> bytes:
        """Frame ``msg`` with this identity and advance the sequence number."""
        if self.signing:  # pymavlink only counts up from the set-up time: follow the clock
            sig = self.mav.signing
            sig.timestamp = max(sig.timestamp, self._now_ticks())
        frame: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return frame

    def parse(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        """Decode all complete, valid messages in ``data``; partial frames are kept for later."""
        try:
            parsed = self.mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed input despite robust_parsing
            logger.warning("MAVLink parser error; discarding buffered input", exc_info=True)
            self.stats.rx_parser_errors += 1
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            return []
        self.stats.rx_signed = self.mav.signing.goodsig_count
        self.stats.rx_refused = self.mav.signing.reject_count
        good: list[mavlink2.MAVLink_message] = []
        for msg in parsed:
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                self.stats.rx_bad_data += 1
            elif isinstance(msg, mavlink2.MAVLink_unknown):
                self.stats.rx_unknown += 1
            else:
                self.stats.rx_messages += 1
                good.append(msg)
        return good
