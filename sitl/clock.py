"""The two clocks that drive a :class:`~sitl.sim.Simulation` over a :class:`~sitl.link.PtyLink`.

Real time (:class:`RealTimeRunner`): sim time follows ``time.monotonic()``; physics steps are
taken as wall time passes (catching up in bursts if the process was delayed) and never wait for
the link; bytes go out when the UART model says they have arrived, and come in no faster than
the baud.

Lockstep (:class:`LockstepRunner`), per control period ``T`` (10 ms):

1. write every frame due by the period's start ``t_k`` (stamped with sim time);
2. if those frames held no trigger message (ODOMETRY by default: a link dropout, or a gap in a
   replayed log), add the clock beacon, a SYSTEM_TIME at ``t_k`` that no dropout drops (the
   companion's lockstep clock is made of the messages' times, so a dropout takes its time);
   then wait until a complete setpoint — SET_ACTUATOR_CONTROL_TARGET groups 0 and 1, both
   received since the last period, or the companion's acknowledgement of a period it sent no
   setpoint for (NAMED_VALUE_INT ``lockstep``: in FAILSAFE) — has arrived; messages after the
   completing one wait for the next period; replies (ACKs, TIMESYNC) are sent while waiting;
3. if none arrives within ``[lockstep] timeout_s`` of wall time, advance anyway and from then
   on run at real-time pace, not waiting, until a complete setpoint arrives again (so PX4's
   failsafes work and a silent companion does not stall the run);
4. integrate one period and log its truth row.

Sim time does not start before the companion's first complete setpoint (waited for up to
``[lockstep] start_timeout_s``), so when the companion connects does not change the run.

With the same seed and a companion that answers deterministically, the ground truth is identical
bit for bit.
"""

from __future__ import annotations

import logging
import select
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from sitl.link import PtyLink
from sitl.sim import Simulation

if TYPE_CHECKING:
    from sitl.ulog_player import LogPlayer

logger = logging.getLogger(__name__)

READ_CHUNK_BYTES = 65536
MAX_CATCHUP_STEPS = 25  # physics steps between two link services when behind


def _wait_readable(fd: int | list[int], timeout_s: float) -> bool:
    fds = fd if isinstance(fd, list) else [fd]
    ready, _, _ = select.select(fds, [], [], max(0.0, timeout_s))
    return bool(ready)


class _Runner:
    """What both clocks share: the simulation, its links, the stop flag."""

    def __init__(
        self,
        sim: Simulation | LogPlayer,
        link: PtyLink,
        should_stop: Callable[[], bool],
        can_link: PtyLink | None = None,
    ) -> None:
        self.sim = sim
        self.link = link
        self.can_link = can_link
        self.should_stop = should_stop

    def _write_can(self) -> None:
        """Write the CAN frames due on the slcan pty, if there is one."""
        if self.can_link is not None:
            out = self.sim.pop_can_tx()
            if out:
                self.can_link.write(out)


