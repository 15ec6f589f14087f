"""The daemon's tick in-process over recorded frames: the rig of ``instructions_daemon.py``.

A full daemon tick is what ``ihmpcd`` does between two states: the transport's read callback
with the bytes the autopilot sent (framing, CRC, decoding, the state estimator, the .tlog
record, the ticker told), then the control loop's tick (supervisor, controller, actuator map,
setpoint encoding and write, tick-log row). This module replays a recorded flight through the
daemon's own objects, built as ``ihmpcd`` builds them (:class:`daemon.app.Daemon`, real time:
the deadline scheduler's wiring, not lockstep), so that one call of :meth:`DaemonRig.tick` is
one tick and nothing else.

* **The frames** are a lockstep loopback flight's (``ihmpc fly --lockstep``, :func:`record`):
  its ``.tlog`` holds every frame the daemon received, byte for byte. :func:`load_ticks` cuts
  the received frames into ticks, each the frames since the previous autopilot ODOMETRY up to
  and including the next one (as in real time, where that ODOMETRY releases its tick).
* **The clock** is the recording's: a tick's frames are received at its ODOMETRY's
  ``time_usec`` (plus a constant), and the tick starts :data:`RELEASE_S` later. The wall clock
  would not do: under callgrind a tick lasts ~50 ms of wall time, and the estimator would take
  the autopilot's 10 ms steps for a clock jump.
* **The link** is the daemon's :class:`daemon.transport.SerialTransport` with ``/dev/null`` as
  its descriptor (its write path runs; the asyncio reader and reconnect do not); the recorder
  writes a tick log, events and .tlog into a temporary folder.

What a tick does not include, and why: the asyncio loop's wake-ups (``select``, the control
task's resumption) and the scheduler's ``wait``; the recorder's hand-off every
``flush_period_s`` and its writer thread (:meth:`DaemonRig.flush`, called between ticks, waits
for the thread, so that none of its work lands in a measured tick); the 1 Hz background tasks
(heartbeat, TIMESYNC requests, status line).

Usage, natively (a profile of the daemon's own Python, not instructions)::

    .venv/bin/python benchmarks/daemon_ticks.py --scenario hover --ticks 300 [--profile]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import logging
import math
import os
import struct
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

logger = logging.getLogger(__name__)

SCENARIO_FILES = {"goto": ROOT / "benchmarks" / "scenarios" / "goto.toml"}
"""Flights that are not a SITL scenario name: ``goto`` is the bench's first step, flown as a
scenario file (no daemon flight of the bench's whole ``goto`` exists)."""
DURATIONS_S = {"hover": 5.0, "setpoint_shift": 5.0, "goto": 8.0}
"""Scenario time flown by :func:`record`, s (the named scenarios' own length; goto's file)."""
RELEASE_S = 0.0002
"""A tick starts this long after its ODOMETRY was received (the release by a state), s."""
T0_S = 1000.0
"""Monotonic time of autopilot time 0 in the replay, s."""
FLUSH_TICKS = 20
"""Ticks between recorder hand-offs (``[recording] flush_period_s`` = 0.2 s at 100 Hz)."""

_MSG_ODOMETRY = 331
_COMPANION_COMPONENT = 191


@dataclass(frozen=True, slots=True)
class TickInput:
    """One tick's input.

    Attributes
    ----------
    data : bytes
        The frames received since the previous tick, as they came over the link.
    frames : int
        How many.
    t_rx_s : float
        Receive time (the replay's monotonic clock), s.
    scenario_t_s : float
        Scenario time of the tick's ODOMETRY, s (negative before OFFBOARD engaged).
    """

    data: bytes
    frames: int
    t_rx_s: float
    scenario_t_s: float


def flight_spec(scenario: str, config: Path, duration_s: float | None = None) -> Any:
    """The ``ihmpc fly`` flight that records ``scenario`` (lockstep, seed 0)."""
    from ihmpc.fly import FlightSpec

    name = str(SCENARIO_FILES.get(scenario, scenario))
    return FlightSpec(
        name,
        lockstep=True,
        duration_s=DURATIONS_S.get(scenario) if duration_s is None else duration_s,
        seed=0,
        config=config,
    )


def record(scenario: str, config: Path, out_dir: Path, duration_s: float | None = None) -> Path:
    """Fly ``scenario`` with ``ihmpc fly --lockstep`` (SITL and ``ihmpcd`` as two processes);
    returns the log folder (``out_dir``).

    Raises
    ------
    ihmpc.fly.FlightError
        The flight failed.
    """
    from ihmpc.fly import fly

    fly(flight_spec(scenario, config, duration_s), out_dir)
    return out_dir


def _tlog_items(path: Path) -> Iterator[bytes]:
    """The frames of a .tlog, undecoded (8-byte time stamp, then the frame, repeated)."""
    data = path.read_bytes()
    i = 0
    while i + 11 <= len(data):
        stx, plen, flags = data[i + 8], data[i + 9], data[i + 10]
        if stx == 0xFD:
            n = 12 + plen + (13 if flags & 1 else 0)
        elif stx == 0xFE:
            n = 8 + plen
        else:
            raise ValueError(f"{path}: no frame start at byte {i + 8}")
        yield data[i + 8 : i + 8 + n]
        i += 8 + n


def _engaged_sim_s(log_dir: Path) -> float:
    """Sim time at which OFFBOARD engaged (the SITL's ``events.csv``), s."""
    with (log_dir / "events.csv").open(newline="") as f:
        for row in csv.DictReader(f):
            if row["event"] == "offboard_engaged":
                return float(row["t_s"])
    raise ValueError(f"{log_dir}: events.csv has no offboard_engaged")


def load_ticks(log_dir: Path, *, autopilot: tuple[int, int] = (1, 1)) -> list[TickInput]:
    """The ticks of a recorded flight: the frames the daemon received, cut at each autopilot
    ODOMETRY (frames after the last one are dropped)."""
    tlog = next(iter(sorted(log_dir.glob("*.tlog"))), None)
    if tlog is None:
        raise ValueError(f"{log_dir}: no .tlog")
    engaged_s = _engaged_sim_s(log_dir)
    ticks: list[TickInput] = []
    pending: list[bytes] = []
    for frame in _tlog_items(tlog):
        v2 = frame[0] == 0xFD
        src = (frame[5], frame[6]) if v2 else (frame[3], frame[4])
        if src[1] == _COMPANION_COMPONENT and src[0] == autopilot[0]:
            continue  # sent by the daemon
        pending.append(frame)
        msgid = frame[7] | frame[8] << 8 | frame[9] << 16 if v2 else frame[5]
        if msgid == _MSG_ODOMETRY and src == autopilot:
            padded = frame[10 : 10 + frame[1]] + bytes(8)  # MAVLink 2 trims trailing zeros
            (time_usec,) = struct.unpack_from("<Q", padded)
            t_s = time_usec * 1e-6
            ticks.append(TickInput(b"".join(pending), len(pending), T0_S + t_s, t_s - engaged_s))
            pending = []
    return ticks


def daemon_config(config: Path, log_dir: Path) -> Any:
    """The flight's daemon configuration for the rig: real time (not lockstep), recording into
    ``log_dir``, the controller's time budget off (a tick under callgrind lasts ~100 times
    its native time: a budget would cut iterations the native tick runs)."""
    from daemon.config import load_config

    cfg = load_config(config).with_overrides(
        link={"device": os.devnull},
        recording={"log_dir": str(log_dir)},
        loop={"lockstep": False},
    )
    return dataclasses.replace(cfg, controller={**cfg.controller, "time_budget_s": 0.0})


class DaemonRig:
    """``ihmpcd``'s objects, ticked by hand (see the module docstring).

    Parameters
    ----------
    config : Path
        Vehicle and daemon TOML (the flight's ``ihmpcd.toml``, or the vehicle file).
    log_dir : Path
        Where the recorder writes.
    """

    def __init__(self, config: Path, log_dir: Path) -> None:
        from daemon.__main__ import load_controller
        from daemon.actuators import ActuatorMap
        from daemon.app import Daemon
        from daemon.notify import Notifier

        cfg = daemon_config(config, log_dir)
        self.controller = load_controller(cfg)
        self._now_s = 0.0
        self.daemon = Daemon(
            cfg,
            controller=self.controller,
            actuators=ActuatorMap.for_model(self.controller.model),
            notifier=Notifier.from_env({}),
            clock=self._clock,
        )
        # A multirotor waits for the autopilot's CA_ROTOR_* (the parameter task's, not the
        # tick's): the recorded flight read them; the rig has no parameter task.
        self.daemon.core.inhibited = None
        self._null_fd = os.open(os.devnull, os.O_WRONLY)
        transport = self.daemon.transport
        transport._fd = self._null_fd  # the write path of an open device; no reader, no loop
        self.ticks = 0

    def _clock(self) -> float:
        return self._now_s

    def tick(self, item: TickInput) -> None:
        """One tick: the read callback with ``item``'s frames, then the control loop's tick."""
        from daemon.scheduler import TickTiming

        self._now_s = item.t_rx_s
        self.daemon.mavlink.feed(item.data, item.t_rx_s)
        start_s = self._now_s = item.t_rx_s + RELEASE_S
        self.daemon.loop.tick(TickTiming(self.ticks, start_s, start_s, 0.0, 0))
        self.ticks += 1

    def last_row(self) -> Any:
        """The tick-log row of the last tick (a copy)."""
        return self.daemon.recorder.last_row()

    def flush(self) -> None:
        """The recorder's hand-off, and a wait for its writer thread (between ticks)."""
        self.daemon.recorder.flush()
        self.daemon.recorder.wait_written()

    def close(self) -> None:
        """Close the recorder and the descriptor."""
        self.daemon.recorder.close()
        os.close(self._null_fd)
        self.daemon.transport._fd = -1


@contextlib.contextmanager
def recorded(scenario: str, config: Path, duration_s: float | None = None) -> Iterator[Path]:
    """A temporary log folder holding a fresh recording of ``scenario``."""
    with tempfile.TemporaryDirectory(prefix=f"ihmpc-rec-{scenario}-") as name:
        yield record(scenario, config, Path(name), duration_s)


def _default_config() -> Path:
    from configs.files import vehicle_config_path

    return Path(vehicle_config_path())


def main(argv: Sequence[str] | None = None) -> int:
    """Replay a fresh recording natively: wall time per tick, or a cProfile of the ticks."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--scenario", default="hover", choices=sorted(DURATIONS_S))
    parser.add_argument("--config", type=Path, default=None)
    parser.add_argument("--ticks", type=int, default=300, help="scenario ticks replayed")
    parser.add_argument("--profile", action="store_true", help="cProfile the ticks")
    parser.add_argument("--recording", type=Path, default=None, help="an existing log folder")
    args = parser.parse_args(argv)
    config = (args.config or _default_config()).resolve()
    with contextlib.ExitStack() as stack:
        log_dir = args.recording or stack.enter_context(recorded(args.scenario, config))
        ticks = load_ticks(log_dir)
        out = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ihmpc-rig-")))
        rig = DaemonRig(config, out)
        stack.callback(rig.close)
        warm = [t for t in ticks if t.scenario_t_s < 0.0]
        run = [t for t in ticks if t.scenario_t_s >= 0.0][: args.ticks]
        for k, item in enumerate(warm):
            rig.tick(item)
            if k % FLUSH_TICKS == FLUSH_TICKS - 1:
                rig.flush()
        profiler = None
        if args.profile:
            import cProfile

            profiler = cProfile.Profile()
        walls: list[float] = []
        for k, item in enumerate(run):
            t0 = time.perf_counter()
            if profiler is not None:
                profiler.enable()
            rig.tick(item)
            if profiler is not None:
                profiler.disable()
            walls.append(time.perf_counter() - t0)
            if k % FLUSH_TICKS == FLUSH_TICKS - 1:
                rig.flush()
        walls.sort()
        mode = rig.daemon.supervisor.mode.name
        print(
            f"{args.scenario}: {len(run)} ticks after {len(warm)} warm-up, mode {mode},"
            f" wall p50 {walls[len(walls) // 2] * 1e3:.3f} ms,"
            f" max {walls[-1] * 1e3:.3f} ms (natively, this machine's load included)"
        )
        if profiler is not None:
            import pstats

            pstats.Stats(profiler).sort_stats("tottime").print_stats(40)
    return 0 if math.isfinite(rig.daemon.loop.last_tick_s) else 1


if __name__ == "__main__":
    sys.exit(main())
