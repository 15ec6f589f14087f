"""The candump writer: every frame handed over before close is in the file, in order; a frame
handed over after close and frames lost to write errors are counted; errors log once."""

from __future__ import annotations

import errno
import logging
import os
import threading
from pathlib import Path

import can
import pytest

from daemon.can.log import CanLogWriter


def _msg(k: int, *, rx: bool = False) -> can.Message:
    return can.Message(
        timestamp=1.7e9 + 0.001 * k,
        arbitration_id=0x10040664,
        data=k.to_bytes(4, "little"),
        is_extended_id=True,
        is_rx=rx,
    )


def _logged(path: Path) -> list[int]:
    return [int.from_bytes(bytes(m.data), "little") for m in can.LogReader(str(path))]


def test_close_writes_everything_handed_over(tmp_path: Path) -> None:
    """Frames from two threads (the sender's T, the reader's R), then close at once."""
    log = CanLogWriter(tmp_path / "run.log")

    def feed(start: int, rx: bool) -> None:
        for k in range(start, start + 2000):
            log(_msg(k, rx=rx))

    threads = [threading.Thread(target=feed, args=(s, s > 0)) for s in (0, 10_000)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    log.close()
    got = _logged(log.path)
    assert sorted(got) == [*range(2000), *range(10_000, 12_000)]
    assert [k for k in got if k < 10_000] == list(range(2000))  # each source in order
    assert (log.frames, log.frames_lost, log.write_errors) == (4000, 0, 0)


def test_a_frame_after_close_is_counted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    log = CanLogWriter(tmp_path / "run.log")
    log(_msg(1))
    log.close()
    log(_msg(2))  # a sender thread that outlived the transport's join
    log.close()  # idempotent
    assert _logged(log.path) == [1]
    assert log.frames_lost == 1
    assert caplog.text.count("after close, not recorded") == 1


def test_write_errors_are_counted_and_logged_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Frames 10…29 meet a full disk: dropped and counted, one ERROR, one WARNING back."""
    caplog.set_level(logging.INFO, logger="daemon.can.log")
    log = CanLogWriter(tmp_path / "run.log")
    real = log._writer

    class DiskFull(can.Listener):
        def on_message_received(self, msg: can.Message) -> None:
            if 10 <= int.from_bytes(bytes(msg.data), "little") < 30:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            real.on_message_received(msg)

        def stop(self) -> None:
            real.stop()

    log._writer = DiskFull()  # type: ignore[assignment]
    for k in range(40):
        log(_msg(k))
    log.close()
    assert _logged(log.path) == [*range(10), *range(30, 40)]
    assert (log.frames, log.frames_lost, log.write_errors) == (20, 20, 20)
    ours = [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "daemon.can.log"]
    assert [level for level, _ in ours] == [logging.ERROR, logging.WARNING, logging.WARNING]
    assert "No space left on device" in ours[0][1] and "20 frames lost" in ours[1][1]
