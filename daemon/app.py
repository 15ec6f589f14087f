"""The daemon's wiring: link, MAVLink role, control loop, supervisor, recording, systemd.

:class:`Daemon` runs named tasks in one :class:`asyncio.TaskGroup`:

* ``transport``: opens the serial device and reopens it when it vanishes;
* ``control``: the tick (clock deadlines, or lockstep on each new state) —
  freshest state → supervisor → controller → actuator map and clamp →
  SET_ACTUATOR_CONTROL_TARGET groups 0 then 1 → tick record;
* ``heartbeat``: 1 Hz HEARTBEAT, only while the loop is healthy;
* ``streams``: MAV_CMD_SET_MESSAGE_INTERVAL with ACK checks, again after a reconnect or
  an autopilot reboot;
* ``timesync``: TIMESYNC round trips;
* ``offboard``: the OFFBOARD/arm handshake, only when ``[offboard] enable``;
* ``recorder``: hands buffered records to the writer thread;
* ``status``: STATUS= for systemd and a periodic log line;
* ``can``: only with ``[output] backend = "can"``: opens the DroneCAN bus, sends NodeStatus at
  1 Hz and watches for silent ESCs and servos (:mod:`daemon.can.backend`). The tick then sends
  esc.RawCommand + actuator.ArrayCommand instead of SET_ACTUATOR_CONTROL_TARGET, and FAILSAFE
  sends its bounded descent-then-stop sequence (docs/can.md). Each tick record carries the
  latest esc.Status and actuator.Status the node received (``esc_rpm`` … ``servo_age_s``).

Incoming bytes are parsed in the transport's reader callback (no task switch); messages
from the configured autopilot update the state, the link status and command futures.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from daemon import realtime
from daemon.actuators import ActuatorMap
from daemon.can.backend import CanBackend
from daemon.can.dsdl import NodeStatus
from daemon.codec import MavlinkCodec
from daemon.config import DaemonConfig
from daemon.notify import Notifier
from daemon.recorder import Recorder
from daemon.scheduler import DeadlineScheduler, LockstepTicker, TickTiming
from daemon.state import (
    MSG_ATTITUDE_QUATERNION,
    MSG_HIGHRES_IMU,
    MSG_LOCAL_POSITION_NED,
    MSG_ODOMETRY,
    StateEstimator,
    deviation_yaw_fixed,
    state_vector,
    wrap_pi,
    yaw_fixed_frame,
)
from daemon.supervisor import EventLimiter, Mode, Plausibility, Supervisor, Transition
from daemon.transport import SerialTransport

logger = logging.getLogger(__name__)

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
PX4_MAIN_MODE_OFFBOARD = 6
MAV_RESULT_ACCEPTED = 0
MAV_FRAME_LOCAL_NED = 1
_POSITION_IGNORE = 0b111
_YAW_IGNORE = 1 << 10
_SEVERITY = {
    Mode.WAIT_LINK: 5,  # NOTICE
    Mode.WAIT_STATE: 5,
    Mode.ACTIVE: 6,  # INFO
    Mode.HOLD: 4,  # WARNING
    Mode.FAILSAFE: 2,  # CRITICAL
}
#: Solution status → code in the tick log (255: no solve that tick).
STATUS_CODES = {
    "certified": 0,
    "uncertified": 1,
    "time_budget": 2,
    "infeasible": 3,
    "solver_error": 4,
    "fallback": 5,
    "hold": 6,
    "no_plan": 7,
}


@dataclass(frozen=True, slots=True)
class Setpoint:
    """The reference the controller tracks.

    Attributes
    ----------
    position_ned_m : tuple of 3 floats
        Set-point position, NED, m.
    yaw_rad : float
        Reference yaw, rad.
    """

    position_ned_m: tuple[float, float, float]
    yaw_rad: float

    def as_vector(self) -> np.ndarray[Any, np.dtype[np.float64]]:
        """Absolute 12-state reference (zero velocity, roll, pitch and rates)."""
        v = np.zeros(12)
        v[0:3] = self.position_ned_m
        v[8] = self.yaw_rad
        return v


@dataclass(frozen=True, slots=True)
class CommandResult:
    """Outcome of one COMMAND_LONG.

    Attributes
    ----------
    command : int
        MAV_CMD id.
    result : int or None
        MAV_RESULT of the ACK; None when no ACK came after all retries.
    attempts : int
        Sends.
    """

    command: int
    result: int | None
    attempts: int

    @property
    def accepted(self) -> bool:
        """Whether the autopilot accepted it."""
        return self.result == MAV_RESULT_ACCEPTED


class _Window:
    """Per-status-period timing statistics of the tick (no allocation per tick)."""

    __slots__ = ("compute_max", "count", "late_max", "late_sum", "overruns", "sent", "solve_max")

    def __init__(self) -> None:
        self.count = 0
        self.sent = 0
        self.late_sum = 0.0
        self.late_max = 0.0
        self.compute_max = 0.0
        self.solve_max = 0.0
        self.overruns = 0


class Daemon:
    """The companion-computer daemon.

    Parameters
    ----------
    cfg : DaemonConfig
        Validated configuration (flags already applied).
    controller : object
        ``mpc.Controller`` (or a test double with ``step``, ``predicted_input``,
        ``period_s``).
    actuators : ActuatorMap
        Thrust vectors → controls, with the final clamp.
    notifier : Notifier, optional
        sd_notify sender (default: from the environment).
    clock : callable
        Monotonic clock, s.
    """

    def __init__(
        self,
        cfg: DaemonConfig,
        *,
        controller: Any,
        actuators: ActuatorMap,
        notifier: Notifier | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = cfg
        self.ctrl = controller
        self.actuators = actuators
        self.notifier = notifier if notifier is not None else Notifier.from_env()
        self.clock = clock
        mc = cfg.mavlink
        self.sysid = mc.autopilot_system_id
        self.compid = mc.component_id
        self.autopilot = (mc.autopilot_system_id, mc.autopilot_component_id)
        self.period_s = cfg.loop.period_s or float(controller.period_s)
        self.codec = MavlinkCodec(system_id=self.sysid, component_id=self.compid)
        self.transport = SerialTransport(
            device=cfg.link.device,
            baud=cfg.link.baud,
            on_data=self._on_data,
            on_connection=self._on_connection,
            backoff_initial_s=cfg.link.reconnect_initial_s,
            backoff_max_s=cfg.link.reconnect_max_s,
            max_queued_bytes=cfg.link.write_queue_bytes,
        )
        self.estimator = StateEstimator(mc.state_source)
        self.supervisor = Supervisor.from_config(cfg.supervisor)
        self.plausibility = Plausibility.from_config(cfg.supervisor)
        self._events = EventLimiter(min_interval_s=1.0, burst=5)
        self._plan_certified = False
        self.lockstep = cfg.loop.lockstep
        self.ticker: DeadlineScheduler | LockstepTicker = (
            LockstepTicker(cfg.supervisor.state_stale_s)
            if self.lockstep
            # Phase-locked grid: deadlines settle 2.5 ms after the states (a margin for their
            # jitter), and a state up to half a period before a deadline starts its tick at once.
            else DeadlineScheduler(
                self.period_s,
                phase_offset_s=0.25 * self.period_s,
                release_window_s=0.5 * self.period_s,
            )
        )
        r = cfg.reference
        self.setpoint = Setpoint(r.position_ned_m, r.yaw_rad)
        self._ref_vec = self.setpoint.as_vector()
        rc = cfg.recording
        self.recorder = Recorder(
            rc.log_dir or None,
            tick_log=rc.tick_log,
            tlog=rc.tlog,
            fsync_period_s=rc.fsync_period_s,
            header={
                "period_s": self.period_s,
                "lockstep": self.lockstep,
                "mode_names": [m.name for m in Mode],
                "status_names": {v: k for k, v in STATUS_CODES.items()},
                "config": str(cfg.path),
                "device": cfg.link.device,
                "output": cfg.output.backend,
            },
        )
        # Link and autopilot status.
        self._hb_rx_s = -math.inf
        self.autopilot_armed = False
        self.autopilot_main_mode = -1
        self._reboots_seen = 0
        self._streams_wanted = asyncio.Event()
        self._pending: dict[int, asyncio.Future[int]] = {}
        self.stream_results: dict[int, CommandResult] = {}
        self.rtt_s = math.nan
        self._timesync_sent_ns = 0
        # Control state.
        self._x = np.zeros(12)
        self._x_ref = np.zeros(12)
        self._state_vec = np.zeros(12)
        self._frame = np.eye(12)
        self._last_good_s = -math.inf
        self._controller_ok = True
        self._streaming_since_s = math.nan
        self._last_tick_s = -math.inf
        self._last_wd_s = -math.inf
        self._ready_sent = False
        self.controller_errors = 0
        self.tick_errors = 0
        self.setpoints_sent = 0
        self.setpoint_refusals = 0
        self._window = _Window()
        self._stop = asyncio.Event()
        self._sp_msgs = [
            self.codec.mav.set_actuator_control_target_encode(
                0, g, self.autopilot[0], self.autopilot[1], [0.0] * 8
            )
            for g in (0, 1)
        ]
        self.transitions: list[Transition] = []
        self.realtime_report: list[str] = []
        self.can: CanBackend | None = None
        # The CAN node's latest status, copied into each tick record (NaN without CAN).
        self._esc_rpm = np.full(3, math.nan)
        self._esc_current_a = np.full(3, math.nan)
        self._esc_age_s = np.full(3, math.nan)
        self._servo_position_rad = np.full(6, math.nan)
        if cfg.output.backend == "can":
            _, fs_controls = actuators.command(actuators.trim_u * cfg.can.failsafe_thrust_fraction)
            self.can = CanBackend(
                cfg.can,
                max_flap_rad=float(controller.model.params.flap_limit_rad),
                failsafe_controls=fs_controls.copy(),
                start_s=clock(),
            )

    # ================================================================= lifecycle
    def stop(self) -> None:
        """Ask the daemon to stop (signal handlers call this)."""
        self._stop.set()

    async def run(self) -> None:
        """Run until :meth:`stop`; then stop streaming, flush logs and return."""
        self.realtime_report = realtime.apply(self.cfg.realtime)
        logger.info(
            "ihmpcd: %s at %d baud, period %.1f ms%s, autopilot %d/%d, logs %s",
            self.cfg.link.device,
            self.cfg.link.baud,
            self.period_s * 1e3,
            " (lockstep)" if self.lockstep else "",
            *self.autopilot,
            self.recorder.directory or "off",
        )
        self.notifier.status("waiting for link")
        if self.can is not None:
            stem = (self.recorder.tick_path or self.recorder.tlog_path or Path("ihmpcd")).stem
            self.can.start_recording(self.recorder.directory, stem)
            logger.info(
                "output: DroneCAN on %s %s, node %d (no SET_ACTUATOR_CONTROL_TARGET)",
                self.cfg.can.interface,
                self.cfg.can.channel,
                self.cfg.can.node_id,
            )
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = [
                    tg.create_task(self.transport.run(), name="transport"),
                    tg.create_task(self._guard(self._control_loop), name="control"),
                    tg.create_task(self._guard(self._heartbeat_loop), name="heartbeat"),
                    tg.create_task(self._guard(self._streams_loop), name="streams"),
                    tg.create_task(self._guard(self._timesync_loop), name="timesync"),
                    tg.create_task(self._guard(self._recorder_loop), name="recorder"),
                    tg.create_task(self._guard(self._status_loop), name="status"),
                ]
                if self.can is not None:
                    tasks.append(tg.create_task(self._guard(self.can.maintain), name="can-bus"))
                    tasks.append(tg.create_task(self._guard(self._can_loop), name="can"))
                    if self.cfg.offboard.enable:
                        logger.info("output can: [offboard] not used (no autopilot on the path)")
                elif self.cfg.offboard.enable:
                    tasks.append(tg.create_task(self._guard(self._offboard_loop), name="offboard"))
                await self._stop.wait()
                logger.info("stopping: setpoint stream ends now")
                if self.can is not None and self.can.transport.connected:
                    self.can.send_stop()
                    logger.info("CAN: zero thrust sent %d times, then silence", 3)
                self.notifier.stopping()
                self._send_statustext(5, "ihmpcd: stopping")
                for t in tasks:
                    t.cancel()
                self.transport.close()
        finally:
            self.transport.close()
            if self.can is not None:
                self.can.close()
            self.recorder.close()
            realtime.release(self.cfg.realtime)
            self.notifier.close()
            logger.info("summary: %s", self.summary())

    async def _guard(self, body: Callable[[], Awaitable[None]]) -> None:
        """Run a background loop; an unexpected exception is logged and the loop restarted."""
        while True:
            try:
                await body()
                return
            except asyncio.CancelledError:
                raise
            except Exception:
                logger.exception("task %s failed; restarting it", body.__name__)
                await asyncio.sleep(0.1)

    # ================================================================= link input
    def _on_connection(self, connected: bool) -> None:
        if connected:
            self.codec.reset()
        else:
            self._hb_rx_s = -math.inf
            for fut in self._pending.values():
                if not fut.done():
                    fut.cancel()

    def link_up(self, now_s: float) -> bool:
        """The device is open and the autopilot's HEARTBEAT is recent."""
        return (
            self.transport.connected and now_s - self._hb_rx_s <= self.cfg.supervisor.link_timeout_s
        )

    def _on_data(self, data: bytes, t_rx_s: float) -> None:
        msgs = self.codec.feed(data)
        if not msgs:
            return
        wall = time.time()
        rec = self.recorder
        ap_sys, ap_comp = self.autopilot
        for m in msgs:
            rec.raw(m.get_msgbuf(), wall)
            mid = m.get_msgId()
            src_sys = m.get_srcSystem()
            if src_sys == ap_sys and m.get_srcComponent() == ap_comp:
                if mid in (
                    MSG_ODOMETRY,
                    MSG_ATTITUDE_QUATERNION,
                    MSG_LOCAL_POSITION_NED,
                    MSG_HIGHRES_IMU,
                ):
                    state = self.estimator.update(m, t_rx_s)
                    if state is not None:
                        if self.estimator.reboots != self._reboots_seen:
                            self._reboots_seen = self.estimator.reboots
                            self._streams_wanted.set()
                        if isinstance(self.ticker, LockstepTicker):
                            self.ticker.notify(t_rx_s)
                        else:  # keep the tick grid just behind the state stream
                            self.ticker.observe(t_rx_s)
                elif mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                    self._on_heartbeat(m, t_rx_s)
                elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
                    fut = self._pending.get(m.command)
                    if fut is not None and not fut.done():
                        fut.set_result(int(m.result))
                elif mid == mavlink.MAVLINK_MSG_ID_TIMESYNC:
                    self._on_timesync(m)
            if mid == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
                self._on_position_target(m)

    def _on_heartbeat(self, m: Any, t_rx_s: float) -> None:
        if m.type == MAV_TYPE_ONBOARD_CONTROLLER:
            return
        if t_rx_s - self._hb_rx_s > self.cfg.supervisor.link_timeout_s:
            logger.info("autopilot %d/%d heartbeat: link up", *self.autopilot)
            self._streams_wanted.set()
        self._hb_rx_s = t_rx_s
        self.autopilot_armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self.autopilot_main_mode = (int(m.custom_mode) >> 16) & 0xFF

    def _on_timesync(self, m: Any) -> None:
        if m.tc1 == 0:  # a request from the autopilot: answer with our clock
            self._send(self.codec.mav.timesync_encode(time.monotonic_ns(), m.ts1))
        elif m.ts1 == self._timesync_sent_ns:
            self.rtt_s = (time.monotonic_ns() - m.ts1) * 1e-9

    def _on_position_target(self, m: Any) -> None:
        if m.target_system != self.sysid or m.target_component != self.compid:
            return
        if not self.cfg.reference.accept_setpoints:
            return self._refuse("setpoints disabled")
        if m.coordinate_frame != MAV_FRAME_LOCAL_NED:
            return self._refuse(f"frame {m.coordinate_frame} not LOCAL_NED")
        if m.type_mask & _POSITION_IGNORE:
            return self._refuse("no position")
        pos = (float(m.x), float(m.y), float(m.z))
        yaw = self.setpoint.yaw_rad if m.type_mask & _YAW_IGNORE else float(m.yaw)
        if not all(math.isfinite(v) for v in (*pos, yaw)):
            return self._refuse("not finite")
        lo, hi = self.cfg.reference.box_min_ned_m, self.cfg.reference.box_max_ned_m
        if not all(lo[i] <= pos[i] <= hi[i] for i in range(3)):
            return self._refuse("outside the box")
        new = Setpoint(pos, math.remainder(yaw, 2 * math.pi))
        if new == self.setpoint:
            return
        self.setpoint = new
        yaw_prev = float(self._ref_vec[8])
        self._ref_vec = self.setpoint.as_vector()
        # Unwrapped: a set-point yaw from 3.1 to −3.1 rad is a small turn for the governor.
        self._ref_vec[8] = yaw_prev + wrap_pi(self.setpoint.yaw_rad - yaw_prev)
        logger.info("new set-point %s yaw %.3f rad", pos, self.setpoint.yaw_rad)
        self._send_statustext(6, f"ihmpcd: setpoint {pos[0]:.2f} {pos[1]:.2f} {pos[2]:.2f}")

    def _refuse(self, why: str) -> None:
        self.setpoint_refusals += 1
        logger.warning("set-point refused: %s", why)
        self._send_statustext(4, f"ihmpcd: setpoint refused: {why}")

    # ================================================================= output
    def _send(self, msg: Any) -> bool:
        frame = self.codec.encode(msg)
        self.recorder.raw(frame, time.time())
        return self.transport.write(frame)

    def _send_statustext(self, severity: int, text: str) -> None:
        if self.transport.connected:
            self._send(self.codec.mav.statustext_encode(severity, text.encode()[:50]))

    async def command(self, command: int, *params: float) -> CommandResult:
        """Send a COMMAND_LONG to the autopilot and wait for its COMMAND_ACK, with retries.

        Parameters
        ----------
        command : int
            MAV_CMD id.
        *params : float
            param1 … param7 (missing ones are 0).
        """
        p = [*params, *([0.0] * (7 - len(params)))]
        loop = asyncio.get_running_loop()
        attempts = 0
        for attempt in range(self.cfg.mavlink.command_retries + 1):
            fut: asyncio.Future[int] = loop.create_future()
            self._pending[command] = fut
            attempts += 1
            self._send(self.codec.mav.command_long_encode(*self.autopilot, command, attempt, *p))
            try:
                result = await asyncio.wait_for(fut, self.cfg.mavlink.command_timeout_s)
            except (TimeoutError, asyncio.CancelledError) as exc:
                task = asyncio.current_task()
                if isinstance(exc, asyncio.CancelledError) and task and task.cancelling():
                    raise  # we are being cancelled (not just the link going down)
                continue
            finally:
                self._pending.pop(command, None)
            return CommandResult(command, result, attempts)
        return CommandResult(command, None, attempts)

    # ================================================================= the tick
    async def _control_loop(self) -> None:
        ticker = self.ticker
        while True:
            timing = await ticker.wait()
            try:
                self._tick(timing)
            except Exception:  # the loop never dies of a tick
                self.tick_errors += 1
                if self.tick_errors <= 10 or self.tick_errors % 1000 == 0:
                    logger.exception("tick %d failed (%d so far)", timing.index, self.tick_errors)

    def _tick(self, timing: TickTiming) -> None:
        now = timing.start_s
        self._last_tick_s = now
        est = self.estimator
        state = est.latest
        age = None if state is None else now - state.t_rx_s
        sup = self.supervisor
        fresh = state is not None and sup.is_fresh(age)
        implausible = None
        if fresh:
            assert state is not None
            deviation_yaw_fixed(state, self.setpoint.position_ned_m, self._ref_vec[8], out=self._x)
            implausible = self.plausibility.check(self._x)
        tr = sup.update(
            now,
            link_up=self.link_up(now),
            state_age_s=age,
            controller_ok=self._controller_ok,
            plan_certified=self._plan_certified,
            implausible=implausible,
        )
        if tr is not None:
            self._on_transition(tr)
        elif self._events.due(now):
            self._announce(sup.mode, sup.reason, now)
        mode = sup.mode
        row = self.recorder.next_row()
        status_code = 255
        sent = False
        cost = math.nan
        solve_s = math.nan
        iterations = 0
        certified = False
        u = None
        eff_ref = None
        self._plan_certified = False
        # The controller runs on every valid state, FAILSAFE included (nothing is sent there),
        # so that a certified plan can bring the supervisor back to ACTIVE.
        if fresh and implausible is None and mode is not Mode.WAIT_LINK:
            assert state is not None
            state_vector(state, self._state_vec)
            yaw_fixed_frame(self._state_vec, self._ref_vec[8], self._x_ref, self._frame)
            try:
                u, sol = self.ctrl.step(self._x_ref, self._ref_vec, frame=self._frame)
            except Exception:
                self.controller_errors += 1
                self._controller_ok = False
                if self.controller_errors <= 10 or self.controller_errors % 1000 == 0:
                    logger.exception("controller step raised (%d)", self.controller_errors)
            else:
                self._controller_ok = True
                self._last_good_s = now
                st = sol.status
                status_code = STATUS_CODES.get(getattr(st, "value", str(st)), 254)
                cost = float(sol.cost)
                solve_s = float(sol.solve_time_s)
                iterations = int(sol.iterations)
                certified = bool(sol.certified)
                self._plan_certified = certified
                eff_ref = sol.effective_reference
        if not sup.outputs_enabled:
            u = None  # computed only to see whether a certified plan is back
        if sup.outputs_enabled:
            if u is None and math.isfinite(self._last_good_s):
                try:
                    u = self.ctrl.predicted_input(now - self._last_good_s)
                    status_code = STATUS_CODES["hold"]
                except Exception:
                    self.controller_errors += 1
                    logger.exception("predicted_input raised")
            if u is not None:
                u_applied, controls = self.actuators.command(np.asarray(u, dtype=np.float64))
                sent = self._send_setpoint(controls, now)
                row["u"] = u_applied
                row["actuators"] = controls
        elif self.can is not None and mode is Mode.FAILSAFE:
            fs = self.can.failsafe_controls(now)
            if fs is not None:
                sent = self.can.send_controls(fs)
                row["u"] = math.nan
                row["actuators"] = fs
        t_done = self.clock()
        if sent:
            self.setpoints_sent += 1
            if math.isnan(self._streaming_since_s):
                self._streaming_since_s = now
        else:
            self._streaming_since_s = math.nan
        if u is None and not sent:
            row["u"] = math.nan
            row["actuators"] = math.nan
        compute = t_done - now
        # Tick record (fields assigned in place in the recorder's ring).
        row["t_s"] = now
        row["tick"] = timing.index
        row["mode"] = int(mode)
        row["status"] = status_code
        row["certified"] = certified
        row["sent"] = sent
        row["iterations"] = iterations
        row["missed"] = min(timing.missed, 65535)
        row["lateness_s"] = timing.lateness_s
        row["compute_s"] = compute
        row["solve_time_s"] = solve_s
        row["state_age_s"] = math.nan if age is None else age
        row["latency_s"] = t_done - state.t_rx_s if (sent and state is not None) else math.nan
        row["cost"] = cost
        if state is not None:
            row["state"] = (
                *state.position_ned_m,
                *state.velocity_ned_m_s,
                *state.euler_rad,
                *state.rates_frd_rad_s,
            )
            row["x"] = self._x
        else:
            row["state"] = math.nan
            row["x"] = math.nan
        row["reference"] = self._ref_vec
        row["effective_reference"] = math.nan if eff_ref is None else eff_ref
        servo_age = math.nan
        if self.can is not None:
            servo_age = self.can.node.status_into(
                now,
                esc_rpm=self._esc_rpm,
                esc_current_a=self._esc_current_a,
                esc_age_s=self._esc_age_s,
                servo_position_rad=self._servo_position_rad,
            )
        row["esc_rpm"] = self._esc_rpm
        row["esc_current_a"] = self._esc_current_a
        row["esc_age_s"] = self._esc_age_s
        row["servo_position_rad"] = self._servo_position_rad
        row["servo_age_s"] = servo_age
        self.recorder.commit()
        # Statistics, watchdog, READY.
        w = self._window
        w.count += 1
        w.sent += sent
        w.late_sum += timing.lateness_s
        w.late_max = max(w.late_max, timing.lateness_s)
        w.compute_max = max(w.compute_max, compute)
        if solve_s == solve_s:
            w.solve_max = max(w.solve_max, solve_s)
        on_time = timing.missed == 0 and compute < self.period_s
        if not on_time:
            w.overruns += 1
        n = self.notifier
        if (
            on_time
            and n.watchdog_interval_s > 0
            and now - self._last_wd_s >= 0.5 * n.watchdog_interval_s
        ):
            n.watchdog()
            self._last_wd_s = now

    def _send_setpoint(self, controls: np.ndarray[Any, np.dtype[np.float64]], now: float) -> bool:
        if self.can is not None:
            return self.can.send_controls(controls)
        t_us = int(now * 1e6)
        ok = True
        for g, msg in enumerate(self._sp_msgs):
            msg.time_usec = t_us
            msg.controls = controls[8 * g : 8 * g + 8].tolist()
            ok = self._send(msg) and ok
        return ok

    def _announce(self, mode: Mode, reason: str, now_s: float, old: Mode | None = None) -> None:
        """One log line and one STATUSTEXT, at most one per limiter interval; what a flood
        hid is counted in the next one (and a last one follows once the flood ends)."""
        if not self._events.allow(now_s):
            return
        extra = self._events.suffix()
        level = logging.WARNING if mode in (Mode.HOLD, Mode.FAILSAFE) else logging.INFO
        came = f"{old.name} -> " if old is not None else "now "
        logger.log(level, "supervisor %s%s: %s%s", came, mode.name, reason, extra)
        text = f"ihmpcd {mode.name}: {reason}"
        self._send_statustext(_SEVERITY[mode], text[: 50 - len(extra)] + extra)

    def _on_transition(self, tr: Transition) -> None:
        self.transitions.append(tr)
        self._announce(tr.new, tr.reason, tr.t_s, tr.old)
        if tr.new is Mode.ACTIVE and not self._ready_sent:
            self._ready_sent = True
            self.notifier.ready("link and state up: ACTIVE")
        if self.can is not None:
            if tr.new is Mode.FAILSAFE:
                self.can.enter_failsafe(tr.t_s)
            else:
                self.can.leave_failsafe()
        if tr.new is Mode.FAILSAFE:
            self._last_good_s = -math.inf  # never resume an old prediction
            reset = getattr(self.ctrl, "reset", None)
            if callable(reset):
                reset()
        self.notifier.status(f"{tr.new.name}: {tr.reason}")

    # ================================================================= background
    def healthy(self, now_s: float) -> bool:
        """The loop ticks (last tick within 5 periods) and is not in FAILSAFE."""
        return (
            now_s - self._last_tick_s < 5 * self.period_s + 0.5 * self.lockstep
            and self.supervisor.mode is not Mode.FAILSAFE
        )

    async def _heartbeat_loop(self) -> None:
        while True:
            await asyncio.sleep(1.0)
            if self.transport.connected and self.healthy(self.clock()):
                self._send(
                    self.codec.mav.heartbeat_encode(
                        MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
                    )
                )

    def stream_ids(self) -> list[int]:
        """Message ids whose rate is requested."""
        if self.cfg.mavlink.state_source == "odometry":
            return [MSG_ODOMETRY]
        return [MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED, MSG_HIGHRES_IMU]

    async def _streams_loop(self) -> None:
        if not self.cfg.mavlink.request_streams:
            return
        interval_us = 1e6 / self.cfg.mavlink.stream_rate_hz
        while True:
            await self._streams_wanted.wait()
            self._streams_wanted.clear()
            for mid in self.stream_ids():
                res = await self.command(MAV_CMD_SET_MESSAGE_INTERVAL, mid, interval_us)
                self.stream_results[mid] = res
                if res.accepted:
                    logger.info("stream %d at %.0f Hz: accepted", mid, 1e6 / interval_us)
                else:
                    logger.warning(
                        "stream %d at %.0f Hz: %s after %d tries",
                        mid,
                        1e6 / interval_us,
                        "no ACK" if res.result is None else f"result {res.result}",
                        res.attempts,
                    )

    async def _timesync_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.mavlink.timesync_period_s)
            if self.transport.connected:
                self._timesync_sent_ns = time.monotonic_ns()
                self._send(self.codec.mav.timesync_encode(0, self._timesync_sent_ns))

    async def _can_loop(self) -> None:
        """NodeStatus at 1 Hz and the silent-node watch at 10 Hz."""
        can_ = self.can
        assert can_ is not None
        k = 0
        while True:
            now = self.clock()
            for ch in can_.silence_changes(now):
                level = logging.WARNING if ch.silent else logging.INFO
                logger.log(level, "supervisor event: %s", ch.describe())
                self._send_statustext(4 if ch.silent else 6, f"ihmpcd: {ch.describe()}")
            if k % 10 == 0:
                mode = self.supervisor.mode
                if mode is Mode.FAILSAFE:
                    health = NodeStatus.HEALTH_ERROR
                elif mode is Mode.HOLD or can_.node.silent_mask(now):
                    health = NodeStatus.HEALTH_WARNING
                else:
                    health = NodeStatus.HEALTH_OK
                op = mode in (Mode.ACTIVE, Mode.HOLD, Mode.FAILSAFE)
                can_.node_status(
                    now,
                    health=health,
                    mode=NodeStatus.MODE_OPERATIONAL if op else NodeStatus.MODE_INITIALIZATION,
                    sub_mode=int(mode),
                )
            k += 1
            await asyncio.sleep(0.1)

    async def _recorder_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.recording.flush_period_s)
            self.recorder.flush()

    async def _offboard_loop(self) -> None:
        oc = self.cfg.offboard
        while True:
            await asyncio.sleep(0.1)
            now = self.clock()
            since = self._streaming_since_s
            if self.supervisor.mode is not Mode.ACTIVE or not now - since >= oc.stream_before_s:
                continue
            if self.autopilot_main_mode != PX4_MAIN_MODE_OFFBOARD:
                res = await self.command(MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_MODE_OFFBOARD)
                logger.info("DO_SET_MODE OFFBOARD: %s", res)
                await asyncio.sleep(oc.retry_period_s)
            elif oc.arm and not self.autopilot_armed:
                res = await self.command(MAV_CMD_COMPONENT_ARM_DISARM, 1)
                logger.info("ARM: %s", res)
                await asyncio.sleep(oc.retry_period_s)

    def status_line(self) -> str:
        """One-line summary for STATUS= and the log (the last status period)."""
        w = self._window
        c = self.codec.counters
        per = self.cfg.loop.status_period_s
        rate = w.sent / per
        mean_late = w.late_sum / w.count if w.count else math.nan
        return (
            f"{self.supervisor.mode.name} setpoints {rate:.1f}/s ticks {w.count}"
            f" late mean {mean_late * 1e3:.2f} max {w.late_max * 1e3:.2f} ms"
            f" compute max {w.compute_max * 1e3:.2f} ms solve max {w.solve_max * 1e3:.2f} ms"
            f" overruns {w.overruns} missed {self.ticker.missed_total}"
            f" rtt {self.rtt_s * 1e3:.1f} ms crc {c.crc_errors} garbage {c.garbage_bytes}"
            f" reconnects {max(0, self.transport.counters.connects - 1)}"
        )

    def summary(self) -> str:
        """Totals since start (logged at exit)."""
        c = self.codec.counters
        t = self.transport.counters
        return (
            f"ticks {self.ticker.ticks} missed {self.ticker.missed_total}"
            f" setpoints {self.setpoints_sent} transitions {len(self.transitions)}"
            f" frames_in {c.frames_ok} crc {c.crc_errors} garbage {c.garbage_bytes}"
            f" unknown {c.unknown} dropped_out {t.frames_dropped} connects {t.connects}"
            f" controller_errors {self.controller_errors} tick_errors {self.tick_errors}"
            f" nonfinite_inputs {self.actuators.nonfinite_inputs}"
            f" clamped {self.actuators.clamped_controls} rtt {self.rtt_s * 1e3:.2f} ms"
            f" recorder_overruns {self.recorder.overruns}"
            + ("" if self.can is None else " " + self.can.summary())
        )

    async def _status_loop(self) -> None:
        k = 0
        while True:
            await asyncio.sleep(self.cfg.loop.status_period_s)
            line = self.status_line()
            self.notifier.status(line)
            (logger.info if k % 10 == 0 else logger.debug)("status: %s", line)
            k += 1
            self._window = _Window()
