"""The real daemon, in process, on a real pty, against a pymavlink stand-in for the PX4 and a GCS.

* A clean stop, whatever arrives: hundreds of start/stop cycles under a flood of ODOMETRY
  (1 kHz), heartbeats and set-points. Each cycle stops the daemon at a random moment (often in
  the loop turn a state lands, the race that used to hang the control task) and then checks
  what it left: every task ended (no "did not end" error), the tick log reads whole with nothing
  ignored, the .tlog parses into whole frames, and the set-points the tick log says were sent
  are exactly the SET_ACTUATOR_CONTROL_TARGET frames in the .tlog.
* Signing: with a key, the stand-ins sign with pymavlink's own code; signed set-points are
  flown, unsigned, forged and replayed ones refused, and the refusals reported.
* A disk that fills and frees: STATUSTEXT both ways, the flag in the status line, the loss in
  the exit summary.

Nothing here asserts a duration: a hang shows as a cycle not ending within a generous bound.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import os
import random
import signal
import struct
import subprocess
import sys
import time
import tty
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common

from daemon.__main__ import load_controller
from daemon.actuators import ActuatorMap
from daemon.app import Daemon
from daemon.config import load_config
from daemon.notify import Notifier
from daemon.recorder import Recorder
from daemon.signing import timestamp_of
from daemon.ticklog import read_tick_log

ROOT = Path(__file__).parents[2]
CYCLES = int(os.environ.get("IHMPC_STOP_CYCLES", "200"))
HANG_S = 15.0  # a cycle not over by then is a hang (the stop target is 1 s)


def _mav(ids: tuple[int, int], key: bytes | None, link_id: int = 0) -> Any:
    mav = common.MAVLink(None, *ids)
    if key is not None:  # pymavlink's own signing, as a PX4 or a GCS would sign
        mav.signing.secret_key = key
        mav.signing.link_id = link_id
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = timestamp_of(time.time())
    return mav


class _StandIn:
    """The autopilot and a GCS on the pty master, as pymavlink writes them; what the daemon
    sends is decoded into :attr:`received` (checked against ``key`` when given)."""

    def __init__(self, fd: int, key: bytes | None = None, *, setpoints: bool = True) -> None:
        self.fd = fd
        self.ap = _mav((1, 1), key)
        self.gcs = _mav((255, 190), key, link_id=1)
        self.setpoints = setpoints
        self.rx = common.MAVLink(None, 255, 190)
        self.rx.robust_parsing = True
        if key is not None:
            self.rx.signing.secret_key = key
        self.received: list[Any] = []
        #: PARAM_REQUEST_READ answers, REAL32 (as PX4's COM_OF_LOSS_T); others unanswered.
        self.params: dict[str, float] = {}

    def _write(self, mav: Any, msg: Any) -> bytes:
        frame = bytes(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        self.write(frame)
        return frame

    def write(self, frame: bytes) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self.fd, frame)

    def setpoint(self, mav: Any, x: float) -> bytes:
        return self._write(
            mav,
            mav.set_position_target_local_ned_encode(
                0, 1, 191, 1, 0b1111_1111_1000, x, 0, -1.5, 0, 0, 0, 0, 0, 0, 0, 0
            ),
        )

    def read(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            data = os.read(self.fd, 65536)
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    self.received.append(m)
                if m.get_type() == "PARAM_REQUEST_READ" and m.param_id in self.params:
                    value = self.params[m.param_id]
                    self._write(
                        self.ap, self.ap.param_value_encode(m.param_id.encode(), value, 9, 1, 0)
                    )

    def texts(self) -> list[str]:
        return [m.text for m in self.received if m.get_type() == "STATUSTEXT"]

    async def run(self, rng: random.Random) -> None:
        nan21 = [math.nan] * 21
        k = 0
        t0 = asyncio.get_running_loop().time()
        while True:
            t = asyncio.get_running_loop().time() - t0
            if k % 100 == 0:
                self._write(self.ap, self.ap.heartbeat_encode(2, 12, 129, 6 << 16, 4))
            self._write(
                self.ap,
                self.ap.odometry_encode(
                    int(1e6 + t * 1e6), 1, 12, 0, 0, -1.5, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                    nan21, nan21,
                ),
            )  # fmt: skip
            if self.setpoints and k % 37 == 0:
                self.setpoint(self.gcs, rng.uniform(-0.5, 0.5))
            self.read()
            k += 1
            await asyncio.sleep(0.001)


def _tlog_frames(path: Path) -> list[bytes]:
    """The .tlog's frames; asserts it is made of whole (timestamp, frame) items."""
    data = path.read_bytes()
    frames, i = [], 0
    while i < len(data):
        assert i + 8 + 3 <= len(data), f"cut item at {i}"
        (_,) = struct.unpack_from(">Q", data, i)
        stx, plen, flags = data[i + 8], data[i + 9], data[i + 10]
        assert stx == 0xFD, f"not a frame at {i + 8}"
        n = 12 + plen + (13 if flags & 1 else 0)
        frames.append(data[i + 8 : i + 8 + n])
        i += 8 + n
    return frames


