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
* ``report``: once a second, what was refused since the last report (frames failing the signing
  policy, set-points from untrusted sources, rejected states), one log line and one STATUSTEXT;
* ``can-bus``, ``can``: only with ``[output] backend = "can"`` (:mod:`daemon.can.backend`).

Stopping (:meth:`Daemon.stop`, SIGTERM/SIGINT): the output stops (the setpoint stream ends, a
CAN output sends its stop commands), one last STATUSTEXT, every task is cancelled and awaited for
at most :data:`STOP_TIMEOUT_S`, what is still queued on the link is written for at most
:data:`DRAIN_TIMEOUT_S`, then the link, the output and the recorder close (the tick log, .tlog
and candump log flushed). The .tlog records a sent frame when the link has written it, so it
holds exactly what went out.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from daemon import px4_params, realtime
from daemon.actuators import ActuatorMap
from daemon.can.backend import CanBackend
from daemon.config import DaemonConfig
from daemon.core import ControlCore
from daemon.loop import ControlLoop
from daemon.mavlink_role import MavlinkRole
from daemon.notify import Notifier
from daemon.output import MavlinkOutput, Output
from daemon.px4_params import RotorGeometry, geometry_wanted
from daemon.recorder import Recorder
from daemon.scheduler import LockstepTicker, SimClock, make_ticker
from daemon.signing import Signing, load_key
from daemon.state import StateEstimator
from daemon.supervisor import Mode, Plausibility, Supervisor
from daemon.ticklog import STATUS_CODES
from daemon.transport import SerialTransport

logger = logging.getLogger(__name__)


def rotor_geometry(model: Any) -> list[RotorGeometry] | None:
    """A multirotor model's rotors in PX4's ``CA_ROTORi_*`` terms (None: not a multirotor).

    Duck-typed on ``rotor_positions_frd_m`` (N, 3) and ``moment_ratios_m`` (N,), so that the daemon
    depends on no vehicle class.
    """
    positions = getattr(model, "rotor_positions_frd_m", None)
    km = getattr(model, "moment_ratios_m", None)
    if positions is None or km is None:
        return None
    axes = getattr(model, "rotor_axes_frd", None)
    axes = [(0.0, 0.0, -1.0)] * len(positions) if axes is None else axes
    return [
        RotorGeometry(
            (float(p[0]), float(p[1]), float(p[2])),
            float(k),
            (float(a[0]), float(a[1]), float(a[2])),
        )
        for p, k, a in zip(positions, km, axes, strict=True)
    ]


def _config_text(path: object) -> str | None:
    """The configuration file's text for the tick log's header (None: unreadable)."""
    try:
        return Path(str(path)).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError, ValueError):
        return None


#: Longest wait for the tasks to end once cancelled, s.
STOP_TIMEOUT_S = 1.0
#: Longest wait for the link's write queue to empty at a stop, s.
DRAIN_TIMEOUT_S = 0.2
#: Period of the refusal report, s.
REPORT_PERIOD_S = 1.0


