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

__all__ = ["LinkBenchResult", "run_link_bench"]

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


def _run_one(
    odometry_hz: float, *, duration_s: float, fill: bool, workdir: Path, python: str
) -> LinkBenchResult:
    doc = tomllib.loads(vehicle_config_path().read_text())
    ref = tuple(doc.get("reference", {}).get("position_ned_m", (0.0, 0.0, -1.5)))
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    os.set_blocking(master, False)
    link = workdir / f"pty-{odometry_hz:g}"
    with contextlib.suppress(FileNotFoundError):
        link.unlink()
    link.symlink_to(os.ttyname(slave))
    logs = workdir / f"logs-{odometry_hz:g}{'-fill' if fill else ''}"
    logs.mkdir(exist_ok=True)
    doc.setdefault("mavlink", {}).update({"stream_rate_hz": float(odometry_hz)})
    doc.setdefault("recording", {}).update({"tlog": False})
    from ihmpc.fly import write_toml

    cfg = write_toml(doc, workdir / f"ihmpcd-{odometry_hz:g}.toml")
    cmd = [python, "-m", "daemon", "--config", str(cfg), "--device", str(link)]
    cmd += ["--log-dir", str(logs), "--log-level", "WARNING"]
    stand_in = _StandIn(master, (float(ref[0]), float(ref[1]), float(ref[2])))
    err = (logs / "ihmpcd.log").open("wb")
    proc = subprocess.Popen(cmd, stderr=err, stdout=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        period = 1.0 / odometry_hz
        next_odo = t0
        next_hb = t0
        fill_budget = 0.0
        fill_bytes_per_s = max(0.0, UART_BYTES_PER_S - odometry_hz * 244)  # 244 B an ODOMETRY
        last = t0
        cpu_start = math.nan
        k = 0
        end = t0 + WARMUP_S + duration_s
        t_start_count = t0 + WARMUP_S
        bytes_at_start = 0
        while True:
            now = time.monotonic()
            if now >= end:
                break
            if now >= next_hb:
                stand_in.send(stand_in.heartbeat())
                next_hb += 1.0
            if now >= next_odo:
                stand_in.send(stand_in.odometry(now))
                next_odo += period
                if next_odo < now - 10 * period:  # the bench itself fell behind: no burst
                    next_odo = now + period
            if fill:  # what ODOMETRY leaves of a 921600-baud UART's capacity
                fill_budget += fill_bytes_per_s * (now - last)
                last = now
                while fill_budget > 60:
                    f = stand_in.filler(k)
                    k += 1
                    fill_budget -= len(f)
                    stand_in.send(f)
            if bytes_at_start == 0 and now >= t_start_count:
                bytes_at_start = stand_in.bytes_out
                cpu_start = _cpu_s(proc.pid)
            stand_in.poll()
            sleep = min(next_odo, next_hb) - time.monotonic()
            time.sleep(max(0.0, min(sleep, 1e-3)))
        bytes_window = stand_in.bytes_out - bytes_at_start
        cpu_pct = 100.0 * (_cpu_s(proc.pid) - cpu_start) / duration_s
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        err.close()
        os.close(master)
        os.close(slave)
        link.unlink()
    times = np.array([t for t in stand_in.setpoint_times if t_start_count <= t < end])
    intervals = np.diff(times) * 1e3 if times.size > 1 else np.array([math.nan])
    missed, ticks = _daemon_ticks(logs, t_start_count, end)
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


def _daemon_ticks(logs: Path, t0: float, t1: float) -> tuple[int, int]:
    """Missed ticks and ticks in ``[t0, t1)`` (monotonic s, the same clock) from the tick log."""
    from daemon.recorder import read_tick_log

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
