"""The ``can`` output backend of ihmpcd: the node, the transport and the recording together.

What goes on the bus, by supervisor mode (docs/can.md has the reasoning):

=============  ==============================================================================
mode           commands sent each tick
=============  ==============================================================================
WAIT_LINK,     nothing (the ESCs stay stopped: they never got a command, or time out)
WAIT_STATE
ACTIVE         the controller's output
HOLD           the predicted input ũ(t) of the last good solution, as with MAVLink
FAILSAFE       for ``failsafe_command_s``: a level descent command — the hover trim input
               scaled by ``failsafe_thrust_fraction`` (every motor at that fraction of its
               hover thrust, the Flying Platform's flaps at 0 rad); then for
               ``stop_command_s``: zero thrust (RawCommand 0) and servos at 0 rad; then
               nothing, so every ESC and servo reaches its own command timeout
stop           (SIGTERM) three ticks' worth of zero thrust / servos at 0 rad, then nothing
=============  ==============================================================================

Every command goes through :class:`daemon.actuators.ActuatorMap`'s final clamp first and
through :class:`daemon.can.node.CanNode`'s integer/float16 clamp after. :class:`CanBackend` is the
``can`` implementation of :class:`daemon.output.Output`.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from daemon.actuators import ActuatorCommand, ActuatorMap
from daemon.can.dsdl import NodeStatus
from daemon.can.log import CanLogWriter
from daemon.can.node import CanNode, SilenceChange
from daemon.can.transport import CanTransport, open_bus
from daemon.config import CanConfig
from daemon.errors import ConfigError, LinkError
from daemon.supervisor import Mode
from daemon.ticklog import TICK_DTYPE
from mpc.models.actuator_controls import ActuatorLayout

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
STOP_REPEATS = 3


def zero_command(n_motors: int, n_servos: int) -> ActuatorCommand:
    """The safe command: every motor at 0 N, every servo at 0 rad."""
    return ActuatorCommand(np.zeros(n_motors), np.zeros(n_servos))


def check_can_layout(cfg: CanConfig, layout: ActuatorLayout, *, source: str | None = None) -> None:
    """``[can] esc_indices`` and ``actuator_ids`` against the vehicle's motors and servos.

    Raises
    ------
    ConfigError
        ``source: can.esc_indices: …`` (or ``can.actuator_ids``; no ``source: `` without a
        source) when the counts differ.
    """
    m, s = layout.n_motors, layout.n_servos
    where = f"{source}: " if source else ""
    if len(cfg.esc_indices) != m:
        raise ConfigError(
            f"{where}can.esc_indices: {len(cfg.esc_indices)} indices for the vehicle's {m}"
            f" motors: one RawCommand element per motor, in the motor order (e.g."
            f" {list(range(m))})"
        )
    if len(cfg.actuator_ids) != s:
        example = list(range(1, s + 1)) if s else "[] (no servo)"
        raise ConfigError(
            f"{where}can.actuator_ids: {len(cfg.actuator_ids)} ids for the vehicle's {s}"
            f" servos: one actuator id per servo, in group-1 order (e.g. {example})"
        )


class CanBackend:
    """DroneCAN output for the daemon.

    Parameters
    ----------
    cfg : CanConfig
        ``[can]``; ``esc_indices`` one per motor, ``actuator_ids`` one per servo
        (:func:`check_can_layout`).
    layout : ActuatorLayout
        The vehicle's motors (thrust at RawCommand 8191, N) and servos (limits, rad).
    failsafe_command : ActuatorCommand
        The FAILSAFE descent command (already through the final clamp).
    start_s : float
        Monotonic start time, s.
    clock : callable, optional
        The daemon's clock, to stamp what is received; None: the transport's monotonic stamp.

    Raises
    ------
    ConfigError
        ``[can]`` does not match the layout.
    """

    def __init__(
        self,
        cfg: CanConfig,
        *,
        layout: ActuatorLayout,
        failsafe_command: ActuatorCommand,
        start_s: float,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.cfg = cfg
        # The daemon's clock stamps what is received (lockstep: the simulator's, so that status
        # ages count in the same time as the ticks); None: the transport's monotonic stamp.
        self._clock = clock
        self.name = "can"
        check_can_layout(cfg, layout)
        self.layout = layout
        m, s = layout.n_motors, layout.n_servos
        self.node = CanNode(
            node_id=cfg.node_id,
            priority=cfg.priority,
            node_status_priority=cfg.node_status_priority,
            esc_indices=cfg.esc_indices,
            actuator_ids=cfg.actuator_ids,
            layout=layout,
            status_timeout_s=cfg.status_timeout_s,
            start_s=start_s,
        )
        motor = np.asarray(failsafe_command.motor_thrust_n, dtype=np.float64).reshape(-1)
        servo = np.asarray(failsafe_command.servo_rad, dtype=np.float64).reshape(-1)
        if not (motor.size == m and servo.size == s):
            raise ValueError(f"failsafe_command must have {m} motor thrusts and {s} servo angles")
        if not (np.isfinite(motor).all() and np.isfinite(servo).all()):
            raise ValueError("failsafe_command must be finite")
        self.failsafe_command = ActuatorCommand(
            np.clip(motor, 0.0, layout.motor_max_thrust_n),
            np.clip(servo, -layout.servo_limit_rad, layout.servo_limit_rad),
        )
        self.zero_command = zero_command(m, s)
        # The latest esc.Status and actuator.Status, copied into each tick record.
        self._esc_rpm = np.full(m, math.nan)
        self._record_pads: dict[str, FloatArray] = {}
        self._esc_current_a = np.full(m, math.nan)
        self._esc_age_s = np.full(m, math.nan)
        self._servo_position_rad = np.full(s, math.nan)
        self.log: CanLogWriter | None = None
        self.transport = CanTransport(
            opener=lambda: open_bus(
                interface=cfg.interface,
                channel=cfg.channel,
                bitrate=cfg.bitrate,
                serial_baud=cfg.serial_baud,
            ),
            on_message=self._on_message,
            on_sent=self._on_sent,
            max_queued_frames=cfg.max_queued_frames,
        )
        self.failsafe_since_s = math.nan
        self.events: list[tuple[float, str]] = []
        self.transfers_rx = 0

    @classmethod
    def for_actuators(
        cls,
        cfg: CanConfig,
        actuators: ActuatorMap,
        *,
        start_s: float,
        clock: Callable[[], float] | None = None,
    ) -> CanBackend:
        """The backend of a vehicle's actuator map: its layout, and the FAILSAFE descent
        command — the trim input scaled by ``failsafe_thrust_fraction`` (the Flying Platform:
        every fan at that fraction of hover thrust, flaps 0 rad; a multirotor: every rotor at
        that fraction of its hover thrust), through the final clamp."""
        _, failsafe = actuators.command(actuators.trim_u * cfg.failsafe_thrust_fraction)
        return cls(
            cfg,
            layout=actuators.layout,
            failsafe_command=failsafe,
            start_s=start_s,
            clock=clock,
        )

    # ------------------------------------------------------------------ lifecycle
    def start_recording(self, directory: Path | None, stem: str) -> None:
        """Open ``directory/stem.log`` (candump format) if recording is on."""
        if directory is None or not self.cfg.record:
            return
        name = "can0" if self.cfg.interface == "socketcan" else f"{self.cfg.interface}0"
        if self.cfg.interface == "socketcan" and self.cfg.channel.isidentifier():
            name = self.cfg.channel
        self.log = CanLogWriter(directory / f"{stem}.log", channel=name)
        logger.info("CAN traffic recorded in %s", self.log.path)

    async def maintain(self) -> None:
        """Keep the bus open: open it, and reopen it with backoff whenever it fails (forever)."""
        loop = asyncio.get_running_loop()
        delay = 0.25
        while True:
            if self.transport.connected:
                await self.transport.failed.wait()
                delay = 0.25
                continue
            try:
                bus = await asyncio.to_thread(self.transport.open_bus)
            except LinkError as exc:
                logger.warning("%s; retrying in %.2f s", exc, delay)
                await asyncio.sleep(delay)
                delay = min(2 * delay, 5.0)
                continue
            self.transport.start(loop, bus)

    def stop(self) -> None:
        """The stop sequence: zero thrust, servos at 0 rad, ``STOP_REPEATS`` times."""
        if not self.transport.connected:
            return
        for _ in range(STOP_REPEATS):
            self.send(self.zero_command, math.nan)
        logger.info("CAN: zero thrust sent %d times, then silence", STOP_REPEATS)

    def close(self) -> None:
        """Drain the send queue (≤ 0.5 s), close the bus and the log."""
        if self.transport.connected:
            self.transport.flush(0.5)
        self.transport.close()
        if self.log is not None:
            self.log.close()
            self.log = None

    # ------------------------------------------------------------------ traffic
    def _on_message(self, msg: can.Message, t_rx_s: float) -> None:
        if self._clock is not None:
            t_rx_s = self._clock()
        if self.log is not None:
            self.log(msg)
        tr = self.node.on_frame(
            msg.arbitration_id, bytes(msg.data), t_rx_s, extended=msg.is_extended_id
        )
        if tr is not None:
            self.transfers_rx += 1

    def _on_sent(self, msg: can.Message) -> None:
        if self.log is not None:
            self.log(msg)

    def send(self, command: ActuatorCommand, now_s: float) -> bool:
        """One tick's RawCommand (and ArrayCommand, with servos)."""
        frames = self.node.physical_frames(command.motor_thrust_n, command.servo_rad)
        return self.transport.send(frames)

    # ------------------------------------------------------------------ FAILSAFE
    def on_mode(self, mode: Mode, now_s: float) -> None:
        """The supervisor entered ``mode``: FAILSAFE starts the sequence clock, others end it."""
        self.failsafe_since_s = now_s if mode is Mode.FAILSAFE else math.nan

    def failsafe_due(self, now_s: float) -> ActuatorCommand | None:
        """The FAILSAFE command due at ``now_s`` (None: the sequence is over, send nothing)."""
        since = self.failsafe_since_s
        if math.isnan(since):
            return None
        dt = now_s - since
        if dt < self.cfg.failsafe_command_s:
            return self.failsafe_command
        if dt < self.cfg.failsafe_command_s + self.cfg.stop_command_s:
            return self.zero_command
        return None

    def failsafe(self, now_s: float) -> tuple[ActuatorCommand | None, bool]:
        """A FAILSAFE tick: send the command due, if any; ``(command, sent)``."""
        command = self.failsafe_due(now_s)
        if command is None:
            return None, False
        return command, self.send(command, now_s)

    def fill_status(self, row: Any, now_s: float) -> None:
        """The ESCs' and servos' latest status into a tick record: motor ``i`` in element ``i``
        of ``esc_*``, servo ``j`` in element ``j`` of ``servo_position_rad``, as far as the
        record's fields are wide; elements no actuator fills are NaN."""
        row["servo_age_s"] = self.node.status_into(
            now_s,
            esc_rpm=self._esc_rpm,
            esc_current_a=self._esc_current_a,
            esc_age_s=self._esc_age_s,
            servo_position_rad=self._servo_position_rad,
        )
        pads = self._record_pads
        _put(row, "esc_rpm", self._esc_rpm, pads)
        _put(row, "esc_current_a", self._esc_current_a, pads)
        _put(row, "esc_age_s", self._esc_age_s, pads)
        _put(row, "servo_position_rad", self._servo_position_rad, pads)

    # ------------------------------------------------------------------ status
    def node_status(self, now_s: float, *, health: int, mode: int, sub_mode: int) -> bool:
        """Send NodeStatus (vendor code: the silent mask)."""
        vendor = self.node.silent_mask(now_s)
        return self.transport.send(
            self.node.node_status_frames(
                now_s, health=health, mode=mode, sub_mode=sub_mode, vendor=vendor
            )
        )

    def silence_changes(self, now_s: float) -> list[SilenceChange]:
        """New silent/back ESCs and servos (only while the bus is open)."""
        if not self.transport.connected:
            return []
        changes = self.node.silence_changes(now_s)
        for ch in changes:
            self.events.append((now_s, ch.describe()))
        return changes

    async def status_loop(
        self,
        *,
        clock: Callable[[], float],
        mode: Callable[[], Mode],
        announce: Callable[[int, str], None],
    ) -> None:
        """NodeStatus at 1 Hz (health and mode from the supervisor's ``mode()``) and the
        silent-node watch at 10 Hz, each change logged and ``announce``-d (severity, text)."""
        k = 0
        while True:
            now = clock()
            for ch in self.silence_changes(now):
                level = logging.WARNING if ch.silent else logging.INFO
                logger.log(level, "supervisor event: %s", ch.describe())
                announce(4 if ch.silent else 6, f"ihmpcd: {ch.describe()}")
            if k % 10 == 0:
                m = mode()
                if m is Mode.FAILSAFE:
                    health = NodeStatus.HEALTH_ERROR
                elif m is Mode.HOLD or self.node.silent_mask(now):
                    health = NodeStatus.HEALTH_WARNING
                else:
                    health = NodeStatus.HEALTH_OK
                operational = m in (Mode.ACTIVE, Mode.HOLD, Mode.FAILSAFE)
                self.node_status(
                    now,
                    health=health,
                    mode=NodeStatus.MODE_OPERATIONAL
                    if operational
                    else NodeStatus.MODE_INITIALIZATION,
                    sub_mode=int(m),
                )
            k += 1
            await asyncio.sleep(0.1)

    def summary(self) -> str:
        """Counters for the exit summary."""
        t = self.transport.counters
        d = self.node.decoder.counters
        return (
            f"can_sent {t.frames_sent} can_rx {t.frames_received} can_dropped {t.frames_dropped}"
            f" can_send_errors {t.send_errors} can_transfers_rx {d.transfers}"
            f" can_foreign {d.foreign} can_malformed {d.malformed} can_crc {d.crc_errors}"
            f" can_commands {self.node.commands_sent}"
        )


def _put(row: Any, name: str, values: FloatArray, pads: dict[str, FloatArray]) -> None:
    """``values`` into the record field ``name``: as many as fit, the rest NaN (through a
    buffer of the field's width in ``pads`` when the widths differ; the record is given the
    array, a ``daemon.ticklog.TickRow`` packs it within the tick)."""
    width = TICK_DTYPE[name].shape[0]
    if values.shape == (width,):
        row[name] = values
        return
    pad = pads.get(name)
    if pad is None:
        pad = pads[name] = np.full(width, math.nan)
    n = min(width, values.shape[0])
    pad[:n] = values[:n]
    row[name] = pad
