"""The serial transport on a real pseudo-terminal: what it reports as written is what the other
end reads, byte for byte, through a full kernel buffer, queue drops and a drain at stop."""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty

from daemon.transport import SerialTransport


def _frame(k: int) -> bytes:
    # Not MAVLink: the transport does not parse; distinct frames of a few lengths.
    return bytes([0xFD, k % 251]) + bytes([k % 256]) * (40 + k % 60)


def test_written_frames_are_exactly_what_the_peer_reads() -> None:
    async def go() -> tuple[bytes, list[bytes], int, bool, int]:
        master, slave = os.openpty()
        tty.setraw(master)
        os.set_blocking(master, False)
        written: list[bytes] = []
        t = SerialTransport(
            device=os.ttyname(slave),
            baud=921600,
            on_data=lambda data, t_s: None,
            on_written=written.append,
            max_queued_bytes=4096,
        )
        task = asyncio.create_task(t.run())
        await t.wait_connected()
        # Nobody reads the master: the kernel buffer fills, then the queue, then it drops.
        sent = 0
        while t.counters.frames_dropped == 0 and sent < 100_000:
            t.write(_frame(sent))
            sent += 1
        queued_before = t.queued_bytes
        read = bytearray()
        loop = asyncio.get_running_loop()

        def reader() -> None:
            with contextlib.suppress(BlockingIOError):
                read.extend(os.read(master, 65536))

        loop.add_reader(master, reader)
        drained = await t.drain(5.0)
        await asyncio.sleep(0.05)
        loop.remove_reader(master)
        reader()
        t.close()
        await task
        os.close(master)
        os.close(slave)
        return bytes(read), written, sent - t.counters.frames_dropped, drained, queued_before

    read, written, kept, drained, queued_before = asyncio.run(go())
    assert queued_before > 0 and drained
    assert len(written) == kept  # every frame not dropped was written, and reported once
    assert b"".join(written) == read  # ... in order, byte for byte


def test_drain_returns_at_once_when_nothing_is_queued_and_write_fails_when_closed() -> None:
    async def go() -> tuple[bool, bool, int]:
        master, slave = os.openpty()
        written: list[bytes] = []
        t = SerialTransport(
            device=os.ttyname(slave), baud=921600, on_data=lambda d, s: None,
            on_written=written.append,
        )  # fmt: skip
        task = asyncio.create_task(t.run())
        await t.wait_connected()
        ok = t.write(b"\xfd\x01\x02")
        drained = await t.drain(0.0)
        t.close()
        await task
        late = t.write(b"\xfd\x03")
        os.close(master)
        os.close(slave)
        return ok and drained, late, len(written)

    ok, late, n = asyncio.run(go())
    assert ok and not late and n == 1
