"""``ihmpc-sitl --ulog FLIGHT.ulg``: a real PX4 flight's estimate streamed as the autopilot would.

:class:`LogPlayer` takes the place of :class:`sitl.sim.Simulation` under the same clocks
(sitl/clock.py: real time or lockstep) and plays a :class:`sitl.ulog_flight.Flight` open loop:
the vehicle does not respond to what the companion commands (those are recorded).

What goes out, on the control period's grid ``t_k = t_0 + k·T`` (``T`` = 10 ms, ``t_0`` the first
state of the log), in the log's own time (``time_usec`` = ``t_k``, µs since the PX4's boot):

* ODOMETRY (frame LOCAL_NED, velocity in LOCAL_NED, body rates) at every ``t_k`` the log's state
  covers: the two states around ``t_k`` interpolated — linearly (position, velocity, rates),
  normalised-linearly with the shorter arc (attitude) — so a log written at 10–50 Hz (PX4's
  logger profiles) streams at 100 Hz as the estimator behind it did. Never across a reset: from
  the last state before it until the first after, the earlier state is held, so the step lands
  at the reset's own time with ``reset_counter`` changed (what PX4's ODOMETRY carries). Never in
  a gap (two states further apart than the gap threshold): nothing is sent, so the companion
  sees the state go stale exactly as on a link that lost it.
* HEARTBEAT at 1 Hz with the flight's mode (``vehicle_status``: ``nav_state`` →
  ``custom_mode``, armed flag), except in a gap in which no topic at all was logged (``silent``):
  the autopilot said nothing then either, and the companion sees the link go down.
* SET_POSITION_TARGET_LOCAL_NED from the ground station (255/190) every ``setpoint_period_s``:
  the flight's set-point at ``t_k`` (:mod:`sitl.ulog_flight`: its own, or the position some
  seconds earlier).

Positions, set-points included, are shifted by ``origin_shift_ned_m`` (``--ulog-origin first``:
the first state's north/east moved onto the companion's reference position, so that a flight
far from the estimator's origin lies inside the companion's set-point box; a translation does
not change the dynamics). What the companion sends is answered as the SITL's PX4 does
(:class:`sitl.px4.Px4Emulator`: parameters, stream requests, TIMESYNC, the lockstep handshake),
except that commands which would change the flight (mode, arming, navigation) are denied: a log
cannot be flown differently. The parameters served are the flight's own (the log's, at its start;
a PX4 ≥ 1.14 log has its ``CA_ROTOR*``, which the daemon checks), else the SITL's PX4 table.

Logs (``--log-dir``): ``ulog_replay.csv``, one row per period (what was sent, the companion's
last controls); ``ulog_events.csv`` (gaps, resets, modes, set-points); ``ulog_flight.txt`` (the
flight's summary, :meth:`sitl.ulog_flight.Flight.summary`).
"""

from __future__ import annotations

import collections
import logging
import math
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2

from sitl.codec import MavlinkCodec
from sitl.config import SitlConfig
from sitl.link import LinkStats, uarts
from sitl.modes import FlightMode
from sitl.params import PARAM_VALUE_FRAME_BYTES, ParamServer, ParamSpec, ParamType
from sitl.px4 import RESULT_DENIED, Px4Emulator
from sitl.sim import (
    GCS_COMPONENT_ID,
    GCS_SYSTEM_ID,
    PX4_COMPONENT_ID,
    PX4_SYSTEM_ID,
    position_target,
)
from sitl.telemetry import autopilot_version
from sitl.ulog_flight import Flight, load_flight, px4_custom_mode

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

