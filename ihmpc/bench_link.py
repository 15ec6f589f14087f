"""``ihmpc bench link``: the real ``ihmpcd`` under a flood of state (and other) traffic.

The bench is a stand-in PX4 on a pseudo-terminal, written with pymavlink (no daemon code): it
sends HEARTBEAT at 1 Hz and ODOMETRY at the asked rate (a vehicle hovering at the set-point,
``time_usec`` advancing with the clock), answers COMMAND_LONG with COMMAND_ACK, optionally fills
the rest of a UART's capacity with other telemetry (``--fill``: ATTITUDE, SYS_STATUS,
STATUSTEXT, PARAM_VALUE), and times every SET_ACTUATOR_CONTROL_TARGET (group 0) the daemon
sends. A pty has no baud rate, so the ODOMETRY rate is not limited by one: 1000 Hz of ODOMETRY is
about 2.6 times what a 921600-baud UART carries, a harder test than the wire allows.

Per ODOMETRY rate it reports the set-point rate seen by the autopilot, the intervals between
set-points (p1/p50/p99/max), and the daemon's own count of missed ticks (from its tick log), over
``--duration`` seconds after a warm-up.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from configs.files import vehicle_config_path

__all__ = ["LinkBenchResult", "StopBenchResult", "run_link_bench", "run_stop_bench"]

UART_BYTES_PER_S = 921_600 / 10  # 8N1
WARMUP_S = 2.0


@dataclass(frozen=True)
class LinkBenchResult:
    """One ODOMETRY rate's figures."""

    odometry_hz: float
    fill: bool
    duration_s: float
    setpoints: int
    setpoint_hz: float
    interval_ms: dict[str, float]
    missed_ticks: int
    daemon_ticks: int
    bytes_in_per_s: float
    daemon_cpu_pct: float

    def summary(self) -> dict[str, Any]:
        """The JSON form."""
        return {
            "odometry_hz": self.odometry_hz,
            "fill": self.fill,
            "duration_s": self.duration_s,
            "setpoints": self.setpoints,
            "setpoint_hz": self.setpoint_hz,
            "interval_ms": self.interval_ms,
            "missed_ticks": self.missed_ticks,
            "daemon_ticks": self.daemon_ticks,
            "bytes_to_daemon_per_s": self.bytes_in_per_s,
            "daemon_cpu_pct": self.daemon_cpu_pct,
        }


