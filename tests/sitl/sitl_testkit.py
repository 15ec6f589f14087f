"""Helpers for the SITL tests: start ``python -m sitl`` on a pty, and a scripted companion.

The companion speaks only serial MAVLink through pymavlink's ``mavutil`` (as the daemon will),
flies the emulated PX4's own LQR on the ODOMETRY it receives, and is deterministic: it acts on
each new ODOMETRY (by ``time_usec``) and nothing else, so lockstep runs repeat.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import serial
from numpy.typing import NDArray
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from mpc.models.actuator_controls import encode_controls
from mpc.models.flying_platform import FlyingPlatform
from sitl.geometry import quaternion_to_euler, rotation_ned_from_frd
from sitl.hold import HoldController

REPO = Path(__file__).resolve().parents[2]


class SitlProcess:
    """``python -m sitl`` as a subprocess; waits for its startup line."""

    def __init__(self, link: Path, *args: str, log_dir: Path | None = None) -> None:
        cmd = [sys.executable, "-m", "sitl", "--link", str(link), *args]
        if log_dir is not None:
            cmd += ["--log-dir", str(log_dir)]
        self.link = link
        self.proc = subprocess.Popen(
            cmd,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        assert self.proc.stdout is not None
        self.startup_line = self.proc.stdout.readline()
        if not self.startup_line.startswith("ihmpc-sitl: link"):
            self.kill()
            raise RuntimeError(f"SITL did not start: {self.startup_line!r} {self.stderr()}")

    def alive(self) -> bool:
        """True while the process runs."""
        return self.proc.poll() is None

    def wait(self, timeout_s: float) -> int:
        """Wait for exit; return the status."""
        return self.proc.wait(timeout=timeout_s)

    def stderr(self) -> str:
        """Its stderr (only after it exited)."""
        if self.proc.poll() is None or self.proc.stderr is None:
            return ""
        return self.proc.stderr.read()

    def kill(self) -> None:
        """Terminate (then kill) the process."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


def odometry_state(msg: mavlink2.MAVLink_odometry_message) -> NDArray[np.float64]:
    """12-state from an ODOMETRY (velocity rotated from body FRD to NED)."""
    euler = quaternion_to_euler(np.array(msg.q, dtype=float))
    vel_frd = np.array([msg.vx, msg.vy, msg.vz])
    vel_ned = rotation_ned_from_frd(*(float(a) for a in euler)) @ vel_frd
    return np.concatenate(
        [[msg.x, msg.y, msg.z], vel_ned, euler, [msg.rollspeed, msg.pitchspeed, msg.yawspeed]]
    )


@dataclass
class FlightLog:
    """What the companion saw."""

    ticks: int = 0
    acks: list[tuple[int, int]] = field(default_factory=list)  # (command, result)
    statustexts: list[str] = field(default_factory=list)
    heartbeat_modes: list[tuple[int, int]] = field(default_factory=list)  # (custom, base)
    counts: dict[str, int] = field(default_factory=dict)
    link_closed: bool = False
    # SET_POSITION_TARGET_LOCAL_NED from the ground station: (time_boot_ms, (x, y, z, yaw)).
    setpoints: list[tuple[int, tuple[float, float, float, float]]] = field(default_factory=list)


class Companion:
    """A scripted companion computer on the SITL's pty."""

    def __init__(self, link: Path, *, baud: int = 921600) -> None:
        self.conn = mavutil.mavlink_connection(
            str(link), baud=baud, source_system=1, source_component=191
        )
        self.model = FlyingPlatform()
        self.hold = HoldController(self.model)
        self.reference_ned_m = np.array([0.0, 0.0, -1.5])
        self.log = FlightLog()
        self._last_odometry_us = -1

    def close(self) -> None:
        """Close the port."""
        self.conn.close()

    def command(self, command: int, *params: float) -> None:
        """Send COMMAND_LONG to the PX4 (system 1, component 1)."""
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.conn.mav.command_long_send(1, 1, command, 0, *p)

    def request_rate(self, message_id: int, rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL."""
        self.command(511, float(message_id), 1e6 / rate_hz)

    def send_controls(self, group0: NDArray[np.float64], group1: NDArray[np.float64]) -> None:
        """Both SET_ACTUATOR_CONTROL_TARGET groups."""
        for group, controls in ((0, group0), (1, group1)):
            self.conn.mav.set_actuator_control_target_send(
                0, group, 1, 1, [float(c) for c in controls]
            )

    def controls_for(self, state: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """Hold the reference with the LQR; encode as the two groups."""
        fan, flap = self.hold.actuators(state, self.reference_ned_m, np.zeros(3), 0.0)
        p = self.model.params
        return encode_controls(
            fan, flap, max_thrust_n=p.max_fan_thrust_n, max_flap_rad=p.flap_limit_rad
        )

    def _record(self, msg: mavlink2.MAVLink_message) -> None:
        kind = msg.get_type()
        self.log.counts[kind] = self.log.counts.get(kind, 0) + 1
        if kind == "COMMAND_ACK":
            self.log.acks.append((msg.command, msg.result))
        elif kind == "STATUSTEXT":
            self.log.statustexts.append(msg.text)
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.log.heartbeat_modes.append((msg.custom_mode, msg.base_mode))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.reference_ned_m = np.array([msg.x, msg.y, msg.z])
            if msg.get_srcSystem() == 255:
                self.log.setpoints.append((msg.time_boot_ms, (msg.x, msg.y, msg.z, msg.yaw)))

    def fly(
        self,
        *,
        ticks: int,
        engage_at_ticks: tuple[int, ...] = (),
        silent_from_tick: int | None = None,
        wall_timeout_s: float = 30.0,
        nan_every: int = 0,
    ) -> FlightLog:
        """Answer ``ticks`` new ODOMETRY messages with setpoints.

        Parameters
        ----------
        ticks : int
            New ODOMETRY messages to act on (or to wait for, once silent).
        engage_at_ticks : tuple of int
            Send DO_SET_MODE OFFBOARD at these ticks (before that tick's setpoints).
        silent_from_tick : int or None
            Stop sending setpoints from this tick on (offboard loss).
        wall_timeout_s : float
            Give up after this long.
        nan_every : int
            Every n-th tick, send controls full of NaN first (they must be ignored).
        """
        deadline = time.monotonic() + wall_timeout_s
        while self.log.ticks < ticks and time.monotonic() < deadline:
            msg = self._recv(0.2)
            if self.log.link_closed:
                break
            if msg is None:
                continue
            self._record(msg)
            if msg.get_type() != "ODOMETRY" or msg.time_usec <= self._last_odometry_us:
                continue
            self._last_odometry_us = msg.time_usec
            tick = self.log.ticks
            self.log.ticks += 1
            if tick in engage_at_ticks:
                self.command(176, 1.0, 6.0)
            if silent_from_tick is not None and tick >= silent_from_tick:
                continue
            if nan_every and tick % nan_every == 0:
                self.send_controls(np.full(8, np.nan), np.full(8, np.nan))
            self.send_controls(*self.controls_for(odometry_state(msg)))
        return self.log

    def drain(self, seconds: float) -> FlightLog:
        """Read (and record) everything for ``seconds``."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not self.log.link_closed:
            msg = self._recv(0.05)
            if msg is not None:
                self._record(msg)
        return self.log

    def _recv(self, timeout_s: float) -> mavlink2.MAVLink_message | None:
        try:
            msg: mavlink2.MAVLink_message | None = self.conn.recv_match(
                blocking=True, timeout=timeout_s
            )
        except serial.SerialException:  # the SITL exited: its pty is gone
            self.log.link_closed = True
            return None
        return msg
