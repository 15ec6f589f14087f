"""Deadline scheduling with an injectable clock: missed ticks counted and skipped."""

from __future__ import annotations

import asyncio
import itertools

import pytest

from daemon.scheduler import DeadlineScheduler, LockstepTicker, SimClock


class FakeClock:
    """Time advances only when the scheduler sleeps, or by ``stall``."""

    def __init__(self) -> None:
        self.t = 100.0
        self.wakeup_delay = 0.0

    def __call__(self) -> float:
        return self.t

    async def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t) + self.wakeup_delay


def _run(coro):  # type: ignore[no-untyped-def]
    return asyncio.run(coro)


def test_on_time_grid() -> None:
    clock = FakeClock()
    sched = DeadlineScheduler(0.01, clock=clock, sleep_until=clock.sleep_until)

    async def go() -> list[float]:
        starts = []
        for _ in range(5):
            tick = await sched.wait()
            starts.append(tick.deadline_s)
            clock.t += 0.003  # compute
        return starts

    starts = _run(go())
    assert starts == pytest.approx([100.0 + 0.01 * k for k in range(5)])
    assert sched.missed_total == 0 and sched.measured_period == pytest.approx(0.01)


def test_overrun_is_counted_and_skipped_not_bunched() -> None:
    clock = FakeClock()
    sched = DeadlineScheduler(0.01, clock=clock, sleep_until=clock.sleep_until)

    async def go() -> list[tuple[int, float, float, int]]:
        out = []
        for k in range(6):
            tick = await sched.wait()
            out.append((tick.index, tick.deadline_s, tick.lateness_s, tick.missed))
            clock.t += 0.035 if k == 1 else 0.002  # tick 1 overruns by 3.5 periods
        return out

    out = _run(go())
    idx = [o[0] for o in out]
    assert idx == [0, 1, 4, 5, 6, 7]  # deadlines 2 and 3 were overrun
    assert out[2][3] == 2 and sched.missed_total == 2
    assert out[2][1] == pytest.approx(100.04)  # back on the grid, not 100.045 + ...
    assert 0 <= out[2][2] < 0.01
    starts = [o[1] for o in out[2:]]
    gaps = [b - a for a, b in itertools.pairwise(starts)]
    assert gaps == pytest.approx([0.01] * 3)  # never bunched


def test_small_lateness_not_a_miss() -> None:
    clock = FakeClock()
    clock.wakeup_delay = 0.004
    sched = DeadlineScheduler(0.01, clock=clock, sleep_until=clock.sleep_until)

    async def go() -> None:
        for _ in range(10):
            tick = await sched.wait()
            assert tick.lateness_s == pytest.approx(0.004)

    _run(go())
    assert sched.missed_total == 0


def test_real_clock_rate() -> None:
    sched = DeadlineScheduler(0.01)

    async def go() -> float:
        first = await sched.wait()
        for _ in range(20):
            last = await sched.wait()
        return last.start_s - first.start_s

    elapsed = _run(go())
    assert 0.19 < elapsed < 0.26


def test_lockstep_ticks_on_state_and_counts_a_silence_without_ticking() -> None:
    async def go() -> None:
        ticker = LockstepTicker(0.02)
        loop = asyncio.get_running_loop()
        loop.call_later(0.01, ticker.notify, loop.time())
        tick = await ticker.wait()
        assert tick.missed == 0 and ticker.timeouts == 0 and ticker.ticks == 1
        # A silent simulator: time stands still, so no tick, only timeouts counted ...
        loop.call_later(0.07, ticker.notify, loop.time())
        await ticker.wait()
        # ... until the next state, which ticks (a loaded machine may merge timeouts: >= 1).
        assert ticker.timeouts >= 1 and ticker.ticks == 2

    _run(go())


def test_a_lockstep_beacon_ticks_only_in_a_period_without_a_state() -> None:
    clock = SimClock(100.0)

    async def go() -> list[float]:
        ticker = LockstepTicker(1.0, period_s=0.01, clock=clock)
        starts = []
        clock.advance(5.0)  # the first message sets the origin: the clock stays at 100
        ticker.notify(clock())
        starts.append((await ticker.wait()).start_s)
        # The 1 Hz SYSTEM_TIME stream stamped with the same period's state: no second tick.
        ticker.beacon(clock())
        assert not ticker._event.is_set()
        for _ in range(3):  # a dropout: beacons only, one a period
            ticker.beacon(clock.advance(clock() - 100.0 + 5.0 + 0.01))
            starts.append((await ticker.wait()).start_s)
        assert ticker.beacon_ticks == 3
        return starts

    starts = _run(go())
    assert starts == pytest.approx([100.0, 100.01, 100.02, 100.03])


def test_sim_clock_follows_the_newest_autopilot_time_and_a_restart() -> None:
    clock = SimClock(50.0)
    assert clock() == 50.0
    assert clock.advance(20.0) == 50.0  # the origin
    assert clock.advance(20.5) == pytest.approx(50.5)
    assert clock.advance(20.4) == pytest.approx(50.5)  # an older sample: no step back
    assert clock.advance(20.6) == pytest.approx(50.6)  # and no double count after it
    assert clock.advance(3.0) == pytest.approx(50.6)  # restarted clock: followed from here
    assert clock.advance(3.25) == pytest.approx(50.85)