HEARTBEAT_PERIOD_S = 1.0
#: Commands a log cannot obey: they would change the flight that was flown.
_DENIED_COMMANDS = frozenset(
    int(getattr(mavlink2, name))
    for name in (
        "MAV_CMD_COMPONENT_ARM_DISARM", "MAV_CMD_DO_SET_MODE", "MAV_CMD_NAV_TAKEOFF",
        "MAV_CMD_NAV_LAND", "MAV_CMD_NAV_RETURN_TO_LAUNCH", "MAV_CMD_NAV_LOITER_UNLIM",
        "MAV_CMD_DO_REPOSITION", "MAV_CMD_MISSION_START", "MAV_CMD_DO_FLIGHTTERMINATION",
    )
)  # fmt: skip
_NAV_STATE_NAMES = {
    0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO_MISSION", 4: "AUTO_LOITER", 5: "AUTO_RTL",
    10: "ACRO", 12: "DESCEND", 13: "TERMINATION", 14: "OFFBOARD", 15: "STAB", 17: "AUTO_TAKEOFF",
    18: "AUTO_LAND", 19: "AUTO_FOLLOW_TARGET", 20: "AUTO_PRECLAND", 21: "ORBIT",
}  # fmt: skip
REPLAY_COLUMNS = (
    "t_s", "log_time_us", "state_sent", "heartbeat", "nav_state", "armed", "reset_counter",
    "x_m", "y_m", "z_m", "setpoint_x_m", "setpoint_y_m", "setpoint_z_m",
    *(f"control_{i}" for i in range(16)),
)  # fmt: skip


def load_for_replay(path: str | Path, *, setpoint_lag_s: float = 2.0) -> Flight:
    """The flight as the player plays it: its gap threshold fitted to the log's rate.

    A log written slower than the control rate (PX4's logger profiles: 10–50 Hz) has a state
    every few periods; only a pause well beyond its own rhythm is a gap: the threshold is the
    larger of the default (50 ms) and 3 median state intervals (:attr:`Flight.gap_threshold_s`).

    Raises
    ------
    sitl.ulog_flight.UlogError
        One line: an unreadable log, missing topics.
    """
    flight = load_flight(path, setpoint_lag_s=setpoint_lag_s)
    median_s = float(np.median(np.diff(flight.time_us))) * 1e-6 if flight.n_states > 1 else 0.0
    if 3.0 * median_s > flight.gap_threshold_s:
        flight = load_flight(path, setpoint_lag_s=setpoint_lag_s, gap_threshold_s=3.0 * median_s)
    return flight


def nav_state_name(nav_state: int) -> str:
    """PX4's name of a ``vehicle_status.nav_state`` (``NAV_STATE_<n>`` when unknown)."""
    return _NAV_STATE_NAMES.get(nav_state, f"NAV_STATE_{nav_state}")


