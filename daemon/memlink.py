"""An in-memory link: the test double of :class:`daemon.transport.SerialTransport`.

It has what the MAVLink role needs of a transport (``connected`` and ``write``) and keeps
every frame written, so a unit test can decode what the daemon sent without a pty, a
thread or a clock. ``on_write`` lets a fake autopilot answer a frame at once (a
COMMAND_ACK for a COMMAND_LONG); ``on_connection`` is called on every change of
:attr:`MemoryLink.connected`, as the serial transport calls it on every open and close.
"""

from __future__ import annotations

from collections.abc import Callable


class MemoryLink:
    """A link whose writes land in a list.

    Parameters
    ----------
    connected : bool
        Initial state of the "device".
    on_write : callable, optional
        ``on_write(frame)`` after each accepted write (a peer's receive side).
    on_connection : callable, optional
        ``on_connection(connected)`` on every change made by :meth:`set_connected`.
    on_written : callable, optional
        ``on_written(frame)`` after each accepted write, as the serial transport calls it once
        a frame is on the wire (before ``on_write``).
    """

    def __init__(
        self,
        *,
        connected: bool = True,
        on_write: Callable[[bytes], None] | None = None,
        on_connection: Callable[[bool], None] | None = None,
        on_written: Callable[[bytes], None] | None = None,
    ) -> None:
        self._connected = connected
        self.on_write = on_write
        self.on_connection = on_connection
        self.on_written = on_written
        self.written: list[bytes] = []
        self.dropped = 0

    @property
    def connected(self) -> bool:
        """Whether the "device" is open."""
        return self._connected

    def set_connected(self, connected: bool) -> None:
        """Open or close the "device" (calls ``on_connection`` when it changes)."""
        if connected == self._connected:
            return
        self._connected = connected
        if self.on_connection is not None:
            self.on_connection(connected)

    def write(self, frame: bytes) -> bool:
        """Keep one frame; False (dropped and counted) while disconnected."""
        if not self._connected:
            self.dropped += 1
            return False
        self.written.append(bytes(frame))
        if self.on_written is not None:
            self.on_written(frame)
        if self.on_write is not None:
            self.on_write(frame)
        return True

    def take(self) -> list[bytes]:
        """The frames written since the last call, oldest first."""
        out, self.written = self.written, []
        return out
