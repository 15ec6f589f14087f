"""The thin python-can shell around :mod:`daemon.can.node`: open the bus, receive, send.

* Bus from the config: ``socketcan`` (``channel = "can0"`` on the vehicle), ``slcan`` (a serial
  device speaking the Lawicel ASCII protocol: USB adapters and ``ihmpc-sitl --can-link``; opened
  as ``channel@serial_baud`` with ``sleep_after_open=0``) or ``virtual`` (in-process, tests).
* Receive: when the bus has a file descriptor (socketcan, slcan) it is watched with
  ``loop.add_reader`` and every frame already there is taken with ``bus.recv(0)`` in the loop's
  own thread (never waiting); otherwise (virtual) a :class:`can.Notifier` reader thread hands
  each frame to the loop with ``call_soon_threadsafe``. A read error (adapter unplugged, pty
  gone) closes the bus once and sets :attr:`CanTransport.failed`; the owner reopens it.
* Send: the tick only appends frames to a bounded queue; a sender thread calls ``bus.send`` with
  a bounded timeout, so a full adapter or a stalled pty can never stall the event loop. When the
  queue is full the oldest frames are dropped whole (counted): a stale command is worth less than
  a fresh one.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import can

from daemon.can.codec import CanFrame
from daemon.errors import LinkError

logger = logging.getLogger(__name__)

SEND_TIMEOUT_S = 0.05
READ_BATCH = 8
"""Frames taken per readable callback: python-can's slcan reads one byte per system call
(≈ 0.15 ms a frame here), so a larger batch would hold the loop for milliseconds."""


@dataclass
class TransportCounters:
    """Counters of the CAN transport."""

    opens: int = 0
    frames_sent: int = 0
    frames_received: int = 0
    frames_dropped: int = 0  # queue full or bus not open
    send_errors: int = 0
    bus_errors: int = 0
    bad_lines: int = 0  # slcan lines python-can could not parse (ignored)


def open_bus(*, interface: str, channel: str, bitrate: int, serial_baud: int) -> can.BusABC:
    """A python-can bus for the configured interface.

    Raises
    ------
    LinkError
        The interface cannot be opened.
    """
    try:
        if interface == "slcan":
            return can.Bus(
                interface="slcan",
                channel=f"{channel}@{serial_baud}",
                bitrate=bitrate,
                sleep_after_open=0,
            )
        if interface == "virtual":
            return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        return can.Bus(interface=interface, channel=channel, bitrate=bitrate)
    except (can.CanError, OSError, ValueError) as exc:
        raise LinkError(f"CAN {interface} {channel}: {exc}") from exc


class CanTransport:
    """Receive through a Notifier on the asyncio loop, send from a bounded queue in a thread.

    Parameters
    ----------
    opener : callable
        ``() -> can.BusABC`` (e.g. :func:`open_bus` with the config bound).
    on_message : callable
        ``(msg: can.Message, t_rx_s: float) -> None``, called in the loop's thread; ``t_rx_s`` is
        the monotonic receive time.
    on_sent : callable, optional
        ``(msg: can.Message) -> None``, called in the sender thread after each send (recording).
    max_queued_frames : int
        Queue bound, frames.
    """

    def __init__(
        self,
        *,
        opener: Callable[[], can.BusABC],
        on_message: Callable[[can.Message, float], None],
        on_sent: Callable[[can.Message], None] | None = None,
        max_queued_frames: int = 64,
    ) -> None:
        self._opener = opener
        self._on_message = on_message
        self._on_sent = on_sent
        self._max = max_queued_frames
        self.bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._queue: collections.deque[can.Message] = collections.deque()
        self._cv = threading.Condition()
        self._thread: threading.Thread | None = None
        self._closing = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd: int | None = None
        self.failed = asyncio.Event()
        self.counters = TransportCounters()
        self.uses_fd_reader = False

    @property
    def connected(self) -> bool:
        """The bus is open."""
        return self.bus is not None

    def open_bus(self) -> can.BusABC:
        """Create the bus (blocking: run it in a thread).

        Raises
        ------
        LinkError
            The bus cannot be opened.
        """
        return self._opener()

    def start(self, loop: asyncio.AbstractEventLoop, bus: can.BusABC) -> None:
        """Start receiving (Notifier on ``loop``) and sending (thread) on an open ``bus``."""
        self.bus = bus
        self._loop = loop
        self.failed.clear()
        self.counters.opens += 1
        try:
            fd = bus.fileno()
        except (NotImplementedError, can.CanError):
            fd = -1
        self.uses_fd_reader = fd >= 0
        if fd >= 0:
            self._fd = fd
            loop.add_reader(fd, self._on_readable, bus)
        else:
            self._notifier = can.Notifier(bus, [_Listener(self)], timeout=0.1, loop=loop)
        self._closing = False
        self._thread = threading.Thread(target=self._sender, name="can-send", daemon=True)
        self._thread.start()
        logger.info(
            "CAN bus open: %s (%s)",
            bus.channel_info,
            "fd reader on the loop" if self.uses_fd_reader else "reader thread",
        )

    def open(self, loop: asyncio.AbstractEventLoop) -> None:
        """Open the bus and :meth:`start` (blocking open; tests and start-up).

        Raises
        ------
        LinkError
            The bus cannot be opened.
        """
        self.start(loop, self.open_bus())

    def _on_readable(self, bus: can.BusABC) -> None:
        for _ in range(READ_BATCH):  # bounded: the tick must get its turn
            try:
                msg = bus.recv(0)
            except ValueError as exc:  # one garbled slcan line: python-can could not parse it
                self.counters.bad_lines += 1
                if self.counters.bad_lines <= 10:
                    logger.warning("CAN: unparsable frame ignored: %s", exc)
                continue
            except (can.CanError, OSError) as exc:
                self._fail(exc)
                return
            if msg is None:
                return
            self._received(msg)

    def _fail(self, exc: BaseException) -> None:
        if self.bus is None:
            return
        logger.warning("CAN bus lost: %s", exc)
        self.close(drain=False)
        self.failed.set()

    def _received(self, msg: can.Message) -> None:
        t = time.monotonic()
        if msg.is_error_frame:
            self.counters.bus_errors += 1
            return
        self.counters.frames_received += 1
        self._on_message(msg, t)

    def send(self, frames: Sequence[CanFrame]) -> bool:
        """Queue frames for sending (never blocks). False if the bus is not open."""
        if self.bus is None:
            self.counters.frames_dropped += len(frames)
            return False
        now = time.time()
        with self._cv:
            q = self._queue
            for f in frames:
                q.append(
                    can.Message(
                        timestamp=now,
                        arbitration_id=f.can_id,
                        data=f.data,
                        is_extended_id=True,
                        is_rx=False,
                    )
                )
            while len(q) > self._max:
                q.popleft()
                self.counters.frames_dropped += 1
            self._cv.notify()
        return True

    def flush(self, timeout_s: float = 0.5) -> bool:
        """Wait (blocking, for shutdown only) until the queue is empty; True if it emptied."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._queue and time.monotonic() < deadline:
                self._cv.wait(0.01)
            return not self._queue

    def _sender(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closing:
                    self._cv.wait()
                if not self._queue and self._closing:
                    return
                msg = self._queue.popleft()
                self._cv.notify_all()
            bus = self.bus
            if bus is None:
                return
            try:
                bus.send(msg, timeout=SEND_TIMEOUT_S)
            except (can.CanError, OSError, ValueError) as exc:
                self.counters.send_errors += 1
                if self.counters.send_errors <= 10 or self.counters.send_errors % 1000 == 0:
                    logger.warning("CAN send failed (%d): %s", self.counters.send_errors, exc)
                continue
            self.counters.frames_sent += 1
            if self._on_sent is not None:
                self._on_sent(msg)

    def close(self, *, drain: bool = True) -> None:
        """Stop the sender (after it drained the queue), the reader, and shut the bus down."""
        thread = self._thread
        if thread is not None:
            with self._cv:
                self._closing = True
                if not drain:  # a dead bus: what was queued is lost, and counted
                    self.counters.frames_dropped += len(self._queue)
                    self._queue.clear()
                self._cv.notify_all()
            thread.join(timeout=1.0)
            self._thread = None
        if self._fd is not None and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._fd)
            self._fd = None
        if self._notifier is not None:
            try:
                self._notifier.stop(timeout=0.5)
            except Exception:  # shutdown must go on
                logger.exception("CAN notifier stop failed")
            self._notifier = None
        bus, self.bus = self.bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # a vanished adapter must not stop the daemon's shutdown
                logger.exception("CAN bus shutdown failed")

    def describe(self) -> dict[str, Any]:
        """Counters as a dict (summary line)."""
        c = self.counters
        return {
            "can_sent": c.frames_sent,
            "can_received": c.frames_received,
            "can_dropped": c.frames_dropped,
            "can_send_errors": c.send_errors,
        }


class _Listener(can.Listener):
    """Notifier listener (reader thread case): frames and errors back to the transport."""

    def __init__(self, transport: CanTransport) -> None:
        self._transport = transport

    def on_message_received(self, msg: can.Message) -> None:
        self._transport._received(msg)

    def on_error(self, exc: Exception) -> None:
        self._transport._fail(exc)