class Resampled:
    """The flight on the period grid (see the module docstring), computed once, vectorised.

    Attributes
    ----------
    time_us : ndarray (K,) int64
        Grid times on the log's clock, µs.
    covered : ndarray (K,) bool
        An ODOMETRY goes out at that time (not in a gap).
    position_ned_m, velocity_ned_m_s, q_wxyz, rates_frd_rad_s : ndarray
        The interpolated state, shifted position (rows outside ``covered`` are the held state).
    reset_counter : ndarray (K,) uint8
    silent : ndarray (K,) bool
        Inside a gap in which nothing was logged (no HEARTBEAT either).
    nav_state, armed : ndarray (K,)
        The flight's mode at that time.
    setpoint_position_ned_m, setpoint_yaw_rad : ndarray
        The flight's set-point at that time (shifted).
    """

    def __init__(
        self,
        flight: Flight,
        *,
        period_s: float,
        gap_threshold_s: float,
        origin_shift_ned_m: FloatArray,
    ) -> None:
        t = flight.time_us
        step_us = round(period_s * 1e6)
        n = int((t[-1] - t[0]) // step_us) + 1
        grid = t[0] + step_us * np.arange(n, dtype=np.int64)
        self.time_us = grid
        # j: the last state at or before each grid time; w: the way to the next one.
        j = np.searchsorted(t, grid, side="right") - 1
        nxt = np.minimum(j + 1, t.shape[0] - 1)
        span = (t[nxt] - t[j]).astype(np.float64)
        exact = grid == t[j]
        w = np.where(span > 0, (grid - t[j]) / np.where(span > 0, span, 1.0), 0.0)
        counter = flight.reset_counter
        w[counter[nxt] != counter[j]] = 0.0  # hold the state before a reset until it
        in_gap = span > gap_threshold_s * 1e6
        w[in_gap] = 0.0  # not sent; the row holds the state before the gap (the CSV's x_m)
        self.covered = exact | ~in_gap
        wc = w[:, None]

        def lerp(a: FloatArray) -> FloatArray:
            # On a state (w = 0) the state itself, whatever the next one holds (NaN included).
            out: FloatArray = np.where(wc == 0.0, a[j], (1.0 - wc) * a[j] + wc * a[nxt])
            return out

        self.position_ned_m = lerp(flight.position_ned_m) + origin_shift_ned_m
        self.velocity_ned_m_s = lerp(flight.velocity_ned_m_s)
        self.rates_frd_rad_s = lerp(flight.rates_frd_rad_s)
        q0, q1 = flight.q_wxyz[j], flight.q_wxyz[nxt]
        q1 = np.where((np.sum(q0 * q1, axis=1) < 0)[:, None], -q1, q1)  # the shorter arc
        q = (1 - wc) * q0 + wc * q1
        self.q_wxyz = q / np.linalg.norm(q, axis=1)[:, None]
        self.reset_counter = counter[j]
        # Invalid position/velocity may be NaN in newer logs: such a state is not sent.
        finite = np.isfinite(self.position_ned_m).all(axis=1) & np.isfinite(
            self.velocity_ned_m_s
        ).all(axis=1)
        self.covered &= finite
        self.silent = np.zeros(n, dtype=bool)
        for gap in flight.gaps:
            if gap.kind == "silent":
                self.silent |= (grid > gap.start_us) & (grid < gap.end_us)
        mode_t = np.array([m.time_us for m in flight.modes], dtype=np.int64)
        k = np.maximum(np.searchsorted(mode_t, grid, side="right") - 1, 0)
        self.nav_state = np.array([m.nav_state for m in flight.modes], dtype=np.int64)[k]
        self.armed = np.array([m.armed for m in flight.modes], dtype=bool)[k]
        sp_t = flight.setpoint_time_us
        i = np.maximum(np.searchsorted(sp_t, grid, side="right") - 1, 0)
        self.setpoint_position_ned_m = flight.setpoint_position_ned_m[i] + origin_shift_ned_m
        self.setpoint_yaw_rad = flight.setpoint_yaw_rad[i]

    def __len__(self) -> int:
        return int(self.time_us.shape[0])


class LogPlayer:
    """A flight log in the place of the simulation (the clocks' interface of ``Simulation``).

    Parameters
    ----------
    flight : Flight
        The log, read by :func:`sitl.ulog_flight.load_flight`.
    config : SitlConfig
        The SITL's configuration: the link, the PX4 emulation's parameters, the lockstep
        settings; ``[physics] control_period_s`` is the grid's period.
    lockstep : bool
        Lockstep clock.
    origin_shift_ned_m : sequence of 3 floats
        Added to every position and set-point, m.
    setpoint_period_s : float
        Period of the set-point messages, s.
    log_dir : Path or None
        Where the replay's CSV files go.
    signing_key : bytes, optional
        MAVLink 2 signing key (as the SITL's).
    """

    def __init__(
        self,
        flight: Flight,
        *,
        config: SitlConfig,
        lockstep: bool,
        origin_shift_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        setpoint_period_s: float = 0.1,
        log_dir: Path | None = None,
        signing_key: bytes | None = None,
    ) -> None:
        self.flight = flight
        self.config = config
        self.lockstep = lockstep
        period = config.physics.control_period_s
        self.dt_s = period  # one "physics step" is one period: nothing is integrated
        self.step_index = 0
        self.origin_shift_ned_m = np.asarray(origin_shift_ned_m, dtype=np.float64)
        self.grid = Resampled(
            flight,
            period_s=period,
            gap_threshold_s=flight.gap_threshold_s,
            origin_shift_ned_m=self.origin_shift_ned_m,
        )
        self._setpoint_every = max(1, round(setpoint_period_s / period))
        self._heartbeat_every = max(1, round(HEARTBEAT_PERIOD_S / period))
        first = self.grid
        self.px4 = Px4Emulator(
            config=config.px4,
            max_thrust_n=1.0,
            max_flap_rad=1.0,
            armed=bool(first.armed[0]),
            mode=FlightMode.POSCTL,
            hold_position_ned_m=first.position_ned_m[0].copy(),
            system_id=PX4_SYSTEM_ID,
            component_id=PX4_COMPONENT_ID,
            params=self._params(flight, config, signing_key is not None),
        )
        self.codec = MavlinkCodec(PX4_SYSTEM_ID, PX4_COMPONENT_ID, signing_key=signing_key)
        self.gcs_codec = MavlinkCodec(
            GCS_SYSTEM_ID, GCS_COMPONENT_ID, signing_key=signing_key, link_id=1
        )
        self.link_stats = LinkStats()
        tx_seq, rx_seq = np.random.SeedSequence(0).spawn(2)
        self.uart_tx, self.uart_rx = uarts(
            config.link, lockstep=lockstep, tx_seed=tx_seq, rx_seed=rx_seq, stats=self.link_stats
        )
        self._pending: collections.deque[mavlink2.MAVLink_message] = collections.deque()
        self._odometry = mavlink2.MAVLink_odometry_message(
            0, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_NED,
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            [math.nan] * 21, [math.nan] * 21, 0, mavlink2.MAV_ESTIMATOR_TYPE_AUTOPILOT, 0,
        )  # fmt: skip
        self.states_sent = 0
        self.heartbeats_sent = 0
        self.setpoints_sent = 0
        self.beacons = 0
        self.commands_denied = 0
        self.companion_controls = 0
        self._was_covered = True
        self._was_silent = False
        self._last_nav: tuple[int, bool] | None = None
        self._last_reset = int(first.reset_counter[0])
        self._rows: TextIO | None = None
        self._events: TextIO | None = None
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)
            (log_dir / "ulog_flight.txt").write_text(flight.summary() + "\n", encoding="utf-8")
            self._rows = open(log_dir / "ulog_replay.csv", "w", buffering=1 << 16)  # noqa: SIM115
            self._rows.write(",".join(REPLAY_COLUMNS) + "\n")
            self._events = open(log_dir / "ulog_events.csv", "w", buffering=1)  # noqa: SIM115
            self._events.write("t_s,log_time_us,name,detail\n")
        self._emit(0)
        self.log_row()

    @staticmethod
    def _params(flight: Flight, config: SitlConfig, signed: bool) -> ParamServer:
        """The flight's own PX4 parameters (the log's, at its start), or, in a log without any,
        the SITL's PX4 table: a companion reads what the flown autopilot had."""
        frame_bytes = PARAM_VALUE_FRAME_BYTES + (13 if signed else 0)
        if not flight.parameters:
            return ParamServer.from_px4_config(
                config.px4,
                link=config.link,
                system_id=PX4_SYSTEM_ID,
                component_id=PX4_COMPONENT_ID,
                frame_bytes=frame_bytes,
            )
        specs = [
            ParamSpec(
                name,
                ParamType.INT32 if isinstance(value, int) else ParamType.REAL32,
                value,
                "from the flight log",
            )
            for name, value in flight.parameters.items()
        ]
        return ParamServer(
            specs,
            system_id=PX4_SYSTEM_ID,
            component_id=PX4_COMPONENT_ID,
            frame_bytes=frame_bytes,
        )

    # ------------------------------------------------------------------ time
    @property
    def time_s(self) -> float:
        """Replay time since the first state, s."""
        return self.step_index * self.dt_s

    @property
    def finished(self) -> bool:
        """True once the last grid time has been played."""
        return self.step_index >= len(self.grid) - 1

    def log_time_us(self, k: int | None = None) -> int:
        """The log's clock at grid index ``k`` (default: now), µs."""
        return int(self.grid.time_us[self.step_index if k is None else k])

    # ------------------------------------------------------------------ receive
    def receive(self, data: bytes) -> None:
        """Parse bytes from the companion; messages wait for :meth:`process`."""
        self._pending.extend(self.codec.parse(data))

    def process(self, *, stop_at_complete_setpoint: bool = False) -> bool:
        """Handle pending messages (as ``Simulation.process``)."""
        now = self.time_s
        handled = False
        px4 = self.px4
        while self._pending:
            if stop_at_complete_setpoint and px4.complete_setpoint():
                break
            msg = self._pending.popleft()
            if not self._deny(msg, now):
                groups = len(px4.groups_since_step)
                px4.handle(msg, now)
                self.companion_controls += len(px4.groups_since_step) - groups
            handled = True
        self._submit_replies(now)
        return px4.complete_setpoint() if stop_at_complete_setpoint else handled

    def _deny(self, msg: mavlink2.MAVLink_message, now_s: float) -> bool:
        """Deny what would change the flight (mode, arming, navigation); True if denied."""
        kind = msg.get_type()
        if kind == "SET_MODE":
            self.commands_denied += 1
            self._event(now_s, "denied", "SET_MODE")
            return True
        if kind not in ("COMMAND_LONG", "COMMAND_INT") or int(msg.command) not in _DENIED_COMMANDS:
            return False
        self.commands_denied += 1
        self._event(now_s, "denied", f"command {int(msg.command)}")
        ack = mavlink2.MAVLink_command_ack_message(
            int(msg.command), RESULT_DENIED, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        text = mavlink2.MAVLink_statustext_message(
            mavlink2.MAV_SEVERITY_WARNING, b"replaying a flight log: command denied"
        )
        for reply in (ack, text):
            self._submit(reply, now_s, self.codec)
        return True

    def clear_step(self) -> None:
        """Lockstep: start collecting the next period's setpoint."""
        self.px4.clear_step()

    def receive_can(self, data: bytes) -> None:
        """No CAN bus in a replay."""

    def pop_can_tx(self) -> bytes:
        """No CAN bus in a replay."""
        return b""

    # ------------------------------------------------------------------ transmit
    def step_physics(self) -> None:
        """Advance one period and emit what is due at the new time."""
        self.step_index += 1
        self._emit(self.step_index)

    def _submit(self, msg: mavlink2.MAVLink_message, now_s: float, codec: MavlinkCodec) -> None:
        self.uart_tx.submit(codec.pack(msg), now_s, msg.get_type())

    def _submit_replies(self, now_s: float) -> None:
        for msg in self.px4.take_replies():
            self._submit(msg, now_s, self.codec)
        free = self.config.link.tx_buffer_bytes - math.ceil(self.uart_tx.backlog_bytes(now_s))
        for msg in self.px4.poll_params(now_s, tx_free_bytes=free):
            self._submit(msg, now_s, self.codec)
        for name in self.px4.take_requested():
            if name == "AUTOPILOT_VERSION":
                self._submit(autopilot_version(), now_s, self.codec)
            elif name == "HEARTBEAT":
                self._submit(self._heartbeat(self.step_index), now_s, self.codec)
        self.px4.take_events()

    def _heartbeat(self, k: int) -> mavlink2.MAVLink_heartbeat_message:
        g = self.grid
        armed = bool(g.armed[k])
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        )
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_QUADROTOR,
            mavlink2.MAV_AUTOPILOT_PX4,
            int(base),
            px4_custom_mode(int(g.nav_state[k])),
            mavlink2.MAV_STATE_ACTIVE if armed else mavlink2.MAV_STATE_STANDBY,
            3,
        )

    def _emit(self, k: int) -> None:
        g = self.grid
        now = k * self.dt_s
        t_us = int(g.time_us[k])
        self._submit_replies(now)
        covered, silent = bool(g.covered[k]), bool(g.silent[k])
        if covered != self._was_covered:
            self._event(now, "state_gap_end" if covered else "state_gap_start", "")
            self._was_covered = covered
        if silent != self._was_silent:
            self._event(now, "silent_start" if silent else "silent_end", "")
            self._was_silent = silent
        nav = (int(g.nav_state[k]), bool(g.armed[k]))
        if nav != self._last_nav:
            armed = "armed" if nav[1] else "disarmed"
            self._event(now, "mode", f"{nav_state_name(nav[0])} {armed}")
            self._last_nav = nav
        # The set-point before the state: a companion that ticks on the state has it then.
        if not silent and k % self._setpoint_every == 0:
            msg = position_target(
                t_us // 1000, g.setpoint_position_ned_m[k], float(g.setpoint_yaw_rad[k])
            )
            self._submit(msg, now, self.gcs_codec)
            self.setpoints_sent += 1
        if not silent and k % self._heartbeat_every == 0:
            self._submit(self._heartbeat(k), now, self.codec)
            self.heartbeats_sent += 1
        if covered:
            counter = int(g.reset_counter[k])
            if counter != self._last_reset:
                self._event(now, "reset", f"reset_counter {self._last_reset} -> {counter}")
                self._last_reset = counter
            m = self._odometry
            m.time_usec = t_us
            m.x, m.y, m.z = (float(v) for v in g.position_ned_m[k])
            m.vx, m.vy, m.vz = (float(v) for v in g.velocity_ned_m_s[k])
            m.q = [float(v) for v in g.q_wxyz[k]]
            m.rollspeed, m.pitchspeed, m.yawspeed = (float(v) for v in g.rates_frd_rad_s[k])
            m.reset_counter = counter
            self._submit(m, now, self.codec)
            self.states_sent += 1

    def pop_tx(self, now_s: float) -> tuple[bytes, int]:
        """Bytes due by ``now_s`` and how many ODOMETRY (the lockstep trigger) they hold."""
        frames = self.uart_tx.pop_due(now_s)
        return b"".join(f for _, f in frames), sum(1 for tag, _ in frames if tag == "ODOMETRY")

    def beacon(self, now_s: float) -> bytes:
        """The lockstep clock beacon of a period without a state (``Simulation.beacon``)."""
        self.beacons += 1
        t_us = self.log_time_us()
        return self.codec.pack(mavlink2.MAVLink_system_time_message(0, t_us // 1000))

    # ------------------------------------------------------------------ logging
    def _event(self, now_s: float, name: str, detail: str) -> None:
        logger.info("t=%.3f (log %.3f s) %s %s", now_s, self.log_time_us() * 1e-6, name, detail)
        if self._events is not None:
            self._events.write(f"{now_s:.6f},{self.log_time_us()},{name},{detail}\n")

    def log_row(self) -> None:
        """One row of ``ulog_replay.csv`` for the current period."""
        if self._rows is None:
            return
        k = self.step_index
        g = self.grid
        controls = self.px4.controls
        c = [*controls.get(0, [math.nan] * 8)[:8], *controls.get(1, [math.nan] * 8)[:8]]
        values = [
            f"{self.time_s:.6f}", str(int(g.time_us[k])), str(int(g.covered[k])),
            str(int(not g.silent[k])), str(int(g.nav_state[k])), str(int(g.armed[k])),
            str(int(g.reset_counter[k])),
            *(repr(float(v)) for v in g.position_ned_m[k]),
            *(repr(float(v)) for v in g.setpoint_position_ned_m[k]),
            *(repr(float(v)) for v in c),
        ]  # fmt: skip
        self._rows.write(",".join(values) + "\n")

    def summary(self) -> str:
        """One line for the final log."""
        return (
            f"replayed {self.time_s:.2f} s of {self.flight.path.name}: states {self.states_sent}"
            f" heartbeats {self.heartbeats_sent} setpoints {self.setpoints_sent}"
            f" beacons {self.beacons} companion controls {self.companion_controls}"
            f" lockstep acks {self.px4.lockstep_acks} denied {self.commands_denied}"
        )

    def close(self) -> None:
        """Close the CSV files."""
        for f in (self._rows, self._events):
            if f is not None:
                f.close()