class RealTimeRunner(_Runner):
    """Run ``sim`` against the wall clock until it finishes or ``should_stop()``.

    Parameters
    ----------
    sim : Simulation
        The simulation.
    link : PtyLink
        The transport.
    should_stop : callable
        Polled every loop iteration (signals set it).
    can_link : PtyLink or None
        The slcan pty (``--can-link``): read whenever readable (the CAN bus is not paced),
        status frames written as they are emitted.
    """

    def __init__(
        self,
        sim: Simulation | LogPlayer,
        link: PtyLink,
        should_stop: Callable[[], bool],
        can_link: PtyLink | None = None,
    ) -> None:
        super().__init__(sim, link, should_stop, can_link)
        self.late_steps = 0  # physics steps taken more than one period behind the wall clock
        self.max_lag_s = 0.0  # worst lag of sim time behind the wall clock

    def summary(self) -> str:
        """One line for the final log."""
        return f"realtime late_steps={self.late_steps} max_lag_s={self.max_lag_s:.4f}"

    def run(self, max_time_s: float | None = None) -> None:
        """Loop until finished, stopped, or sim time ``max_time_s``."""
        sim, link = self.sim, self.link
        dt = sim.dt_s
        substeps = sim.config.physics.substeps
        # Sim time continues where a previous call left it (run() is called again after the
        # engage timeout): the wall-clock origin is now minus the sim time already flown.
        t0 = time.monotonic() - sim.time_s
        while not self.should_stop():
            now = time.monotonic() - t0
            steps = 0
            while (sim.step_index + 1) * dt <= now and steps < MAX_CATCHUP_STEPS:
                lag = now - (sim.step_index + 1) * dt
                self.max_lag_s = max(self.max_lag_s, lag)
                if lag > sim.config.physics.control_period_s:
                    self.late_steps += 1
                sim.step_physics()
                steps += 1
                if sim.step_index % substeps == 0:
                    sim.log_row()
            budget = sim.uart_rx.budget(now)
            data = link.read(budget)
            if data:
                sim.uart_rx.accept(data, now)
            arrived = sim.uart_rx.pop_due(now)
            if arrived:
                sim.receive(arrived)
            can_link = self.can_link
            if can_link is not None:
                can_in = can_link.read(READ_CHUNK_BYTES)
                if can_in:
                    sim.receive_can(can_in)
            sim.process()
            out, _ = sim.pop_tx(now)
            if out:
                link.write(out)
            self._write_can()
            if sim.finished or (max_time_s is not None and sim.time_s >= max_time_s):
                return
            if steps == MAX_CATCHUP_STEPS:
                continue  # still behind: no sleeping
            next_s = (sim.step_index + 1) * dt
            for due in (sim.uart_tx.next_due_s(), sim.uart_rx.next_due_s()):
                if due is not None:
                    next_s = min(next_s, due)
            timeout = next_s - (time.monotonic() - t0)
            if budget - len(data) > 0:
                fds = [link.fileno()] + ([] if can_link is None else [can_link.fileno()])
                _wait_readable(fds, timeout)
            elif can_link is not None:
                _wait_readable(can_link.fileno(), timeout)
            elif timeout > 0:
                time.sleep(timeout)


