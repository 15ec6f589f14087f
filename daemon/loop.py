"""The control task: ticks from the scheduler through the control core to the output.

:class:`ControlLoop` is the I/O shell around :class:`daemon.core.ControlCore`: on each tick it
takes the freshest state (and its age) from the estimator, steps the core, sends the command
through the :class:`daemon.output.Output` (or lets the output run its FAILSAFE), completes the
tick record (timing, sent, latency, the output's status; a :class:`daemon.ticklog.TickRow`, one
packed struct in the recorder's ring) and commits it, announces supervisor
transitions (log line and STATUSTEXT, through a token bucket), pings the systemd watchdog only
for an on-time tick, and keeps the status period's statistics.

Every supervisor transition, estimator reset and set-point change also goes to the recorder's
events file with its reason; a transition within :data:`RESET_CAUSE_S` after an estimator reset
names it (the step the reset made is the likely cause).

In lockstep the loop's clock is the simulator's (:class:`daemon.scheduler.SimClock`), so compute
time and latency are measured on ``perf_clock`` (the wall clock) instead, and a tick that sends
no setpoint is acknowledged (``lockstep_ack``) so that the simulator steps on.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np

from daemon.actuators import ActuatorMap
from daemon.core import ControlCore
from daemon.notify import Notifier
from daemon.output import Output
from daemon.recorder import Recorder
from daemon.scheduler import DeadlineScheduler, LockstepTicker, TickTiming
from daemon.state import EstimatorReset, StateEstimator, state_vector
from daemon.supervisor import EventLimiter, Mode, Transition
from daemon.ticklog import TickRow

logger = logging.getLogger(__name__)

_SEVERITY = {Mode.WAIT_LINK: 5, Mode.WAIT_STATE: 5, Mode.ACTIVE: 6, Mode.HOLD: 4, Mode.FAILSAFE: 2}
"""STATUSTEXT severity per mode: NOTICE, INFO (ACTIVE), WARNING (HOLD), CRITICAL (FAILSAFE)."""


RESET_CAUSE_S = 1.0
"""A transition this soon after an estimator reset names the reset as its likely cause, s."""


def _with_suffix(text: str, suffix: str) -> str:
    """``text`` cut so that ``suffix`` (a limiter's suppressed count) still fits a STATUSTEXT."""
    return text[: 50 - len(suffix)] + suffix


class _Window:
    """Per-status-period timing statistics of the tick (no allocation per tick)."""

    __slots__ = ("compute_max", "count", "late_max", "late_sum", "overruns", "sent", "solve_max")

    def __init__(self) -> None:
        self.count = self.sent = self.overruns = 0
        self.late_sum = self.late_max = self.compute_max = self.solve_max = 0.0


class ControlLoop:
    """The control task (see the module docstring).

    Parameters
    ----------
    ticker : DeadlineScheduler or LockstepTicker
        Where ticks come from.
    core : ControlCore
        The pure tick.
    output : Output
        Where commands go.
    actuators : ActuatorMap
        For the record's normalised controls of a FAILSAFE command.
    estimator : StateEstimator
        The freshest state.
    recorder : Recorder
        The tick log.
    notifier : Notifier
        sd_notify (READY, STATUS, WATCHDOG).
    link_up : callable
        ``link_up(now_s)``.
    send_statustext : callable
        ``send_statustext(severity, text)``.
    clock : callable
        Monotonic clock, s.
    period_s : float
        Tick period, s (on time: compute shorter than it).
    perf_clock : callable, optional
        Wall clock for compute time and latency, s (default: ``clock``).
    state_wall_rx_s : callable, optional
        With ``perf_clock``: the wall receive time of the newest state, s (for the latency).
    lockstep_ack : callable, optional
        ``lockstep_ack(tick, now_s)`` after a tick that sent no setpoint (lockstep).
    """

    def __init__(
        self,
        *,
        ticker: DeadlineScheduler | LockstepTicker,
        core: ControlCore,
        output: Output,
        actuators: ActuatorMap,
        estimator: StateEstimator,
        recorder: Recorder,
        notifier: Notifier,
        link_up: Callable[[float], bool],
        send_statustext: Callable[[int, str], None],
        clock: Callable[[], float],
        period_s: float,
        perf_clock: Callable[[], float] | None = None,
        state_wall_rx_s: Callable[[], float] | None = None,
        lockstep_ack: Callable[[int, float], None] | None = None,
    ) -> None:
        self.ticker = ticker
        self.perf_clock = clock if perf_clock is None else perf_clock
        self._state_wall_rx_s = state_wall_rx_s
        self._lockstep_ack = lockstep_ack
        self.last_reset: EstimatorReset | None = None
        """The autopilot's last estimator reset seen (its ``t_rx_s`` on this clock)."""
        self.core = core
        self.supervisor = core.supervisor
        self.output = output
        self.actuators = actuators
        self.estimator = estimator
        self.recorder = recorder
        self.notifier = notifier
        self.link_up = link_up
        self._statustext = send_statustext
        self.clock = clock
        self.period_s = period_s
        self._events = EventLimiter(min_interval_s=1.0, burst=5)
        # Set-point events (refused or new) have their own bucket: a client streaming them at
        # 100 Hz must not flood the uplink with STATUSTEXT nor hide supervisor transitions.
        self._setpoint_events = EventLimiter(min_interval_s=1.0, burst=5)
        self._state_vec = np.zeros(12)
        self._row = TickRow()  # this tick's record, packed into the recorder's ring at its end
        self.streaming_since_s = math.nan
        """Since when setpoints have been sent without a gap (monotonic s; NaN: not)."""
        self.last_tick_s = -math.inf
        self._last_wd_s = -math.inf
        self._ready_sent = False
        self.tick_errors = 0
        self.setpoints_sent = 0
        self.setpoint_refusals = 0
        self.window = _Window()
        self.transitions: list[Transition] = []

    async def run(self) -> None:
        """Tick forever; a tick that raises is logged (rate-limited) and counted."""
        ticker = self.ticker
        while True:
            timing = await ticker.wait()
            try:
                self.tick(timing)
            except Exception:  # the loop never dies of a tick
                self.tick_errors += 1
                if self.tick_errors <= 10 or self.tick_errors % 1000 == 0:
                    logger.exception("tick %d failed (%d so far)", timing.index, self.tick_errors)
                if self._lockstep_ack is not None:  # the simulator must not wait on a failed tick
                    self._lockstep_ack(timing.index, timing.start_s)

    def tick(self, timing: TickTiming) -> None:
        """One tick at ``timing`` (:meth:`run` calls it; benchmarks/daemon_ticks.py too)."""
        now = timing.start_s
        wall0 = self.perf_clock()
        self.last_tick_s = now
        estimator = self.estimator
        if estimator.pending_reset is not None:
            self._on_reset(estimator.take_reset(), now)
        state = estimator.latest
        age = None if state is None else now - state.t_rx_s
        if state is not None:
            state_vector(state, self._state_vec)
        row = self._row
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
        t_done = self.perf_clock()
        if sent:
            self.setpoints_sent += 1
            if self.streaming_since_s != self.streaming_since_s:  # NaN: not streaming yet
                self.streaming_since_s = now
        else:
            self.streaming_since_s = math.nan
        compute = t_done - wall0
        row["tick"] = timing.index
        row["sent"] = sent
        missed = timing.missed
        row["missed"] = missed if missed < 65535 else 65535
        row["lateness_s"] = timing.lateness_s
        row["compute_s"] = compute
        if not sent or state is None:
            row["latency_s"] = math.nan
        elif self._state_wall_rx_s is None:
            row["latency_s"] = compute + (now - state.t_rx_s)
        else:
            row["latency_s"] = t_done - self._state_wall_rx_s()
        self.output.fill_status(row, now)
        self.recorder.commit_row(row)
        if not sent and self._lockstep_ack is not None:
            self._lockstep_ack(timing.index, now)
        self._account(timing, compute, sent, row["solve_time_s"])  # a float (the TickRow's)

    def _account(self, timing: TickTiming, compute: float, sent: bool, solve_s: float) -> None:
        """Statistics of the status period and the watchdog (only for an on-time tick)."""
        w = self.window
        w.count += 1
        w.sent += sent
        late = timing.lateness_s
        w.late_sum += late
        # Comparisons, not max(): a builtin call per figure costs more than the rest.
        if late > w.late_max:
            w.late_max = late
        if compute > w.compute_max:
            w.compute_max = compute
        if solve_s > w.solve_max:  # False for NaN (no solve)
            w.solve_max = solve_s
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
        self._statustext(_SEVERITY[mode], _with_suffix(text, extra))

    def _on_reset(self, reset: EstimatorReset | None, now_s: float) -> None:
        """An estimator reset of the autopilot: logged, announced, recorded."""
        if reset is None:
            return
        self.last_reset = reset
        text = reset.describe()
        self.recorder.event(now_s, "estimator_reset", text=text)
        if self._events.allow(now_s):
            logger.warning("autopilot %s%s", text, self._events.suffix())
            self._statustext(4, "ihmpcd: autopilot estimator reset")

    def _cause(self, tr: Transition) -> str:
        """The transition's reason, naming a recent estimator reset as its likely cause."""
        reset = self.last_reset
        if reset is None or not 0.0 <= tr.t_s - reset.t_rx_s <= RESET_CAUSE_S:
            return tr.reason
        return f"{tr.reason} ({tr.t_s - reset.t_rx_s:.2f} s after an {reset.describe()})"

    def _on_transition(self, tr: Transition) -> None:
        reason = self._cause(tr)
        if reason is not tr.reason:
            tr = Transition(tr.t_s, tr.old, tr.new, reason)
        self.transitions.append(tr)
        self.recorder.event(tr.t_s, "transition", old=tr.old.name, new=tr.new.name, reason=reason)
        self._announce(tr.new, tr.reason, tr.t_s, tr.old)
        if tr.new is Mode.ACTIVE and not self._ready_sent:
            self._ready_sent = True
            self.notifier.ready("link and state up: ACTIVE")
        self.output.on_mode(tr.new, tr.t_s)
        self.notifier.status(f"{tr.new.name}: {tr.reason}")

    def on_position_target(
        self, position_ned_m: tuple[float, float, float], yaw_rad: float | None, frame: int,
        type_mask: int,
    ) -> None:  # fmt: skip
        """A SET_POSITION_TARGET_LOCAL_NED addressed to us: to the core, refusals and new
        set-points logged and announced."""
        core = self.core
        before = core.setpoint
        why = core.request_setpoint(
            position_ned_m,
            yaw_rad,
            frame=frame,
            type_mask=type_mask,
        )
        if why is None and (core.setpoint is before or core.setpoint == before):
            return  # the same set-point again (a client streaming it): nothing to say
        if why is not None:
            self.setpoint_refusals += 1
        else:
            pos = core.setpoint.position_ned_m
            self.recorder.event(
                self.clock(), "setpoint", text=f"{pos} yaw {core.setpoint.yaw_rad:.4f} rad"
            )
        limiter = self._setpoint_events
        if not limiter.allow(self.clock()):
            return
        extra = limiter.suffix()
        if why is not None:
            self.recorder.event(self.clock(), "setpoint_refused", text=why)
            logger.warning("set-point refused: %s%s", why, extra)
            text = f"ihmpcd: setpoint refused: {why}"
            self._statustext(4, _with_suffix(text, extra))
        else:
            pos = core.setpoint.position_ned_m
            logger.info("new set-point %s yaw %.3f rad%s", pos, core.setpoint.yaw_rad, extra)
            text = f"ihmpcd: setpoint {pos[0]:.2f} {pos[1]:.2f} {pos[2]:.2f}"
            self._statustext(6, _with_suffix(text, extra))

    def window_line(self, period_s: float) -> str:
        """The status period's figures (set-point rate, ticks, lateness, compute, solve)."""
        w = self.window
        mean_late = w.late_sum / w.count if w.count else math.nan
        return (
            f"setpoints {w.sent / period_s:.1f}/s ticks {w.count}"
            f" late mean {mean_late * 1e3:.2f} max {w.late_max * 1e3:.2f} ms"
            f" compute max {w.compute_max * 1e3:.2f} ms solve max {w.solve_max * 1e3:.2f} ms"
            f" overruns {w.overruns}"
        )

    def new_window(self) -> None:
        """Start a new status period."""
        self.window = _Window()
