"""The serial link: a sans-I/O UART model and a thin pseudo-terminal transport.

:class:`UartTx` schedules whole MAVLink frames onto a wire of ``baud / 10`` bytes/s (8N1) behind a
bounded TX buffer, the way PX4's MAVLink module writes to a UART: a frame that does not fit in the
free buffer space is dropped whole, and no frame ever leaves faster than the baud allows. Optional
added latency and byte corruption apply on top. :class:`UartRx` paces how fast bytes are taken off
the pty in the other direction, so a companion that writes faster than the baud is slowed by the
kernel's pty buffer filling up, as it would be by its own UART. Both are driven by a time argument
in seconds (wall-clock seconds since start in real time, simulated seconds in lockstep), so they
are deterministic and testable without I/O.

:class:`PtyLink` is the transport: ``os.openpty`` in raw mode, the slave published as a symlink.
The SITL keeps its own handle on the slave open, so the companion can close and reopen the port
at will; bytes written while nobody reads pile up in the kernel's pty buffer, and once that buffer
is full (EAGAIN) the companion's input queue is flushed — a receiver overrun, as on a UART.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import logging
import os
import termios
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sitl.config import LinkConfig

logger = logging.getLogger(__name__)

BITS_PER_BYTE = 10
"""8N1: start bit, 8 data bits, stop bit."""


@dataclass
class LinkStats:
    """Counters of one link, both directions."""

    tx_frames: int = 0
    tx_bytes: int = 0
    tx_dropped_frames: int = 0  # TX buffer full: dropped whole before the wire
    tx_overruns: int = 0  # companion not reading: its pty input queue was flushed
    tx_overrun_bytes: int = 0  # bytes that could not be written even after a flush
    tx_corrupted_bytes: int = 0
    rx_bytes: int = 0
    rx_corrupted_bytes: int = 0


def corrupt_bytes(data: bytes, rate: float, rng: np.random.Generator) -> tuple[bytes, int]:
    """Flip one random bit in each byte with probability ``rate``.

    Returns
    -------
    data : bytes
        The possibly corrupted bytes.
    n_corrupted : int
        How many bytes were changed.
    """
    if rate <= 0.0 or not data:
        return data, 0
    draws = rng.random((len(data), 2))  # two draws a byte: independent of how data is chunked
    hit = draws[:, 0] < rate
    n = int(hit.sum())
    if n == 0:
        return data, 0
    buf = np.frombuffer(data, dtype=np.uint8).copy()
    bits = (draws[hit, 1] * 8).astype(np.uint8)
    buf[hit] ^= np.left_shift(np.uint8(1), bits).astype(np.uint8)
    return buf.tobytes(), n


class UartTx:
    """Sans-I/O transmit side of a UART: frames in at a time, bytes out when they are due.

    Parameters
    ----------
    bytes_per_s : float
        Wire throughput, bytes/s (baud / 10).
    buffer_bytes : int
        TX buffer size, bytes. A frame that does not fit into the free space is dropped whole.
    latency_s : float
        Added one-way latency after the last byte left the wire, s.
    corrupt_rate : float
        Probability that a byte is corrupted (one bit flipped).
    rng : numpy.random.Generator
        Source of corruption.
    stats : LinkStats
        Counters to update.
    wire_delay : bool
        If False (lockstep), a frame is due ``latency_s`` after it was submitted instead of after
        its last byte left the wire; the buffer and its drops are modelled all the same.
    """

    def __init__(
        self,
        *,
        bytes_per_s: float,
        buffer_bytes: int,
        latency_s: float,
        corrupt_rate: float,
        rng: np.random.Generator,
        stats: LinkStats,
        wire_delay: bool = True,
    ) -> None:
        if bytes_per_s <= 0 or buffer_bytes <= 0 or latency_s < 0 or not 0 <= corrupt_rate <= 1:
            raise ValueError("invalid UART parameters")
        self._bytes_per_s = bytes_per_s
        self._buffer_bytes = buffer_bytes
        self._latency_s = latency_s
        self._corrupt_rate = corrupt_rate
        self._rng = rng
        self._stats = stats
        self._wire_delay = wire_delay
        self._wire_free_s = 0.0  # when the last queued byte has left the wire
        self._queue: collections.deque[tuple[float, str, bytes]] = collections.deque()

    def backlog_bytes(self, now_s: float) -> float:
        """Bytes still waiting in the TX buffer at ``now_s``."""
        return max(0.0, (self._wire_free_s - now_s) * self._bytes_per_s)

    def submit(self, frame: bytes, now_s: float, tag: str = "") -> bool:
        """Queue one frame at ``now_s``; False if it was dropped because the buffer is full.

        ``tag`` (e.g. the message name) is handed back by :meth:`pop_due`.
        """
        if self.backlog_bytes(now_s) + len(frame) > self._buffer_bytes:
            self._stats.tx_dropped_frames += 1
            return False
        start_s = max(now_s, self._wire_free_s)
        self._wire_free_s = start_s + len(frame) / self._bytes_per_s
        frame, n_bad = corrupt_bytes(frame, self._corrupt_rate, self._rng)
        self._stats.tx_corrupted_bytes += n_bad
        self._stats.tx_frames += 1
        self._stats.tx_bytes += len(frame)
        arrival_s = self._wire_free_s if self._wire_delay else now_s
        self._queue.append((arrival_s + self._latency_s, tag, frame))
        return True

    def pop_due(self, now_s: float) -> list[tuple[str, bytes]]:
        """(tag, frame) of every frame whose last byte has arrived at the far end by ``now_s``."""
        out = []
        while self._queue and self._queue[0][0] <= now_s:
            _, tag, frame = self._queue.popleft()
            out.append((tag, frame))
        return out

    def next_due_s(self) -> float | None:
        """When the next frame arrives at the far end, or None if nothing is queued."""
        return self._queue[0][0] if self._queue else None


class UartRx:
    """Sans-I/O receive side: how many bytes may be taken off the wire, and when they arrive.

    Parameters
    ----------
    bytes_per_s : float
        Wire throughput, bytes/s.
    latency_s : float
        Added latency before received bytes reach the parser, s.
    corrupt_rate : float
        Probability that a byte is corrupted.
    rng : numpy.random.Generator
        Source of corruption.
    stats : LinkStats
        Counters to update.
    burst_s : float
        Longest idle time whose unused throughput may be spent at once, s.
    """

    def __init__(
        self,
        *,
        bytes_per_s: float,
        latency_s: float,
        corrupt_rate: float,
        rng: np.random.Generator,
        stats: LinkStats,
        burst_s: float = 0.005,
    ) -> None:
        self._bytes_per_s = bytes_per_s
        self._latency_s = latency_s
        self._corrupt_rate = corrupt_rate
        self._rng = rng
        self._stats = stats
        self._burst_bytes = max(64.0, bytes_per_s * burst_s)
        self._credit_bytes = self._burst_bytes
        self._last_s: float | None = None
        self._queue: collections.deque[tuple[float, bytes]] = collections.deque()

    def budget(self, now_s: float) -> int:
        """Bytes that may be read off the wire at ``now_s``."""
        if self._last_s is not None:
            elapsed = max(0.0, now_s - self._last_s)
            self._credit_bytes = min(
                self._burst_bytes, self._credit_bytes + elapsed * self._bytes_per_s
            )
        self._last_s = now_s
        return int(self._credit_bytes)

    def accept(self, data: bytes, now_s: float) -> None:
        """Record ``data`` as read off the wire at ``now_s``."""
        self._credit_bytes -= len(data)
        data, n_bad = corrupt_bytes(data, self._corrupt_rate, self._rng)
        self._stats.rx_corrupted_bytes += n_bad
        self._stats.rx_bytes += len(data)
        self._queue.append((now_s + self._latency_s, data))

    def pop_due(self, now_s: float) -> bytes:
        """Received bytes that have reached the parser by ``now_s``."""
        out = []
        while self._queue and self._queue[0][0] <= now_s:
            out.append(self._queue.popleft()[1])
        return b"".join(out)

    def next_due_s(self) -> float | None:
        """When the next received bytes reach the parser, or None."""
        return self._queue[0][0] if self._queue else None


def uarts(
    link: LinkConfig,
    *,
    lockstep: bool,
    tx_seed: np.random.SeedSequence,
    rx_seed: np.random.SeedSequence,
    stats: LinkStats,
) -> tuple[UartTx, UartRx]:
    """The two directions of the UART ``[link]`` describes (lockstep: no wire delay, no RX
    latency; the buffer, its drops and the corruption all the same)."""
    tx = UartTx(
        bytes_per_s=link.bytes_per_s,
        buffer_bytes=link.tx_buffer_bytes,
        latency_s=link.latency_ms * 1e-3,
        corrupt_rate=link.corrupt_rate,
        rng=np.random.default_rng(tx_seed),
        stats=stats,
        wire_delay=not lockstep,
    )
    rx = UartRx(
        bytes_per_s=link.bytes_per_s,
        latency_s=0.0 if lockstep else link.latency_ms * 1e-3,
        corrupt_rate=link.corrupt_rate,
        rng=np.random.default_rng(rx_seed),
        stats=stats,
    )
    return tx, rx


class PtyLink:
    """A pseudo-terminal whose slave is published as a symlink at ``link_path``.

    Parameters
    ----------
    link_path : Path
        Where to create the symlink to the slave; a stale symlink is replaced. A path that
        exists and is not a symlink is refused.
    stats : LinkStats
        Counters to update (companion overruns).
    """

    def __init__(self, link_path: Path, stats: LinkStats) -> None:
        self._stats = stats
        self._link_path = Path(link_path)
        self._master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        tty.setraw(self._master_fd)
        os.set_blocking(self._master_fd, False)
        self.slave_name = os.ttyname(self._slave_fd)
        if self._link_path.is_symlink():
            self._link_path.unlink()
        elif self._link_path.exists():
            self.close()
            raise FileExistsError(f"{self._link_path} exists and is not a symlink")
        os.symlink(self.slave_name, self._link_path)
        logger.info("pty %s linked at %s", self.slave_name, self._link_path)

    @property
    def link_path(self) -> Path:
        """The published symlink."""
        return self._link_path

    def fileno(self) -> int:
        """The master side's file descriptor (for select)."""
        return self._master_fd

    def read(self, max_bytes: int) -> bytes:
        """Read up to ``max_bytes`` that the companion wrote; never blocks."""
        if max_bytes <= 0:
            return b""
        try:
            return os.read(self._master_fd, max_bytes)
        except BlockingIOError:
            return b""
        except OSError as exc:  # EIO cannot happen while we hold the slave, but be safe
            if exc.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> None:
        """Write to the companion; never blocks. On a full pty buffer flush its input (overrun)."""
        view = memoryview(data)
        for _attempt in range(2):
            try:
                n = os.write(self._master_fd, view)
            except BlockingIOError:
                n = 0
            view = view[n:]
            if not view:
                return
            self._flush_companion_input()
        self._stats.tx_overrun_bytes += len(view)

    def _flush_companion_input(self) -> None:
        self._stats.tx_overruns += 1
        with contextlib.suppress(OSError):
            termios.tcflush(self._slave_fd, termios.TCIFLUSH)
        logger.debug("companion input overrun: pty input flushed")

    def close(self) -> None:
        """Remove the symlink (if still ours) and close both ends."""
        with contextlib.suppress(OSError):
            if self._link_path.is_symlink() and os.readlink(self._link_path) == self.slave_name:
                self._link_path.unlink()
        for fd in (self._master_fd, self._slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
