"""Tick sources: deadline scheduling on the monotonic clock, and lockstep.

:class:`DeadlineScheduler` keeps deadlines ``t_k = t_0 + k·period``: the next deadline is
``next += period``, never "wake-up time + period", so lateness does not accumulate. When
a tick comes later than a whole period, the deadlines it overran are counted as missed
and skipped — the loop does one tick now and then returns to the grid; it never runs a
burst of catch-up ticks (bunched setpoints would arrive at the autopilot together).

:class:`LockstepTicker` ticks on each new state instead (the SITL's deterministic mode), or
on the simulator's clock beacon in a period without one; in lockstep the daemon's clock is the
simulator's (:class:`SimClock`), so a state dropout ages the state as it would on a real link.

Phase lock: the state stream (the autopilot's clock) and the companion's monotonic grid are not
synchronised, so with a free-running grid a state waits anywhere between 0 and a whole period
for the tick that uses it. :meth:`DeadlineScheduler.observe` steers the grid's phase so that the
deadlines fall ``phase_offset_s`` after the states arrive — the grid stays ``next += period``
(the steering moves it by at most ``phase_step_s`` per state), so lateness, missed ticks and the
supervisor's staleness checks keep their meaning, and a state that stops arriving leaves the
grid running on its own. With ``release_window_s`` a state that arrives shortly before a
deadline starts that tick at once: the deadline becomes the latest start, ``lateness_s`` is then
negative, and a late state no longer waits for the next deadline.

Both only make sense for a state stream at about the tick rate. When states come faster (an
autopilot streaming ODOMETRY at 500 or 1000 Hz: every deadline has a state less than a
millisecond old), steering by each of them would random-walk the grid (each moves it by up to
``phase_step_s``) and release ticks early at random, so the tick rate would wander. The
scheduler keeps an average of the state interval and, while it is below ``0.75·period``, neither
steers nor releases: ticks run on the plain grid.

Both return a :class:`TickTiming`. The clock and the sleep are injectable for tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Awaitable, Callable
from typing import NamedTuple

logger = logging.getLogger(__name__)

Clock = Callable[[], float]
LOCKSTEP_TIMEOUT_S = 1.0
"""Lockstep: wall time without a message from the simulator counted as a timeout, s."""
SleepUntil = Callable[[float], Awaitable[None]]


class TickTiming(NamedTuple):
    """When a tick ran.

    Immutable, a ``NamedTuple`` rather than a frozen dataclass: one is built every tick, and a
    frozen dataclass's ``__init__`` costs four times as much (issue 15).

    Attributes
    ----------
    index : int
        Tick number (missed ticks are counted in it too).
    deadline_s : float
        The deadline the tick belongs to (monotonic, s).
    start_s : float
        When it started (monotonic, s).
    lateness_s : float
        ``start_s - deadline_s``, s.
    missed : int
        Deadlines skipped just before this tick.
    """

    index: int  # type: ignore[assignment]  # a field, over tuple.index (never called on it)
    deadline_s: float
    start_s: float
    lateness_s: float
    missed: int


async def _asyncio_sleep_until(t_s: float) -> None:
    loop = asyncio.get_running_loop()
    delay = t_s - loop.time()
    if delay > 0:
        await asyncio.sleep(delay)


class DeadlineScheduler:
    """Periodic ticks against deadlines.

    Parameters
    ----------
    period_s : float
        Tick period, s.
    clock : callable
        Monotonic clock, s (``time.monotonic``, which is also asyncio's loop clock).
    sleep_until : callable
        Coroutine function sleeping until an absolute ``clock`` time.
    phase_offset_s : float
        Where :meth:`observe` puts the deadlines: this long after a state arrives, s. It must
        exceed the arrival jitter (a state arriving after its tick waits a whole period).
    phase_gain : float
        Fraction of the phase error corrected per observed state (0 disables the lock).
    phase_step_s : float
        Largest shift of the grid per observed state, s.
    release_window_s : float
        When > 0, a state observed within this long before a deadline releases that tick at
        once (the deadline is then only the latest start): the tick runs on the state it was
        waiting for instead of a deadline later. 0 (default): ticks start at their deadlines.
        Needs the asyncio loop's clock as ``clock``.
    """

    def __init__(
        self,
        period_s: float,
        *,
        clock: Clock = time.monotonic,
        sleep_until: SleepUntil = _asyncio_sleep_until,
        phase_offset_s: float = 0.001,
        phase_gain: float = 0.2,
        phase_step_s: float = 0.0005,
        release_window_s: float = 0.0,
    ) -> None:
        if not period_s > 0:
            raise ValueError("period_s must be > 0")
        if not 0.0 <= phase_gain <= 1.0:
            raise ValueError("phase_gain must lie in [0, 1]")
        if not 0.0 <= phase_offset_s < period_s:
            raise ValueError("phase_offset_s must lie in [0, period_s)")
        if not 0.0 <= phase_step_s < period_s:
            raise ValueError("phase_step_s must lie in [0, period_s)")
        self.phase_offset_s = phase_offset_s
        self.phase_gain = phase_gain
        self.phase_step_s = phase_step_s
        self.phase_error_s = math.nan
        if not 0.0 <= release_window_s < period_s:
            raise ValueError("release_window_s must lie in [0, period_s)")
        self.release_window_s = release_window_s
        self.released_by_state = 0
        self.state_interval_s = math.nan
        """Average interval between observed states (time constant ~20 states), s."""
        self._rx_s = -math.inf
        self._release: asyncio.Event | None = None
        self._period_s = period_s
        self._clock = clock
        self._sleep_until = sleep_until
        self._next_s = math.nan
        self._index = 0
        self.missed_total = 0
        self.ticks = 0
        self._last_start_s = math.nan
        self._measured_s = math.nan

    @property
    def period(self) -> float:
        """Nominal period, s."""
        return self._period_s

    @property
    def measured_period(self) -> float:
        """Exponential average (time constant ~20 ticks) of the start-to-start period, s."""
        return self._measured_s

    @property
    def states_faster_than_ticks(self) -> bool:
        """Whether the average state interval is below 0.75 of the period (no phase lock)."""
        return self.state_interval_s < 0.75 * self._period_s

    def reset(self, start_s: float | None = None) -> None:
        """Restart the grid at ``start_s`` (default: now)."""
        self._next_s = self._clock() if start_s is None else start_s

    def observe(self, t_rx_s: float) -> None:
        """A new state arrived at ``t_rx_s`` (monotonic, s): steer the grid's phase towards it.

        The phase error is the distance, wrapped into ``[−period/2, period/2)``, from
        ``t_rx_s + phase_offset_s`` to the nearest deadline; the next deadline moves by
        ``phase_gain`` times it, limited to ``±phase_step_s``. Nothing is steered or released
        while states come faster than the ticks (see the module docstring).
        """
        if self._rx_s > -math.inf:
            dt = t_rx_s - self._rx_s
            m = self.state_interval_s
            self.state_interval_s = dt if math.isnan(m) else m + 0.05 * (dt - m)
        self._rx_s = t_rx_s
        if self.states_faster_than_ticks:
            return
        if self._release is not None:
            self._release.set()
        if math.isnan(self._next_s) or self.phase_gain == 0.0:
            return
        period = self._period_s
        target = t_rx_s + self.phase_offset_s
        error = (target - self._next_s + 0.5 * period) % period - 0.5 * period
        self.phase_error_s = error
        step = min(max(self.phase_gain * error, -self.phase_step_s), self.phase_step_s)
        self._next_s += step

    async def wait(self) -> TickTiming:
        """Sleep until the next deadline and return its timing."""
        if math.isnan(self._next_s):
            self.reset()
        if self.release_window_s > 0.0 and not self.states_faster_than_ticks:
            await self._wait_for_state_or_deadline()
        else:
            await self._sleep_until(self._next_s)
        now = self._clock()
        late = now - self._next_s
        missed = 0
        if late >= self._period_s:
            missed = int(late // self._period_s)
            self._next_s += missed * self._period_s
            self._index += missed
            self.missed_total += missed
            late = now - self._next_s
        timing = TickTiming(self._index, self._next_s, now, late, missed)
        self._index += 1
        self._next_s += self._period_s
        self.ticks += 1
        if not math.isnan(self._last_start_s):
            dt = now - self._last_start_s
            m = self._measured_s
            self._measured_s = dt if math.isnan(m) else m + 0.05 * (dt - m)
        self._last_start_s = now
        return timing

    async def _wait_for_state_or_deadline(self) -> None:
        """Until the deadline, or a state observed in the release window before it."""
        if self._release is None:
            self._release = asyncio.Event()
        deadline = self._next_s
        opens = deadline - self.release_window_s
        while True:
            now = self._clock()
            if now >= deadline:
                return
            if now < opens:
                await self._sleep_until(opens)
                continue
            # A state in the window that the previous tick has not already used.
            used = self._rx_s <= self._last_start_s  # False before the first tick (NaN)
            if self._rx_s >= opens and not used:
                self.released_by_state += 1
                return
            self._release.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(deadline - now):
                    await self._release.wait()


class SimClock:
    """The daemon's clock in lockstep: the simulator's time, on the monotonic axis.

    In lockstep the simulator's time runs as fast as the daemon answers and stands still while
    it waits, so the receive clock says nothing about a state's age. The clock advances instead
    with the autopilot times the messages carry (a state's ``time_usec``, a clock beacon's
    ``time_boot_ms``, :meth:`advance`): by as much as the newest of them moved, so a message
    older than the newest seen (a state sampled before the last beacon) does not move it back,
    and a clock that restarts (a simulator restarted, a log replayed from its start) is
    followed from where it stands. It starts at the monotonic time of its creation, so time
    before the first message is wall time.

    Parameters
    ----------
    start_s : float
        The clock's value before the first message, s (the monotonic time now).
    """

    __slots__ = ("_last_ap_s", "_now_s")

    RESTART_S = 1.0
    """An autopilot time this far behind the newest one is a restarted clock, s."""

    def __init__(self, start_s: float) -> None:
        self._now_s = start_s
        self._last_ap_s = math.nan

    def __call__(self) -> float:
        """The simulator's time now, s."""
        return self._now_s

    def advance(self, autopilot_s: float) -> float:
        """A message stamped ``autopilot_s`` (the autopilot's clock, s) arrived; the time now."""
        last = self._last_ap_s
        if autopilot_s > last:
            self._now_s += autopilot_s - last
            self._last_ap_s = autopilot_s
        elif autopilot_s < last - self.RESTART_S or last != last:
            self._last_ap_s = autopilot_s  # first message, or a restarted clock: from here on
        return self._now_s


class LockstepTicker:
    """Ticks on each new state (:meth:`notify`) or on a clock beacon (:meth:`beacon`).

    With a :class:`SimClock`, time stands still between the simulator's messages, so a tick
    without one would see nothing new; the ticker only waits, counting each ``timeout_s`` of
    wall time without a message in ``timeouts`` (a stalled or vanished simulator).

    Parameters
    ----------
    timeout_s : float
        Wall time after which a wait without a message is counted as a timeout, s.
    period_s : float
        The control period, s: a beacon less than half a period after the last tick makes no
        tick (it shares its period with a state).
    clock : callable
        The daemon's clock (a :class:`SimClock` in the daemon), s.
    """

    def __init__(
        self, timeout_s: float, *, period_s: float = 0.01, clock: Clock = time.monotonic
    ) -> None:
        self.timeout_s = timeout_s
        self.period_s = period_s
        self._clock = clock
        self._event = asyncio.Event()
        self._index = 0
        self._stamp_s = math.nan
        self._last_tick_s = -math.inf
        self.timeouts = 0
        self.missed_total = 0
        self.ticks = 0
        self.beacon_ticks = 0
        """Ticks made by a clock beacon (a period without a state: a dropout or a gap)."""
        self._beacon_pending = False

    @property
    def measured_period(self) -> float:
        """Not measured in lockstep (NaN)."""
        return math.nan

    def notify(self, t_rx_s: float) -> None:
        """A new state was received at ``t_rx_s`` (the daemon's clock, s)."""
        self._stamp_s = t_rx_s
        self._beacon_pending = False
        self._event.set()

    def beacon(self, t_s: float) -> None:
        """The simulator's clock beacon at ``t_s``: a tick, unless this period had one."""
        if t_s - self._last_tick_s >= 0.5 * self.period_s and not self._event.is_set():
            self._stamp_s = t_s
            self._beacon_pending = True
            self._event.set()

    async def wait(self) -> TickTiming:
        """Wait for the next state or beacon and return the tick's timing."""
        # asyncio.timeout, not wait_for: on Python 3.11 wait_for swallows a cancellation that
        # arrives in the loop turn the state does, and the daemon would never stop.
        while not self._event.is_set():
            try:
                async with asyncio.timeout(self.timeout_s):
                    await self._event.wait()
            except TimeoutError:
                self.timeouts += 1
        self._event.clear()
        now = self._clock()
        stamp = self._stamp_s
        self._stamp_s = math.nan
        self.beacon_ticks += self._beacon_pending
        self._beacon_pending = False
        self._last_tick_s = now
        timing = TickTiming(self._index, stamp, now, now - stamp, 0)
        self._index += 1
        self.ticks += 1
        return timing


def make_ticker(
    *, lockstep: bool, period_s: float, clock: Clock = time.monotonic
) -> DeadlineScheduler | LockstepTicker:
    """The daemon's tick source: on each new state or beacon (lockstep; ``clock`` is then the
    :class:`SimClock`), or the phase-locked clock grid with deadlines 2.5 ms behind the states
    (a margin for their jitter) and a state up to half a period before a deadline starting its
    tick at once."""
    if lockstep:
        return LockstepTicker(LOCKSTEP_TIMEOUT_S, period_s=period_s, clock=clock)
    return DeadlineScheduler(
        period_s, phase_offset_s=0.25 * period_s, release_window_s=0.5 * period_s
    )