class LockstepRunner(_Runner):
    """Run ``sim`` in lockstep with the companion (see the module docstring).

    Parameters
    ----------
    sim : Simulation
        The simulation (built with ``lockstep=True``).
    link : PtyLink
        The transport.
    should_stop : callable
        Polled between periods and while waiting.
    can_link : PtyLink or None
        The slcan pty: with it, a *complete setpoint* is an esc.RawCommand and an
        actuator.ArrayCommand on the CAN bus (MAVLink messages are all handled as they come).
    """

    def __init__(
        self,
        sim: Simulation | LogPlayer,
        link: PtyLink,
        should_stop: Callable[[], bool],
        can_link: PtyLink | None = None,
    ) -> None:
        super().__init__(sim, link, should_stop, can_link)
        self.timeouts = 0
        self.synced_periods = 0

    def summary(self) -> str:
        """One line for the final log."""
        return f"lockstep synced_periods={self.synced_periods} timeouts={self.timeouts}"

    def _read(self) -> None:
        data = self.link.read(READ_CHUNK_BYTES)
        if data:
            now = self.sim.time_s
            self.sim.uart_rx.accept(data, now)
            self.sim.receive(self.sim.uart_rx.pop_due(now))
        if self.can_link is not None:
            can_in = self.can_link.read(READ_CHUNK_BYTES)
            if can_in:
                self.sim.receive_can(can_in)

    def _fds(self) -> list[int]:
        return [self.link.fileno()] + ([] if self.can_link is None else [self.can_link.fileno()])

    def _serve(self) -> bool:
        """Read, handle messages up to a complete setpoint, send replies; True if complete."""
        self._read()
        complete = self.sim.process(stop_at_complete_setpoint=True)
        out, _ = self.sim.pop_tx(self.sim.time_s)  # ACKs and TIMESYNC replies right away
        if out:
            self.link.write(out)
        self._write_can()
        return complete

    def _repack(self, frames: bytes) -> bytes:
        """The messages of ``frames`` framed again by their sender's codec (PX4 or GCS)."""
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        codecs = {
            (c.mav.srcSystem, c.mav.srcComponent): c for c in (self.sim.codec, self.sim.gcs_codec)
        }
        out = bytearray()
        for msg in parser.parse_buffer(frames) or []:
            if msg.get_type() in ("BAD_DATA", "UNKNOWN"):
                continue
            codec = codecs.get((msg.get_srcSystem(), msg.get_srcComponent()))
            if codec is not None:
                out += codec.pack(msg)
        return bytes(out)

    def _wait_for_setpoint(self, timeout_s: float, resend: bytes | None) -> bool:
        """Serve the link until a complete setpoint is in or ``timeout_s`` (wall) has passed.

        While waiting for the very first setpoint, the t = 0 messages in ``resend`` are sent
        again every ``[lockstep] timeout_s``, for a companion that opened the port late and
        missed them: the same messages (a companion recognises the repeats by their unchanged
        timestamps) in new frames, with the next sequence numbers (and fresh signatures), so
        that log tools see no loss and no replay.
        """
        deadline = time.monotonic() + timeout_s
        resend_every_s = self.sim.config.lockstep.timeout_s
        last_sent = time.monotonic()
        complete = self._serve()
        while not complete and not self.should_stop():
            now = time.monotonic()
            if now >= deadline:
                return False
            if resend is not None and now - last_sent >= resend_every_s:
                self.link.write(self._repack(resend))
                last_sent = now
            wait = min(deadline - now, resend_every_s - (now - last_sent))
            if _wait_readable(self._fds(), wait):
                complete = self._serve()
        return complete

    def run(self, max_time_s: float | None = None) -> None:
        """Loop until finished, stopped, or sim time ``max_time_s``."""
        sim, link = self.sim, self.link
        substeps = sim.config.physics.substeps
        period_s = sim.config.physics.control_period_s
        lockstep = sim.config.lockstep
        first = sim.step_index == 0
        synced = True
        free_run_origin: tuple[float, float] | None = None  # (wall, sim) when free run began
        while not self.should_stop():
            out, n_trigger = sim.pop_tx(sim.time_s)
            if not n_trigger and not first:
                out += sim.beacon(sim.time_s)  # a period without a state still takes its time
                n_trigger = 1
            if out:
                link.write(out)
            self._write_can()
            done = sim.finished or (max_time_s is not None and sim.time_s >= max_time_s)
            if n_trigger and (synced or first):
                timeout = lockstep.start_timeout_s if first else lockstep.timeout_s
                complete = self._wait_for_setpoint(timeout, out if first else None)
                first = False
                if not complete and not self.should_stop():
                    self.timeouts += 1
                    synced = False
                    free_run_origin = (time.monotonic(), sim.time_s)
                    logger.warning("t=%.3f lockstep: no setpoint, free-running", sim.time_s)
            else:
                complete = self._serve()
            if complete:
                self.synced_periods += 1
                if not synced:
                    logger.info("t=%.3f lockstep: back in step", sim.time_s)
                synced, free_run_origin = True, None
            if done:  # the last period's state answered too: every state has its tick
                return
            sim.clear_step()
            for _ in range(substeps):
                sim.step_physics()
            sim.log_row()
            if free_run_origin is not None:  # real-time pace while the companion is silent
                wall0, sim0 = free_run_origin
                ahead = (sim.time_s - sim0) - (time.monotonic() - wall0)
                if ahead > 0:
                    time.sleep(min(ahead, period_s))