def signing_from_config(cfg: DaemonConfig) -> Signing | None:
    """The signing state of ``[mavlink] signing_key_file`` (relative to the config file's
    folder), or None when it is empty.

    Raises
    ------
    ConfigError
        The key file is unreadable, too open (mode) or malformed.
    """
    name = cfg.mavlink.signing_key_file
    if not name:
        return None
    path = Path(name).expanduser()
    if not path.is_absolute():
        path = Path(cfg.path).parent / path
    return Signing(
        load_key(path),
        link_id=cfg.mavlink.signing_link_id,
        accept_unsigned=cfg.mavlink.accept_unsigned_ids(),
    )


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
        self.period_s = cfg.loop.period_s or float(controller.period_s)
        self.lockstep = cfg.loop.lockstep
        # Lockstep: the daemon's clock is the simulator's (daemon.scheduler.SimClock); the
        # wall clock still measures compute time and latency.
        self.wall_clock = clock
        self.sim_clock = SimClock(clock()) if self.lockstep else None
        self.clock: Callable[[], float] = clock if self.sim_clock is None else self.sim_clock
        clock = self.clock
        self.ticker = make_ticker(lockstep=self.lockstep, period_s=self.period_s, clock=clock)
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
                "config_text": _config_text(cfg.path),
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
            on_written=lambda frame: self.mavlink.frame_written(frame),
        )
        ticker = self.ticker
        self.estimator = StateEstimator(cfg.mavlink.state_source, lockstep=self.lockstep)
        # A multirotor's rotors, checked against the autopilot's CA_ROTOR_* (None: not one).
        self.rotors = rotor_geometry(getattr(controller, "model", None))
        self._sim_anchor: tuple[float, float] | None = None
        self._state_wall_rx_s = math.nan
        self.mavlink = MavlinkRole(
            config=cfg.mavlink,
            link=self.transport,
            link_timeout_s=cfg.supervisor.link_timeout_s,
            healthy=self.healthy,
            record=self.recorder.raw,
            on_state=ticker.notify if isinstance(ticker, LockstepTicker) else ticker.observe,
            on_position_target=lambda *target: self.loop.on_position_target(*target),
            offboard=cfg.offboard,
            supervisor_active=lambda: self.supervisor.mode is Mode.ACTIVE,
            streaming_since_s=lambda: self.loop.streaming_since_s,
            clock=clock,
            signing=signing_from_config(cfg),
            # Lockstep: the simulator's clock is decoupled from ours (daemon.state).
            estimator=self.estimator,
            unix_clock=self._lockstep_unix_s if self.lockstep else time.time,
            on_params=self._on_autopilot_params,
            sim_clock=self.sim_clock,
            on_beacon=ticker.beacon if isinstance(ticker, LockstepTicker) else None,
            on_state_wall=self._note_state_wall,
            extra_params=None if self.rotors is None else geometry_wanted(len(self.rotors)),
            on_extra_params=None if self.rotors is None else self._on_autopilot_geometry,
            on_params_wanted=None if self.rotors is None else self._geometry_unknown,
        )
        self.supervisor = Supervisor.from_config(cfg.supervisor)
        self.core = ControlCore(
            controller=controller,
            actuators=actuators,
            supervisor=self.supervisor,
            plausibility=Plausibility.from_config(cfg.supervisor),
            reference=cfg.reference,
        )
        self._geometry_unknown()
        self.can: CanBackend | None = None
        self.output: Output
        if cfg.output.backend == "can":
            self.can = CanBackend.for_actuators(
                cfg.can, actuators, start_s=clock(), clock=self.sim_clock
            )
            self.output = self.can
        else:
            self.output = MavlinkOutput(actuators, self.mavlink.send_actuator_targets)
        self.loop = ControlLoop(
            ticker=ticker,
            core=self.core,
            output=self.output,
            actuators=actuators,
            estimator=self.estimator,
            recorder=self.recorder,
            notifier=self.notifier,
            link_up=self.mavlink.link_up,
            send_statustext=self.mavlink.send_statustext,
            clock=clock,
            period_s=self.period_s,
            perf_clock=self.wall_clock,
            state_wall_rx_s=(lambda: self._state_wall_rx_s) if self.lockstep else None,
            lockstep_ack=self.mavlink.send_lockstep_ack if self.lockstep else None,
        )
        self._stop = asyncio.Event()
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
            ("control", self.loop.run),
            ("heartbeat", role.heartbeat_loop),
            ("streams", role.streams_loop),
            ("params", role.params_loop),
            ("timesync", role.timesync_loop),
            ("recorder", self._recorder_loop),
            ("status", self._status_loop),
            ("report", self._report_loop),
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
                link_task = tg.create_task(self.transport.run(), name="transport")
                tasks = [tg.create_task(self._guard(body), name=name) for name, body in loops]
                await self._stop.wait()
                logger.info("stopping: setpoint stream ends now")
                self.output.stop()
                self.notifier.stopping()
                role.send_statustext(5, "ihmpcd: stopping")
                for t in tasks:
                    t.cancel()
                _, late = await asyncio.wait(tasks, timeout=STOP_TIMEOUT_S)
                if late:
                    logger.error(
                        "stopping: tasks %s did not end within %.1f s",
                        ", ".join(sorted(t.get_name() for t in late)),
                        STOP_TIMEOUT_S,
                    )
                if not await self.transport.drain(DRAIN_TIMEOUT_S):
                    logger.warning("stopping: link write queue not drained; rest dropped")
                self.transport.close()
                link_task.cancel()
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

    def _on_autopilot_params(self, values: dict[str, float | int], missing: list[str]) -> None:
        """The PX4 parameters read: log them; a disagreement is a WARNING and a STATUSTEXT."""
        shown = ", ".join(f"{k} {v:g}" for k, v in values.items())
        logger.info(
            "autopilot parameters: %s%s",
            shown or "none",
            f" (no answer: {', '.join(missing)})" if missing else "",
        )
        findings = px4_params.check(
            values,
            hold_max_s=self.cfg.supervisor.hold_max_s,
            autopilot_system_id=self.cfg.mavlink.autopilot_system_id,
        )
        self._report(findings)

    def _geometry_unknown(self) -> None:
        """A multirotor does not fly before the autopilot's geometry has been compared: at
        start, and again whenever the parameters are read anew (the link came back or the
        autopilot rebooted: it may be another vehicle)."""
        if self.rotors is not None:
            self.core.inhibited = "waiting for the autopilot's rotor geometry (CA_ROTOR_*)"

    def _on_autopilot_geometry(self, values: dict[str, float | int], missing: list[str]) -> None:
        """A multirotor's CA_ROTOR_* read (first, before the other parameters): the daemon flies
        only when they agree with the configuration (``ControlCore.inhibited``)."""
        assert self.rotors is not None
        mc = self.cfg.mavlink
        geometry = px4_params.check_geometry(
            values,
            self.rotors,
            position_tolerance_m=mc.geometry_position_tolerance_m,
            km_tolerance=mc.geometry_km_tolerance,
        )
        blocking = [f for f in geometry if f.blocking]
        self.core.inhibited = (
            None if not blocking else "rotor geometry: " + "; ".join(f.short for f in blocking)
        )
        if not geometry:
            logger.info("autopilot rotor geometry matches the configuration's")
        self._report(geometry)

    def _report(self, findings: list[px4_params.Finding]) -> None:
        """Each finding a log line and a STATUSTEXT: ERROR/CRITICAL when it stops the flight."""
        for f in findings:
            logger.log(logging.ERROR if f.blocking else logging.WARNING, "%s", f.text)
            self.mavlink.send_statustext(2 if f.blocking else 4, "ihmpcd: " + f.short)

    def _note_state_wall(self, t_wall_s: float) -> None:
        self._state_wall_rx_s = t_wall_s

    def _lockstep_unix_s(self) -> float:
        """The .tlog's clock in lockstep: the simulation's, as wall time.

        In lockstep the simulator's time runs as fast as we answer, so wall-clock stamps would
        squeeze a 5 s flight into the second it took (log tools then show 1 s of OFFBOARD).
        A frame is stamped with the wall time at start plus the simulator time elapsed since.
        """
        assert self.sim_clock is not None
        if self._sim_anchor is None:
            self._sim_anchor = (time.time(), self.sim_clock())
        unix0, sim0_s = self._sim_anchor
        return unix0 + (self.sim_clock() - sim0_s)

    def healthy(self, now_s: float) -> bool:
        """The loop ticks (last tick within 5 periods) and is not in FAILSAFE."""
        return (
            now_s - self.loop.last_tick_s < 5 * self.period_s + 0.5 * self.lockstep
            and self.supervisor.mode is not Mode.FAILSAFE
        )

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
        """Hand records to the writer; a write failure and its end each get one STATUSTEXT."""
        while True:
            await asyncio.sleep(self.cfg.recording.flush_period_s)
            self.recorder.flush()
            for ev in self.recorder.poll_events():
                self.mavlink.send_statustext(3 if ev.failing else 5, "ihmpcd: " + ev.text)

    async def _report_loop(self) -> None:
        """Once a second: what was refused since the last report, one line and one STATUSTEXT."""
        role = self.mavlink
        last_refused = (0, 0, 0)
        last_untrusted = 0
        while True:
            await asyncio.sleep(REPORT_PERIOD_S)
            parts: list[str] = []
            short: list[str] = []
            if role.signing is not None:
                c = role.signing.counters
                now = (c.unsigned, c.bad_signature, c.replayed)
                d = [a - b for a, b in zip(now, last_refused, strict=True)]
                last_refused = now
                if any(d):
                    parts.append(
                        f"frames refused: {d[0]} unsigned, {d[1]} bad signature, {d[2]} replayed"
                    )
                    short.append(f"{sum(d)} unsigned/forged")
            n = role.untrusted_setpoints - last_untrusted
            last_untrusted = role.untrusted_setpoints
            if n:
                src = role.last_untrusted_source or (0, 0)
                parts.append(f"{n} set-points from untrusted sources (last {src[0]}/{src[1]})")
                short.append(f"{n} untrusted setpoints")
            rejected = self.estimator.take_rejections()
            if rejected:
                what = ", ".join(f"{k} {v}" for k, v in sorted(rejected.items()))
                parts.append(f"states rejected: {what}")
                short.append(f"{sum(rejected.values())} bad states")
            if parts:
                logger.warning("in the last %.0f s: %s", REPORT_PERIOD_S, "; ".join(parts))
                role.send_statustext(4, "ihmpcd refused " + ", ".join(short))

    def status_line(self) -> str:
        """One-line summary for STATUS= and the log (the last status period)."""
        c = self.mavlink.counters
        return (
            f"{self.supervisor.mode.name} {self.loop.window_line(self.cfg.loop.status_period_s)}"
            f" missed {self.ticker.missed_total} rtt {self.mavlink.rtt_s * 1e3:.1f} ms"
            f" crc {c.crc_errors} garbage {c.garbage_bytes}"
            f" reconnects {max(0, self.transport.counters.connects - 1)}"
            f" untrusted {self.mavlink.untrusted_setpoints}"
            + self._signing_figures()
            + self._recording_figures()
        )

    def _recording_figures(self) -> str:
        h = self.recorder.health()
        if not (h.failing or h.write_errors):
            return ""
        flag = " RECORDING FAILING" if h.failing else " recording"
        return f"{flag} (errors {h.write_errors}, records lost {h.records_lost}: {h.last_error})"

    def _signing_figures(self) -> str:
        sig = self.mavlink.signing
        if sig is None:
            return ""
        c = sig.counters
        return (
            f" signed {c.signed} unsigned_ok {c.unsigned_accepted} refused {c.unsigned}"
            f"/{c.bad_signature}/{c.replayed} (unsigned/bad/replayed)"
        )

    def summary(self) -> str:
        """Totals since start (logged at exit)."""
        c = self.mavlink.counters
        t = self.transport.counters
        rec = self.recorder.health()
        return (
            f"ticks {self.ticker.ticks} missed {self.ticker.missed_total}"
            f" setpoints {self.loop.setpoints_sent} transitions {len(self.loop.transitions)}"
            f" frames_in {c.frames_ok} crc {c.crc_errors} garbage {c.garbage_bytes}"
            f" unknown {c.unknown} dropped_out {t.frames_dropped} connects {t.connects}"
            f" controller_errors {self.core.controller_errors} tick_errors {self.loop.tick_errors}"
            f" nonfinite_inputs {self.actuators.nonfinite_inputs}"
            f" clamped {self.actuators.clamped_controls} rtt {self.mavlink.rtt_s * 1e3:.2f} ms"
            f" recorder_overruns {self.recorder.overruns}"
            f" records_written {rec.records_written} records_lost {rec.records_lost}"
            f" frames_lost {rec.frames_lost} write_errors {rec.write_errors}"
            + (f" ({rec.last_error})" if rec.write_errors else "")
            + f" untrusted_setpoints {self.mavlink.untrusted_setpoints}"
            f" states_rejected {self.estimator.rejected}"
            + self._signing_figures()
            + (" " + self.output.summary()).rstrip()
        )

    async def _status_loop(self) -> None:
        k = 0
        while True:
            await asyncio.sleep(self.cfg.loop.status_period_s)
            line = self.status_line()
            self.notifier.status(line)
            (logger.info if k % 10 == 0 else logger.debug)("status: %s", line)
            k += 1
            self.loop.new_window()