@pytest.fixture(scope="module")
def controller() -> Any:
    cfg = load_config(ROOT / "configs" / "flying_platform.toml")
    return load_controller(cfg)


# ============================================================================ live scripts
Script = Callable[[_StandIn, Daemon], Awaitable[None]]


def _live(
    controller: Any,
    tmp: Path,
    script: Script,
    *,
    key: bytes | None = None,
    peer_key: bytes | None = None,
    recorder: Any = None,
    setpoints: bool = False,
    seed: int = 1,
    **overrides: dict[str, Any],
) -> tuple[Daemon, _StandIn, Path]:
    """Run the daemon (signing with ``key``) against the stand-in (flooding; GCS set-points
    with ``setpoints``; signing with ``peer_key``, default ``key``) while ``script`` runs, then
    stop it; returns the daemon, the stand-in and the log folder."""
    tmp.mkdir(parents=True, exist_ok=True)
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    os.set_blocking(master, False)
    log_dir = tmp / "logs"
    cfg_path = tmp / "ihmpcd.toml"
    cfg_path.write_text((ROOT / "configs" / "flying_platform.toml").read_text())
    mavlink = dict(overrides.pop("mavlink", {}))
    if key is not None:
        key_path = tmp / "mavlink.key"
        key_path.write_bytes(key)
        key_path.chmod(0o600)
        mavlink["signing_key_file"] = "mavlink.key"  # relative to the config's folder
    cfg = load_config(cfg_path).with_overrides(
        link={"device": os.ttyname(slave)},
        recording={"log_dir": str(log_dir), "flush_period_s": 0.05},
        mavlink=mavlink,
        **overrides,
    )
    controller.reset()
    stand_in = _StandIn(master, key if peer_key is None else peer_key, setpoints=setpoints)
    with contextlib.ExitStack() as stack:
        if recorder is not None:
            stack.enter_context(pytest.MonkeyPatch.context()).setattr(
                "daemon.app.Recorder", recorder
            )
        daemon = Daemon(
            cfg,
            controller=controller,
            actuators=ActuatorMap.for_model(controller.model),
            notifier=Notifier.from_env({}),
        )

    async def go() -> None:
        flood = asyncio.create_task(stand_in.run(random.Random(seed)))
        run = asyncio.create_task(daemon.run())
        try:
            async with asyncio.timeout(HANG_S):
                await script(stand_in, daemon)
                daemon.stop()
                await run
            stand_in.read()
        finally:
            flood.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await flood

    try:
        asyncio.run(go())
    finally:
        os.close(master)
        os.close(slave)
    return daemon, stand_in, log_dir


