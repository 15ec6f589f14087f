"""Serial transport: a thin asyncio shell around a pyserial port and the sans-I/O codec.

The port is opened by pyserial (termios set-up, exclusive lock, low-latency mode where
the driver has it — the FTDI 16 ms latency timer otherwise bunches messages), then its
file descriptor is watched with ``loop.add_reader``; reads and writes are ``os.read`` /
``os.write`` on the non-blocking descriptor, never pyserial's blocking calls.

Writes never block: a write (one frame, or several whole frames back to back: a tick's two
setpoints, one system call) goes out at once when the kernel buffer has room, else is queued
(bounded, in bytes) and drained by ``loop.add_writer``. When the queue is full the oldest whole
writes are dropped and counted — a late setpoint is worth less than a new one — but a write
already partly out is always finished, so the byte stream stays framed. ``on_written(frame)``
is called when a write's last byte has gone to the device, so a recording made there holds
exactly what was sent (not what was queued and later dropped);
:meth:`SerialTransport.drain` lets a stopping daemon send what is queued before it closes.

When the device vanishes (read error, EOF, write error: a USB adapter unplugged, a pty
master closed) the transport closes it and reopens the same path with jittered
exponential backoff, forever, until :meth:`SerialTransport.close`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import serial

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class TransportCounters:
    """Counters of a transport since construction.

    Attributes
    ----------
    bytes_in, bytes_out : int
        Bytes read and written.
    frames_dropped : int
        Frames dropped from a full write queue or while disconnected.
    connects : int
        Successful opens (the first one included).
    open_failures : int
        Failed open attempts.
    """

    bytes_in: int
    bytes_out: int
    frames_dropped: int
    connects: int
    open_failures: int


class SerialTransport:
    """Non-blocking serial link with reconnect.

    Parameters
    ----------
    device : str
        Path of the serial device (``/dev/ttyS1``, a pty symlink).
    baud : int
        Baud rate, symbols/s.
    on_data : callable
        ``on_data(data, t_rx_s)`` with the bytes read and the monotonic time (s) of the read.
    on_connection : callable, optional
        ``on_connection(connected)`` on every open and close.
    on_written : callable, optional
        ``on_written(frame)`` once each frame has been written whole to the device.
    backoff_initial_s, backoff_max_s : float
        Reconnect delay bounds, s; the delay doubles after each failure, with ±25 % jitter.
    max_queued_bytes : int
        Bound of the write queue, bytes.
    """

    def __init__(
        self,
        *,
        device: str,
        baud: int,
        on_data: Callable[[bytes, float], None],
        on_connection: Callable[[bool], None] | None = None,
        backoff_initial_s: float = 0.05,
        backoff_max_s: float = 2.0,
        max_queued_bytes: int = 2048,
        on_written: Callable[[bytes], None] | None = None,
    ) -> None:
        if baud <= 0 or backoff_initial_s <= 0 or backoff_max_s < backoff_initial_s:
            raise ValueError("invalid transport parameters")
        self.device = device
        self.baud = baud
        self._on_data = on_data
        self._on_connection = on_connection
        self._on_written = on_written or (lambda frame: None)
        self._backoff_initial_s = backoff_initial_s
        self._backoff_max_s = backoff_max_s
        self._max_queued = max_queued_bytes
        self._port: Any = None
        self._fd = -1
        # (bytes still to write, the whole frame) per queued frame.
        self._queue: collections.deque[tuple[memoryview, bytes]] = collections.deque()
        self._drained: asyncio.Event = asyncio.Event()
        self._queued = 0
        self._head_started = False
        self._lost: asyncio.Event = asyncio.Event()
        self._connected_event = asyncio.Event()
        self._closing = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._bytes_in = 0
        self._bytes_out = 0
        self._dropped = 0
        self._connects = 0
        self._open_failures = 0
        self._last_error = ""

    # ----------------------------------------------------------------- properties
    @property
    def connected(self) -> bool:
        """Whether the device is open now."""
        return self._fd >= 0

    @property
    def counters(self) -> TransportCounters:
        """Counters now (a frozen snapshot)."""
        return TransportCounters(
            self._bytes_in, self._bytes_out, self._dropped, self._connects, self._open_failures
        )

    @property
    def queued_bytes(self) -> int:
        """Bytes waiting in the write queue."""
        return self._queued

    async def wait_connected(self) -> None:
        """Return once the device is open."""
        await self._connected_event.wait()

    # ----------------------------------------------------------------- lifecycle
    async def run(self) -> None:
        """Open, watch and reopen the device until :meth:`close` (run it as a task)."""
        self._loop = asyncio.get_running_loop()
        delay = self._backoff_initial_s
        while not self._closing:
            try:
                self._open()
            except (OSError, serial.SerialException) as exc:
                self._open_failures += 1
                msg = f"{self.device}: cannot open: {exc}"
                if msg != self._last_error:
                    logger.warning("%s (retrying with backoff)", msg)
                    self._last_error = msg
                await asyncio.sleep(delay * random.uniform(0.75, 1.25))
                delay = min(delay * 2.0, self._backoff_max_s)
                continue
            delay = self._backoff_initial_s
            self._last_error = ""
            try:
                await self._lost.wait()
            finally:
                self._teardown()
            if not self._closing:
                await asyncio.sleep(delay * random.uniform(0.75, 1.25))

    async def drain(self, timeout_s: float) -> bool:
        """Wait until the write queue is empty (or the link down), at most ``timeout_s``.

        Returns
        -------
        bool
            Whether nothing is left queued.
        """
        if self._queue and self._fd >= 0:
            self._drained.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(timeout_s):
                    await self._drained.wait()
        return not self._queue

    def close(self) -> None:
        """Stop reconnecting and close the device (what is still queued is dropped)."""
        self._closing = True
        self._lost.set()
        self._teardown()

    def _open(self) -> None:
        port = serial.Serial(
            port=None, baudrate=self.baud, timeout=0, write_timeout=0, exclusive=True
        )
        port.port = self.device
        port.open()
        with contextlib.suppress(OSError, ValueError, NotImplementedError, AttributeError):
            port.set_low_latency_mode(True)  # FTDI & co; a pty has no such ioctl
        fd = port.fileno()
        os.set_blocking(fd, False)
        with contextlib.suppress(OSError, serial.SerialException):
            port.reset_input_buffer()
        self._port = port
        self._fd = fd
        self._lost = asyncio.Event()
        assert self._loop is not None
        self._loop.add_reader(fd, self._on_readable)
        self._connects += 1
        self._connected_event.set()
        logger.info("%s: open at %d baud (connect #%d)", self.device, self.baud, self._connects)
        if self._on_connection is not None:
            self._on_connection(True)

    def _teardown(self) -> None:
        if self._fd < 0:
            return
        fd, self._fd = self._fd, -1
        self._connected_event.clear()
        if self._loop is not None:
            self._loop.remove_reader(fd)
            self._loop.remove_writer(fd)
        self._dropped += len(self._queue)
        self._queue.clear()
        self._queued = 0
        self._head_started = False
        self._drained.set()
        with contextlib.suppress(OSError, serial.SerialException):
            self._port.close()
        self._port = None
        logger.warning("%s: closed", self.device)
        if self._on_connection is not None:
            self._on_connection(False)

    def _fail(self, exc: BaseException | None) -> None:
        if self._fd >= 0:
            logger.warning("%s: link lost: %s", self.device, exc if exc else "EOF")
        self._lost.set()
        self._drained.set()
        if self._loop is not None and self._fd >= 0:
            self._loop.remove_reader(self._fd)
            self._loop.remove_writer(self._fd)

    # ----------------------------------------------------------------- reading
    def _on_readable(self) -> None:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(exc)
            return
        if not data:
            self._fail(None)
            return
        self._bytes_in += len(data)
        self._on_data(data, time.monotonic())

    # ----------------------------------------------------------------- writing
    def write(self, frame: bytes) -> bool:
        """Write one frame without blocking.

        Parameters
        ----------
        frame : bytes
            A complete MAVLink frame, or several back to back (queued and dropped together).

        Returns
        -------
        bool
            False when the link is down (the frame is dropped and counted).
        """
        if self._fd < 0 or self._lost.is_set():
            self._dropped += 1
            return False
        if not self._queue:
            try:
                n = os.write(self._fd, frame)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                self._fail(exc)
                self._dropped += 1
                return False
            self._bytes_out += n
            if n == len(frame):
                self._on_written(frame)
                return True
            self._head_started = n > 0
            self._queue.append((memoryview(frame)[n:], frame))
            self._queued += len(frame) - n
            assert self._loop is not None
            self._loop.add_writer(self._fd, self._on_writable)
            return True
        self._queue.append((memoryview(frame), frame))
        self._queued += len(frame)
        # Drop oldest whole frames (never a partly written head) while over the bound.
        first = 1 if self._head_started else 0
        while self._queued > self._max_queued and len(self._queue) > first + 1:
            victim = self._queue[first][0]
            del self._queue[first]
            self._queued -= len(victim)
            self._dropped += 1
        return True

    def _on_writable(self) -> None:
        while self._queue:
            head, frame = self._queue[0]
            try:
                n = os.write(self._fd, head)
            except BlockingIOError:
                return
            except OSError as exc:
                self._fail(exc)
                return
            self._bytes_out += n
            self._queued -= n
            if n < len(head):
                self._queue[0] = (head[n:], frame)
                self._head_started = True
                return
            self._queue.popleft()
            self._head_started = False
            self._on_written(frame)
        assert self._loop is not None
        self._loop.remove_writer(self._fd)
        self._drained.set()