def test_phase_lock_moves_deadlines_just_after_the_state() -> None:
    """States arrive at 100 Hz, 4.3 ms after the free grid's deadlines: the lock walks the
    deadlines to 1 ms after the arrivals in bounded steps, then holds them there."""
    clock = FakeClock()
    sched = DeadlineScheduler(0.01, clock=clock, sleep_until=clock.sleep_until)

    async def go() -> list[float]:
        gaps = []
        for k in range(80):
            tick = await sched.wait()
            # This period's state arrived before the tick (after the lock) or after it.
            arrival = 100.0 + 0.0043 + 0.01 * k
            sched.observe(arrival if arrival <= tick.start_s else arrival - 0.01)
            gaps.append(tick.deadline_s - (arrival if arrival <= tick.start_s else arrival - 0.01))
            clock.t += 0.0002  # compute
        return gaps

    gaps = _run(go())
    steps = [b - a for a, b in itertools.pairwise(gaps)]
    assert max(abs(s) for s in steps) <= 0.0005 + 1e-9  # bounded steering
    assert gaps[-1] == pytest.approx(0.001, abs=5e-5)  # deadline 1 ms after the state
    assert sched.missed_total == 0
    assert abs(sched.phase_error_s) < 5e-5


def test_phase_lock_disabled_and_argument_checks() -> None:
    clock = FakeClock()
    sched = DeadlineScheduler(0.01, clock=clock, sleep_until=clock.sleep_until, phase_gain=0.0)

    async def go() -> list[float]:
        out = []
        for k in range(5):
            tick = await sched.wait()
            sched.observe(100.004 + 0.01 * k)
            out.append(tick.deadline_s)
        return out

    assert _run(go()) == pytest.approx([100.0 + 0.01 * k for k in range(5)])
    with pytest.raises(ValueError, match="phase_gain"):
        DeadlineScheduler(0.01, phase_gain=2.0)
    with pytest.raises(ValueError, match="phase_offset_s"):
        DeadlineScheduler(0.01, phase_offset_s=0.02)


def test_state_in_the_release_window_starts_the_tick_at_once() -> None:
    """On the real loop clock: a state 9 ms before a deadline releases that tick early; with no
    state, the tick starts at its deadline; a state before the window does not release."""

    async def go() -> tuple[list[float], int]:
        loop = asyncio.get_running_loop()
        sched = DeadlineScheduler(0.02, clock=loop.time, release_window_s=0.012, phase_gain=0.0)
        sched.reset(loop.time() + 0.02)
        lateness = []
        first = await sched.wait()  # no state: at the deadline
        lateness.append(first.lateness_s)
        loop.call_at(first.deadline_s + 0.011, sched.observe, first.deadline_s + 0.011)
        second = await sched.wait()  # released by the state, well before the deadline
        lateness.append(second.lateness_s)
        loop.call_at(second.deadline_s + 0.001, sched.observe, second.deadline_s + 0.001)
        third = await sched.wait()  # that state came before the window: deadline
        lateness.append(third.lateness_s)
        return lateness, sched.released_by_state

    lateness, released = _run(go())
    assert lateness[0] >= 0.0
    # call_at itself may wake a few ms late on a busy machine: early, not exactly 9 ms early.
    assert -0.0095 < lateness[1] < 0.0
    assert lateness[2] >= 0.0
    assert released == 1


def test_a_state_already_used_does_not_release_the_next_tick() -> None:
    """The previous tick started late, after this state arrived inside the next tick's window:
    the next tick must wait for a new state (or its deadline), not fire again at once."""

    async def go() -> float:
        loop = asyncio.get_running_loop()
        sched = DeadlineScheduler(0.02, clock=loop.time, release_window_s=0.015, phase_gain=0.0)
        sched.reset(loop.time() + 0.01)
        first = await sched.wait()
        sched.observe(loop.time())  # arrives after the first tick started ...
        sched._last_start_s = loop.time() + 1e-6  # ... and that tick (late) used it
        second = await sched.wait()
        return second.start_s - first.start_s

    gap = _run(go())
    assert gap >= 0.019  # waited for the deadline


def test_states_faster_than_the_ticks_neither_steer_nor_release() -> None:
    """ODOMETRY at 1000 Hz on a 100 Hz grid: the grid stays on its deadlines (no random walk
    by ten steering steps a period, no early release), and no tick is missed."""
    clock = FakeClock()
    sched = DeadlineScheduler(
        0.01, clock=clock, sleep_until=clock.sleep_until, release_window_s=0.005
    )
    sched.reset(100.0)

    async def go() -> list[float]:
        deadlines = []
        t_state = 99.9
        k = 0
        for _ in range(200):
            tick = await sched.wait()
            deadlines.append(tick.deadline_s - tick.start_s)
            while t_state < tick.start_s + 0.0099:  # the states of the next 10 ms, 1 ms apart
                k += 1
                t_state += 0.0013 if k % 2 else 0.0007  # jittered
                sched.observe(t_state)
            clock.t += 0.0002  # compute
        return deadlines

    offsets = _run(go())
    assert sched.states_faster_than_ticks
    assert sched.state_interval_s == pytest.approx(0.001, rel=0.1)
    assert sched.missed_total == 0 and sched.released_by_state == 0
    assert max(abs(o) for o in offsets) < 1e-9  # every tick at its deadline, on the grid


def test_a_stop_in_the_same_turn_as_a_state_cancels_the_lockstep_wait() -> None:
    """Python 3.11's asyncio.wait_for returned the state and dropped the cancellation when both
    came in one loop turn, so SIGTERM never ended the control task (20 of 20 here before)."""

    async def go() -> int:
        ended = 0
        for _ in range(20):
            ticker = LockstepTicker(1.0)

            async def control(t: LockstepTicker = ticker) -> None:
                while True:
                    await t.wait()

            task = asyncio.create_task(control())
            await asyncio.sleep(0)
            await asyncio.sleep(0)
            ticker.notify(0.0)  # a state arrives ...
            task.cancel()  # ... in the turn the stop does
            done, _ = await asyncio.wait([task], timeout=1.0)
            ended += len(done)
            task.cancel()
        return ended

    assert _run(go()) == 20