def _cycle(controller: Any, tmp: Path, k: int, rng: random.Random) -> tuple[int, int]:
    """One start/stop at a random moment; returns (ticks, set-points sent)."""
    delay = rng.choice([0.0, 0.001, rng.uniform(0.0, 0.4), rng.uniform(0.1, 0.4)])

    async def script(s: _StandIn, d: Daemon) -> None:
        await asyncio.sleep(delay)

    _, _, log_dir = _live(
        controller,
        tmp / f"c{k}",
        script,
        setpoints=True,
        seed=k,
        mavlink={"request_streams": k % 2 == 0},
        loop={"lockstep": k % 3 == 0},
    )
    ticks = sorted(log_dir.glob("*.ihtl"))
    tlogs = sorted(log_dir.glob("*.tlog"))
    assert len(ticks) == 1 and len(tlogs) == 1
    log = read_tick_log(ticks[0])
    assert log.ignored_bytes == 0
    frames = _tlog_frames(tlogs[0])
    ours = [f for f in frames if f[5:7] == bytes([1, 191])]
    actuator = [f for f in ours if int.from_bytes(f[7:10], "little") == 139]
    sent = int(log.records["sent"].sum())
    assert len(actuator) == 2 * sent, f"cycle {k}"
    return len(log.records), sent