class _StandIn:
    """The PX4 end: pymavlink frames on the pty master, paced by the monotonic clock."""

    def __init__(self, fd: int, reference_ned_m: tuple[float, float, float]) -> None:
        self.fd = fd
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        self.ref = reference_ned_m
        self.setpoint_times: list[float] = []
        self.bytes_out = 0
        self._backlog = bytearray()

    def frame(self, msg: Any) -> bytes:
        out = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return out

    def send(self, frame: bytes) -> None:
        self._backlog += frame
        with contextlib.suppress(BlockingIOError):
            n = os.write(self.fd, self._backlog)
            del self._backlog[:n]
            self.bytes_out += n

    def odometry(self, t_s: float) -> bytes:
        nan21 = [math.nan] * 21
        x, y, z = self.ref
        return self.frame(
            self.mav.odometry_encode(
                int(t_s * 1e6), 1, 12, x, y, z, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, nan21, nan21
            )
        )

    def heartbeat(self) -> bytes:
        # PX4 armed (128 | custom 1) in OFFBOARD (main mode 6).
        return self.frame(self.mav.heartbeat_encode(2, 12, 129, 6 << 16, 4))

    def filler(self, k: int) -> bytes:
        m = self.mav
        kind = k % 4
        if kind == 0:
            msg = m.attitude_encode(k, 0.01, 0.02, 0.03, 0, 0, 0)
        elif kind == 1:
            msg = m.sys_status_encode(0, 0, 0, 500, 12000, -1, 80, 0, 0, 0, 0, 0, 0)
        elif kind == 2:
            msg = m.statustext_encode(6, b"filler traffic for the link bench, 50 bytes.....")
        else:
            msg = m.param_value_encode(b"MPC_XY_VEL_MAX", 12.0, 9, 900, k % 900)
        return self.frame(msg)

    def poll(self) -> None:
        try:
            data = os.read(self.fd, 65536)
        except BlockingIOError:
            return
        t = time.monotonic()
        for m in self.rx.parse_buffer(data) or []:
            kind = m.get_type()
            if kind == "SET_ACTUATOR_CONTROL_TARGET" and m.group_mlx == 0:
                self.setpoint_times.append(t)
            elif kind == "COMMAND_LONG":
                self.send(self.frame(self.mav.command_ack_encode(m.command, 0)))


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far, s (Linux ``/proc``; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Flood:
    """The stand-in's sending schedule: HEARTBEAT 1 Hz, ODOMETRY at ``odometry_hz``, filler."""

    def __init__(self, stand_in: _StandIn, odometry_hz: float, *, fill: bool) -> None:
        self.s = stand_in
        self.period = 1.0 / odometry_hz
        self.fill_bytes_per_s = (
            max(0.0, UART_BYTES_PER_S - odometry_hz * 244) if fill else 0.0  # 244 B an ODOMETRY
        )
        now = time.monotonic()
        self.next_odo = self.next_hb = self.last = now
        self.budget = 0.0
        self.k = 0

    def step(self) -> None:
        """Send what is due, read what came, sleep until the next send (at most 1 ms)."""
        s, now = self.s, time.monotonic()
        if now >= self.next_hb:
            s.send(s.heartbeat())
            self.next_hb += 1.0
        if now >= self.next_odo:
            s.send(s.odometry(now))
            self.next_odo += self.period
            if self.next_odo < now - 10 * self.period:  # the bench itself fell behind: no burst
                self.next_odo = now + self.period
        if self.fill_bytes_per_s:  # what ODOMETRY leaves of a 921600-baud UART's capacity
            self.budget += self.fill_bytes_per_s * (now - self.last)
            self.last = now
            while self.budget > 60:
                f = s.filler(self.k)
                self.k += 1
                self.budget -= len(f)
                s.send(f)
        s.poll()
        sleep = min(self.next_odo, self.next_hb) - time.monotonic()
        time.sleep(max(0.0, min(sleep, 1e-3)))


class _Rig:
    """A pty pair, the daemon's config and command, and the stand-in on the master."""

    def __init__(self, workdir: Path, name: str, odometry_hz: float, python: str) -> None:
        from ihmpc.fly import write_toml

        doc = tomllib.loads(vehicle_config_path().read_text())
        ref = tuple(doc.get("reference", {}).get("position_ned_m", (0.0, 0.0, -1.5)))
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.link = workdir / f"pty-{name}"
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()
        self.link.symlink_to(os.ttyname(self.slave))
        self.logs = workdir / f"logs-{name}"
        self.logs.mkdir(exist_ok=True)
        doc.setdefault("mavlink", {}).update({"stream_rate_hz": float(odometry_hz)})
        cfg = write_toml(doc, workdir / f"ihmpcd-{name}.toml")
        self.cmd = [python, "-m", "daemon", "--config", str(cfg), "--device", str(self.link)]
        self.cmd += ["--log-dir", str(self.logs), "--log-level", "WARNING"]
        self.stand_in = _StandIn(self.master, (float(ref[0]), float(ref[1]), float(ref[2])))

    def start(self) -> subprocess.Popen[bytes]:
        with (self.logs / "ihmpcd.log").open("ab") as err:
            return subprocess.Popen(self.cmd, stderr=err, stdout=subprocess.DEVNULL)

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)
        self.link.unlink()


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _run_one(
    odometry_hz: float, *, duration_s: float, fill: bool, workdir: Path, python: str
) -> LinkBenchResult:
    rig = _Rig(workdir, f"{odometry_hz:g}{'-fill' if fill else ''}", odometry_hz, python)
    stand_in = rig.stand_in
    proc = rig.start()
    try:
        flood = _Flood(stand_in, odometry_hz, fill=fill)
        t_start_count = time.monotonic() + WARMUP_S
        end = t_start_count + duration_s
        while time.monotonic() < t_start_count:
            flood.step()
        bytes_at_start = stand_in.bytes_out
        cpu_start = _cpu_s(proc.pid)
        while time.monotonic() < end:
            flood.step()
        bytes_window = stand_in.bytes_out - bytes_at_start
        cpu_pct = 100.0 * (_cpu_s(proc.pid) - cpu_start) / duration_s
    finally:
        _stop(proc)
        rig.close()
    times = np.array([t for t in stand_in.setpoint_times if t_start_count <= t < end])
    intervals = np.diff(times) * 1e3 if times.size > 1 else np.array([math.nan])
    missed, ticks = _daemon_ticks(rig.logs, t_start_count, end)
    return LinkBenchResult(
        odometry_hz=odometry_hz,
        fill=fill,
        duration_s=duration_s,
        setpoints=int(times.size),
        setpoint_hz=times.size / duration_s,
        interval_ms={
            "min": float(np.min(intervals)),
            "p1": float(np.percentile(intervals, 1)),
            "p50": float(np.percentile(intervals, 50)),
            "p99": float(np.percentile(intervals, 99)),
            "max": float(np.max(intervals)),
        },
        missed_ticks=missed,
        daemon_ticks=ticks,
        bytes_in_per_s=bytes_window / duration_s,
        daemon_cpu_pct=cpu_pct,
    )


