"""The daemon's wiring: link, MAVLink role, control core, output, recording, systemd.

:class:`Daemon` only moves bytes and time. It runs named tasks in one
:class:`asyncio.TaskGroup`:

* ``transport``: opens the serial device and reopens it when it vanishes; received bytes go to
  the MAVLink role (:class:`daemon.mavlink_role.MavlinkRole`) in the reader callback;
* ``control``: the tick (clock deadlines, or lockstep on each new state) — the freshest state
  into :meth:`daemon.core.ControlCore.tick` (supervisor, controller, final clamp), its command to
  the :class:`daemon.output.Output`, the tick record to the recorder;
* ``heartbeat``, ``streams``, ``timesync``, ``offboard``: the MAVLink role's loops (1 Hz
  HEARTBEAT only while the loop is healthy; MAV_CMD_SET_MESSAGE_INTERVAL; TIMESYNC; the
  OFFBOARD/arm handshake, only with ``[offboard] enable``);
* ``recorder``: hands buffered records to the writer thread;
* ``status``: STATUS= for systemd and a periodic log line;
* ``can-bus``, ``can``: only with ``[output] backend = "can"`` (:mod:`daemon.can.backend`).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np

from daemon import realtime
from daemon.actuators import ActuatorMap
from daemon.can.backend import CanBackend
from daemon.config import DaemonConfig
from daemon.core import ControlCore
from daemon.mavlink_role import MavlinkRole
from daemon.notify import Notifier
from daemon.output import MavlinkOutput, Output
from daemon.recorder import STATUS_CODES, Recorder
from daemon.scheduler import DeadlineScheduler, LockstepTicker, TickTiming
from daemon.state import state_vector
from daemon.supervisor import EventLimiter, Mode, Plausibility, Supervisor, Transition
from daemon.transport import SerialTransport

logger = logging.getLogger(__name__)

_SEVERITY = {Mode.WAIT_LINK: 5, Mode.WAIT_STATE: 5, Mode.ACTIVE: 6, Mode.HOLD: 4, Mode.FAILSAFE: 2}
"""STATUSTEXT severity per mode: NOTICE, INFO (ACTIVE), WARNING (HOLD), CRITICAL (FAILSAFE)."""


class _Window:
    """Per-status-period timing statistics of the tick (no allocation per tick)."""

    __slots__ = ("compute_max", "count", "late_max", "late_sum", "overruns", "sent", "solve_max")

    def __init__(self) -> None:
        self.count = self.sent = self.overruns = 0
        self.late_sum = self.late_max = self.compute_max = self.solve_max = 0.0


class Daemon:
    """The companion-computer daemon.

    Parameters
    ----------
    cfg : DaemonConfig
        Validated configuration (flags already applied).
    controller : object
        ``mpc.Controller`` (``step``, ``predicted_input``, ``reset``, ``period_s``).
    actuators : ActuatorMap
        Thrust vectors → physical commands, with the final clamp.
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
        self.actuators = actuators
        self.notifier = notifier if notifier is not None else Notifier.from_env()
        self.clock = clock
        self.period_s = cfg.loop.period_s or float(controller.period_s)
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
        self.recorder = Recorder(
            cfg.recording.log_dir or None,
            tick_log=cfg.recording.tick_log,
            tlog=cfg.recording.tlog,
            fsync_period_s=cfg.recording.fsync_period_s,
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
        self.transport = SerialTransport(
            device=cfg.link.device,
            baud=cfg.link.baud,
            on_data=lambda data, t_rx_s: self.mavlink.feed(data, t_rx_s),
            on_connection=lambda connected: self.mavlink.on_connection(connected),
            backoff_initial_s=cfg.link.reconnect_initial_s,
            backoff_max_s=cfg.link.reconnect_max_s,
            max_queued_bytes=cfg.link.write_queue_bytes,
        )
        ticker = self.ticker
        self.mavlink = MavlinkRole(
            config=cfg.mavlink,
            link=self.transport,
            link_timeout_s=cfg.supervisor.link_timeout_s,
            healthy=self.healthy,
            record=self.recorder.raw,
            on_state=ticker.notify if isinstance(ticker, LockstepTicker) else ticker.observe,
            on_position_target=self._on_position_target,
            offboard=cfg.offboard,
            supervisor_active=lambda: self.supervisor.mode is Mode.ACTIVE,
            streaming_since_s=lambda: self._streaming_since_s,
            clock=clock,
        )
        self.estimator = self.mavlink.estimator
        self.supervisor = Supervisor.from_config(cfg.supervisor)
        self.core = ControlCore(
            controller=controller,
            actuators=actuators,
            supervisor=self.supervisor,
            plausibility=Plausibility.from_config(cfg.supervisor),
            reference=cfg.reference,
        )
        self._events = EventLimiter(min_interval_s=1.0, burst=5)
        self.can: CanBackend | None = None
        self.output: Output
        if cfg.output.backend == "can":
            _, failsafe = actuators.command(actuators.trim_u * cfg.can.failsafe_thrust_fraction)
            self.can = CanBackend(
                cfg.can,
                max_thrust_n=actuators.max_thrust_n,
                max_flap_rad=actuators.max_flap_rad,
                failsafe_command=failsafe,
                start_s=clock(),
            )
            self.output = self.can
        else:
            self.output = MavlinkOutput(actuators, self.mavlink.send_actuator_targets)
        self._state_vec = np.zeros(12)
        self._streaming_since_s = math.nan
        self._last_tick_s = -math.inf
        self._last_wd_s = -math.inf
        self._ready_sent = False
        self.tick_errors = 0
        self.setpoints_sent = 0
        self.setpoint_refusals = 0
        self._window = _Window()
        self._stop = asyncio.Event()
        self.transitions: list[Transition] = []
        self.realtime_report: list[str] = []

    # ================================================================= lifecycle
    def stop(self) -> None:
        """Ask the daemon to stop (signal handlers call this)."""
        self._stop.set()

    async def run(self) -> None:
        """Run until :meth:`stop`; then stop the output, flush logs and return."""
        self.realtime_report = realtime.apply(self.cfg.realtime)
        logger.info(
            "ihmpcd: %s at %d baud, period %.1f ms%s, autopilot %d/%d, logs %s",
            self.cfg.link.device,
            self.cfg.link.baud,
            self.period_s * 1e3,
            " (lockstep)" if self.lockstep else "",
            *self.mavlink.autopilot,
            self.recorder.directory or "off",
        )
        self.notifier.status("waiting for link")
        role = self.mavlink
        loops: list[tuple[str, Callable[[], Awaitable[None]]]] = [
            ("control", self._control_loop),
            ("heartbeat", role.heartbeat_loop),
            ("streams", role.streams_loop),
            ("timesync", role.timesync_loop),
            ("recorder", self._recorder_loop),
            ("status", self._status_loop),
        ]
        if self.can is not None:
            stem = (self.recorder.tick_path or self.recorder.tlog_path or Path("ihmpcd")).stem
            self.can.start_recording(self.recorder.directory, stem)
            logger.info(
                "output: DroneCAN on %s %s, node %d (no SET_ACTUATOR_CONTROL_TARGET)",
                self.cfg.can.interface,
                self.cfg.can.channel,
                self.cfg.can.node_id,
            )
            loops += [("can-bus", self.can.maintain), ("can", self._can_loop)]
            if self.cfg.offboard.enable:
                logger.info("output can: [offboard] not used (no autopilot on the path)")
        elif self.cfg.offboard.enable:
            loops.append(("offboard", role.offboard_loop))
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(self.transport.run(), name="transport")]
                tasks += [tg.create_task(self._guard(body), name=name) for name, body in loops]
                await self._stop.wait()
                logger.info("stopping: setpoint stream ends now")
                self.output.stop()
                self.notifier.stopping()
                role.send_statustext(5, "ihmpcd: stopping")
                for t in tasks:
                    t.cancel()
                self.transport.close()
        finally:
            self.transport.close()
            self.output.close()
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

    def link_up(self, now_s: float) -> bool:
        """The device is open and the autopilot's HEARTBEAT is recent."""
        return self.mavlink.link_up(now_s)

    def healthy(self, now_s: float) -> bool:
        """The loop ticks (last tick within 5 periods) and is not in FAILSAFE."""
        return (
            now_s - self._last_tick_s < 5 * self.period_s + 0.5 * self.lockstep
            and self.supervisor.mode is not Mode.FAILSAFE
        )

    # ================================================================= set-points
    def _on_position_target(
        self, position_ned_m: tuple[float, float, float], yaw_rad: float | None, frame: int,
        type_mask: int,
    ) -> None:  # fmt: skip
        core = self.core
        before = core.setpoint
        why = core.request_setpoint(
            position_ned_m,
            math.nan if yaw_rad is None else yaw_rad,  # YAW_IGNORE is in type_mask
            frame=frame,
            type_mask=type_mask,
        )
        if why is not None:
            self.setpoint_refusals += 1
            logger.warning("set-point refused: %s", why)
            self.mavlink.send_statustext(4, f"ihmpcd: setpoint refused: {why}")
        elif core.setpoint != before:
            pos = core.setpoint.position_ned_m
            logger.info("new set-point %s yaw %.3f rad", pos, core.setpoint.yaw_rad)
            self.mavlink.send_statustext(
                6, f"ihmpcd: setpoint {pos[0]:.2f} {pos[1]:.2f} {pos[2]:.2f}"
            )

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
        state = self.estimator.latest
        age = None if state is None else now - state.t_rx_s
        if state is not None:
            state_vector(state, self._state_vec)
        row = self.recorder.next_row()
        result = self.core.tick(
            now,
            state=None if state is None else self._state_vec,
            state_age_s=age,
            link_up=self.link_up(now),
            row=row,
        )
        if result.transition is not None:
            self._on_transition(result.transition)
        elif self._events.due(now):
            self._announce(result.mode, self.supervisor.reason, now)
        sent = False
        if result.command is not None:
            sent = self.output.send(result.command, now)
        elif result.failsafe:
            command, sent = self.output.failsafe(now)
            if command is not None:
                row["actuators"] = self.actuators.controls(command)
        t_done = self.clock()
        if sent:
            self.setpoints_sent += 1
            if math.isnan(self._streaming_since_s):
                self._streaming_since_s = now
        else:
            self._streaming_since_s = math.nan
        compute = t_done - now
        row["tick"] = timing.index
        row["sent"] = sent
        row["missed"] = min(timing.missed, 65535)
        row["lateness_s"] = timing.lateness_s
        row["compute_s"] = compute
        row["latency_s"] = t_done - state.t_rx_s if (sent and state is not None) else math.nan
        self.output.fill_status(row, now)
        self.recorder.commit()
        self._account(timing, compute, sent, float(row["solve_time_s"]))

    def _account(self, timing: TickTiming, compute: float, sent: bool, solve_s: float) -> None:
        """Statistics of the status period and the watchdog (only for an on-time tick)."""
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
        now = timing.start_s
        if (
            on_time
            and n.watchdog_interval_s > 0
            and now - self._last_wd_s >= 0.5 * n.watchdog_interval_s
        ):
            n.watchdog()
            self._last_wd_s = now

    def _announce(self, mode: Mode, reason: str, now_s: float, old: Mode | None = None) -> None:
        """One log line and one STATUSTEXT, as the limiter allows (a burst, then one a second);
        what a flood hid is counted in the next one (and a last one follows once it ends)."""
        if not self._events.allow(now_s):
            return
        extra = self._events.suffix()
        level = logging.WARNING if mode in (Mode.HOLD, Mode.FAILSAFE) else logging.INFO
        came = f"{old.name} -> " if old is not None else "now "
        logger.log(level, "supervisor %s%s: %s%s", came, mode.name, reason, extra)
        text = f"ihmpcd {mode.name}: {reason}"
        self.mavlink.send_statustext(_SEVERITY[mode], text[: 50 - len(extra)] + extra)

    def _on_transition(self, tr: Transition) -> None:
        self.transitions.append(tr)
        self._announce(tr.new, tr.reason, tr.t_s, tr.old)
        if tr.new is Mode.ACTIVE and not self._ready_sent:
            self._ready_sent = True
            self.notifier.ready("link and state up: ACTIVE")
        self.output.on_mode(tr.new, tr.t_s)
        self.notifier.status(f"{tr.new.name}: {tr.reason}")

    # ================================================================= background
    async def _can_loop(self) -> None:
        can_ = self.can
        assert can_ is not None
        await can_.status_loop(
            clock=self.clock,
            mode=lambda: self.supervisor.mode,
            announce=self.mavlink.send_statustext,
        )

    async def _recorder_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.recording.flush_period_s)
            self.recorder.flush()

    def status_line(self) -> str:
        """One-line summary for STATUS= and the log (the last status period)."""
        w = self._window
        c = self.mavlink.counters
        per = self.cfg.loop.status_period_s
        rate = w.sent / per
        mean_late = w.late_sum / w.count if w.count else math.nan
        return (
            f"{self.supervisor.mode.name} setpoints {rate:.1f}/s ticks {w.count}"
            f" late mean {mean_late * 1e3:.2f} max {w.late_max * 1e3:.2f} ms"
            f" compute max {w.compute_max * 1e3:.2f} ms solve max {w.solve_max * 1e3:.2f} ms"
            f" overruns {w.overruns} missed {self.ticker.missed_total}"
            f" rtt {self.mavlink.rtt_s * 1e3:.1f} ms crc {c.crc_errors} garbage {c.garbage_bytes}"
            f" reconnects {max(0, self.transport.counters.connects - 1)}"
        )

    def summary(self) -> str:
        """Totals since start (logged at exit)."""
        c = self.mavlink.counters
        t = self.transport.counters
        return (
            f"ticks {self.ticker.ticks} missed {self.ticker.missed_total}"
            f" setpoints {self.setpoints_sent} transitions {len(self.transitions)}"
            f" frames_in {c.frames_ok} crc {c.crc_errors} garbage {c.garbage_bytes}"
            f" unknown {c.unknown} dropped_out {t.frames_dropped} connects {t.connects}"
            f" controller_errors {self.core.controller_errors} tick_errors {self.tick_errors}"
            f" nonfinite_inputs {self.actuators.nonfinite_inputs}"
            f" clamped {self.actuators.clamped_controls} rtt {self.mavlink.rtt_s * 1e3:.2f} ms"
            f" recorder_overruns {self.recorder.overruns}" + (" " + self.output.summary()).rstrip()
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