def test_hundreds_of_stops_under_traffic_end_cleanly(
    controller: Any, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rng = random.Random(11)
    caplog.set_level(logging.WARNING, logger="daemon.app")
    ticks = sent = flown = 0
    for k in range(CYCLES):
        n, m = _cycle(controller, tmp_path, k, rng)
        ticks, sent, flown = ticks + n, sent + m, flown + (m > 0)
    # Stops came at every stage: before the first tick, before ACTIVE, while flying. (How many
    # cycles fly before their stop moves with the machine's load: 55 of 200 here idle, 15 on a
    # CI run beside two callgrind jobs.)
    assert 0 < flown < CYCLES and sent > 0 and ticks > sent
    print(f"{CYCLES} cycles: {ticks} ticks, {sent} set-points, {flown} cycles flew")
    assert not [r for r in caplog.records if "did not end" in r.getMessage()]


async def _until(pred: Callable[[], bool]) -> None:
    while not pred():
        await asyncio.sleep(0.01)


def test_signed_setpoints_fly_and_unsigned_forged_replayed_are_refused(
    controller: Any, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    key = bytes(range(100, 132))
    caplog.set_level(logging.WARNING, logger="daemon.app")

    async def script(s: _StandIn, d: Daemon) -> None:
        await _until(lambda: d.supervisor.mode.name == "ACTIVE")
        signed = s.setpoint(s.gcs, 0.4)
        await _until(lambda: abs(d.core.setpoint.position_ned_m[0] - 0.4) < 1e-6)
        s.setpoint(_mav((255, 190), None), 0.1)  # unsigned, from the trusted GCS id
        s.setpoint(_mav((255, 190), bytes(32), link_id=1), 0.2)  # forged: another key
        s.write(signed)  # replayed, byte for byte
        s.setpoint(_mav((77, 33), key, link_id=2), 0.3)  # signed, but not a trusted source
        s.setpoint(s.gcs, -0.4)
        await _until(lambda: abs(d.core.setpoint.position_ned_m[0] + 0.4) < 1e-6)
        await asyncio.sleep(1.2)  # the refusal report comes at most once a second

    daemon, s, _ = _live(controller, tmp_path, script, key=key)
    role = daemon.mavlink
    assert role.signing is not None
    c = role.signing.counters
    assert (c.unsigned, c.bad_signature, c.replayed) == (1, 1, 1)
    assert c.signed > 100 and c.unsigned_accepted == 0  # the whole flood came signed
    assert role.untrusted_setpoints == 1 and role.last_untrusted_source == (77, 33)
    # Everything the daemon sent was signed (pymavlink's check) and the refusals reported.
    assert s.received and all(m._signed for m in s.received)
    assert any(t.startswith("ihmpcd refused 3 unsigned/forged, 1 untrusted") for t in s.texts())
    lines = [r.getMessage() for r in caplog.records]
    assert any("1 unsigned, 1 bad signature, 1 replayed" in m for m in lines)
    assert "signed " in daemon.status_line() and "refused 1/1/1" in daemon.status_line()


def test_a_peer_without_the_key_is_refused_whole(controller: Any, tmp_path: Path) -> None:
    async def script(s: _StandIn, d: Daemon) -> None:
        await asyncio.sleep(0.5)
        s.setpoint(s.gcs, 0.4)
        await asyncio.sleep(0.1)

    daemon, _, _ = _live(controller, tmp_path, script, key=bytes(range(32)), peer_key=bytes(32))
    # A PX4 and a GCS on another key: no heartbeat, no state, no set-point is taken.
    assert daemon.supervisor.mode.name == "WAIT_LINK"
    assert daemon.estimator.latest is None and daemon.core.setpoint.position_ned_m[0] == 0.0
    c = daemon.mavlink.signing.counters if daemon.mavlink.signing else None
    assert c is not None and c.signed == 0 and c.bad_signature > 100


def test_a_full_disk_is_announced_flagged_and_summarised(controller: Any, tmp_path: Path) -> None:
    from test_recorder_faults import FaultyFile, _faulty

    files: dict[str, FaultyFile] = {}
    faulty = functools.partial(Recorder, opener=_faulty(files))

    async def script(s: _StandIn, d: Daemon) -> None:
        await _until(lambda: d.supervisor.mode.name == "ACTIVE")
        files[".ihtl"].space = files[".tlog"].space = 0  # the disk is full
        await _until(lambda: any("recording failing" in t for t in s.texts()))
        assert "RECORDING FAILING" in d.status_line()
        files[".ihtl"].space = files[".tlog"].space = None  # space is back
        await _until(lambda: any("recording recovered" in t for t in s.texts()))
        assert "RECORDING FAILING" not in d.status_line()

    daemon, _, log_dir = _live(controller, tmp_path, script, recorder=faulty)
    h = daemon.recorder.health()
    assert h.records_lost > 0 and h.recoveries == 1 and not h.failing
    assert f"records_lost {h.records_lost}" in daemon.summary()
    log = read_tick_log(next(log_dir.glob("*.ihtl")))
    # Whole records on both sides of the hole, in step: the hole is a jump in the tick index.
    assert log.gaps == 0 and log.ignored_bytes == 0
    assert len(log.records) == h.records_written
    assert int(np.count_nonzero(np.diff(log.records["tick"].astype(np.int64)) > 1)) >= 1


def _catches_sigterm(pid: int) -> bool:
    """Whether the process has a SIGTERM handler installed (Linux ``/proc``, SigCgt mask)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    return False


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_a_sigterm_during_start_up_is_a_clean_stop(tmp_path: Path) -> None:
    """A SIGTERM while the daemon imports and builds its controller (about half a second)
    used to kill it by the default action (exit −15)."""
    cmd = [
        sys.executable,
        "-m",
        "daemon",
        "--config",
        str(ROOT / "configs" / "flying_platform.toml"),
    ]
    cmd += ["--device", str(tmp_path / "no-such-pty")]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, cwd=tmp_path)
    deadline = time.monotonic() + HANG_S
    while not _catches_sigterm(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.001)
    proc.send_signal(signal.SIGTERM)  # as early as the handler is there: during the imports
    _, err = proc.communicate(timeout=HANG_S)
    assert proc.returncode == 0, err.decode()[-2000:]
    assert b"stopped during start-up" in err and b"Traceback" not in err


def test_a_px4_offboard_timeout_longer_than_the_hold_limit_is_warned(
    controller: Any, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="daemon.app")

    async def script(s: _StandIn, d: Daemon) -> None:
        s.params["COM_OF_LOSS_T"] = 1.0  # PX4's default
        await _until(lambda: any("COM_OF_LOSS_T" in t for t in s.texts()))

    _live(controller, tmp_path, script)
    lines = [r.getMessage() for r in caplog.records]
    assert any("autopilot parameters: COM_OF_LOSS_T 1" in m for m in lines)
    assert any("set COM_OF_LOSS_T <= 0.3" in m for m in lines)