@dataclass(frozen=True)
class StopBenchResult:
    """SIGTERM to exit of the real daemon under a flood, over many cycles."""

    cycles: int
    stop_ms: dict[str, float]
    over_1_s: int
    bad_exits: int
    unreadable_logs: int
    bad_exit_details: tuple[str, ...] = ()
    """Per bad exit: the exit status and the last line of its stderr."""
    killed_before_handler: int = 0
    """SIGTERMs that came before the interpreter had run the daemon's first lines (its handler
    is the first thing it installs): the default action ended it, nothing was open yet, and
    systemd counts a SIGTERM death as a clean stop. Not bad exits."""

    def summary(self) -> dict[str, Any]:
        """The JSON form."""
        return {
            "cycles": self.cycles,
            "stop_ms": self.stop_ms,
            "over_1_s": self.over_1_s,
            "bad_exits": self.bad_exits,
            "unreadable_logs": self.unreadable_logs,
            "bad_exit_details": list(self.bad_exit_details),
            "killed_before_handler": self.killed_before_handler,
        }


def run_stop_bench(
    cycles: int, *, odometry_hz: float = 1000.0, seed: int = 0, python: str = sys.executable
) -> StopBenchResult:
    """Start ``ihmpcd``, flood it, SIGTERM it at a random moment (0.05–3 s after start: while it
    starts up, before the link is up, waiting for the state, flying), time until it exited;
    ``cycles`` times.

    Each cycle's tick log must read whole (no ignored tail, no gap); a non-zero exit or a
    stop that needed SIGKILL (10 s) is a bad exit.
    """
    from daemon.ticklog import read_tick_log

    rng = np.random.default_rng(seed)
    stops: list[float] = []
    details: list[str] = []
    unreadable = early = 0
    with tempfile.TemporaryDirectory(prefix="ihmpc-bench-stop-") as tmp:
        for k in range(cycles):
            rig = _Rig(Path(tmp), f"stop{k}", odometry_hz, python)
            proc = rig.start()
            try:
                flood = _Flood(rig.stand_in, odometry_hz, fill=False)
                until = time.monotonic() + float(rng.uniform(0.05, 3.0))
                while time.monotonic() < until:
                    flood.step()
                t0 = time.monotonic()
                proc.send_signal(signal.SIGTERM)
                while proc.poll() is None and time.monotonic() - t0 < 10.0:
                    flood.step()  # the flood goes on while it stops
                stops.append(time.monotonic() - t0)
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                if proc.returncode != 0:
                    err = (rig.logs / "ihmpcd.log").read_text(errors="replace").splitlines()
                    if proc.returncode == -signal.SIGTERM and not err:
                        early += 1
                    else:
                        details.append(f"exit {proc.returncode}: {err[-1] if err else ''}")
            finally:
                rig.close()
            for path in rig.logs.glob("*.ihtl"):
                log = read_tick_log(path)
                unreadable += bool(log.ignored_bytes or log.gaps)
    ms = np.array(stops) * 1e3
    return StopBenchResult(
        cycles=cycles,
        stop_ms={
            "p50": float(np.percentile(ms, 50)),
            "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max()),
        },
        over_1_s=int((ms > 1000.0).sum()),
        bad_exits=len(details),
        unreadable_logs=unreadable,
        bad_exit_details=tuple(details),
        killed_before_handler=early,
    )


def _daemon_ticks(logs: Path, t0: float, t1: float) -> tuple[int, int]:
    """Missed ticks and ticks in ``[t0, t1)`` (monotonic s, the same clock) from the tick log."""
    from daemon.ticklog import read_tick_log

    paths = sorted(logs.glob("*.ihtl"))
    if not paths:
        return -1, 0
    rec = read_tick_log(paths[-1]).records
    window = rec[(rec["t_s"] >= t0) & (rec["t_s"] < t1)]
    return int(window["missed"].sum()), int(window.size)


def run_link_bench(
    rates_hz: list[float], *, duration_s: float = 10.0, fill: bool = False
) -> list[LinkBenchResult]:
    """Run the daemon against the stand-in at each ODOMETRY rate (one daemon per rate).

    Parameters
    ----------
    rates_hz : list of float
        ODOMETRY rates, Hz.
    duration_s : float
        Measured time per rate after a 2 s warm-up, s.
    fill : bool
        Also fill the rest of a 921600-baud UART with other telemetry.
    """
    with tempfile.TemporaryDirectory(prefix="ihmpc-bench-link-") as tmp:
        return [
            _run_one(r, duration_s=duration_s, fill=fill, workdir=Path(tmp), python=sys.executable)
            for r in rates_hz
        ]
