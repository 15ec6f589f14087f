"""Emulated DroneCAN actuator nodes and the bus they sit on; no I/O, sim time passed in.

The vehicle is M motors and S servos (an :class:`~mpc.models.actuator_controls.ActuatorLayout`:
the Flying Platform's 3 fans and 6 flaps, a multirotor's N rotors and no servo):

* M ESC nodes (ids ``esc_node_ids``), ESC ``i`` following element ``esc_indices[i]`` of every
  esc.RawCommand (1030) from any node: thrust = ``max(cmd, 0) / 8191 · T_max,i`` (linear, no
  reverse). If no RawCommand arrives for ``command_timeout_s`` the ESC stops its motor (command
  0), as DroneCAN ESC firmware does after its command timeout; the motor spins down with the
  plant's lag. esc.Status (1034) at ``esc_status_rate_hz``.
* With servos, one servo node (id ``servo_node_id``) with the S servos ``actuator_ids``: each
  actuator.ArrayCommand (1010) element for one of its ids with COMMAND_TYPE_POSITION sets that
  servo (rad); COMMAND_TYPE_UNITLESS (−1 … 1) is scaled by the servo's limit; other types and
  non-finite values are ignored (counted). No command for ``command_timeout_s``: every servo
  goes to 0 rad. actuator.Status (1011) per servo at ``actuator_status_rate_hz``.
* Every node sends NodeStatus (341) at 1 Hz.

:class:`CanBusEmulator` is what the simulation drives: bytes from the slcan pty in, commands to
the plant out, status frames back. *Engagement*: the first valid RawCommand hands the plant's
actuators from the emulated PX4 to the CAN nodes for the rest of the run (on a real vehicle the
PX4 is not on these actuators at all; the SITL starts hovering on its own controller so the
same scenarios can fly). Scenario time counts from engagement.

Frames are made and read by :mod:`sitl.can.transfers` (the ``dronecan`` package), never by the
daemon's codec: the two ends of the link are independent implementations.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mpc.models.actuator_controls import ActuatorLayout
from sitl.can.slcan import BusFrame, SlcanAdapter
from sitl.can.transfers import (
    ACTUATOR_STATUS,
    ARRAY_COMMAND,
    COMMAND_TYPE_POSITION,
    COMMAND_TYPE_UNITLESS,
    ESC_STATUS,
    HEALTH_OK,
    HEALTH_WARNING,
    MODE_OPERATIONAL,
    NODE_STATUS,
    RAW_COMMAND,
    RAW_COMMAND_MAX,
    DecoderCounters,
    Message,
    MessageDecoder,
    MessageEncoder,
    PayloadError,
    finite,
)

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
EventSink = Callable[[float, str, str], None]


FIRST_ESC_NODE_ID = 20
"""Node id of ESC 1 when ``esc_node_ids`` is not given (ESC ``i``: ``20 + i``)."""


@dataclass(frozen=True)
class CanSitlConfig:
    """The emulated nodes.

    ``None`` (the defaults) numbers them for the vehicle's M motors and S servos
    (:meth:`for_vehicle`): ESC nodes 20, 21, …, ESC indices 0 … M−1 (PX4's motor order),
    actuator ids 1 … S — for the Flying Platform the ``[can]`` of configs/flying_platform.toml
    (ESC nodes 20–22, indices 0–2, actuators 1–6).
    """

    esc_node_ids: tuple[int, ...] | None = None
    esc_indices: tuple[int, ...] | None = None
    servo_node_id: int = 30
    actuator_ids: tuple[int, ...] | None = None
    command_timeout_s: float = 0.5  # ESC/servo command timeout, s
    esc_status_rate_hz: float = 10.0
    actuator_status_rate_hz: float = 10.0
    node_status_rate_hz: float = 1.0
    status_priority: int = 16
    supply_voltage_v: float = 22.2  # 6S
    max_rpm: float = 30000.0  # at full thrust
    max_current_a: float = 60.0  # at full thrust

    def for_vehicle(self, n_motors: int, n_servos: int) -> CanSitlConfig:
        """This configuration with every ``None`` numbered for M motors and S servos.

        Raises
        ------
        ValueError
            A given tuple has another length than its actuators, or repeats a value.
        """
        esc_nodes = self.esc_node_ids
        if esc_nodes is None:
            esc_nodes = tuple(FIRST_ESC_NODE_ID + i for i in range(n_motors))
        indices = self.esc_indices if self.esc_indices is not None else tuple(range(n_motors))
        ids = self.actuator_ids if self.actuator_ids is not None else tuple(range(1, n_servos + 1))
        for name, values, n in (
            ("esc_node_ids", esc_nodes, n_motors),
            ("esc_indices", indices, n_motors),
            ("actuator_ids", ids, n_servos),
        ):
            if len(values) != n or len(set(values)) != n:
                raise ValueError(f"{name}: {n} distinct values needed, got {values}")
        if n_servos and self.servo_node_id in esc_nodes:
            raise ValueError(f"servo_node_id {self.servo_node_id} is an ESC's node id too")
        return dataclasses.replace(
            self, esc_node_ids=esc_nodes, esc_indices=indices, actuator_ids=ids
        )


@dataclass
class CanStats:
    """Counters of the emulated bus."""

    raw_commands: int = 0
    array_commands: int = 0
    ignored_commands: int = 0  # ArrayCommand elements of another type, non-finite, unknown id
    esc_timeouts: int = 0
    servo_timeouts: int = 0
    decode_errors: int = 0  # whole transfers whose payload is too short for its type
    status_frames: int = 0
    decoder: DecoderCounters = field(default_factory=DecoderCounters)

    def __str__(self) -> str:
        d = self.decoder
        return (
            f"raw={self.raw_commands} array={self.array_commands}"
            f" ignored={self.ignored_commands} esc_timeouts={self.esc_timeouts}"
            f" servo_timeouts={self.servo_timeouts} frames={d.frames} foreign={d.foreign}"
            f" malformed={d.malformed} crc={d.crc_errors} status_frames={self.status_frames}"
        )


class CanBusEmulator:
    """The slcan adapter, the ESC nodes and the servo node.

    Parameters
    ----------
    config : CanSitlConfig
        Node ids, indices, timeouts, rates (``None`` ids numbered for the layout).
    max_thrust_n : float, optional
        The Flying Platform's fan thrust at RawCommand 8191, N (without ``layout``).
    max_flap_rad : float, optional
        The Flying Platform's flap limit, rad (without ``layout``).
    layout : ActuatorLayout, optional
        The vehicle's motors (thrust at RawCommand 8191, N) and servos (limits, rad); None: the
        Flying Platform's 3 fans of ``max_thrust_n`` and 6 flaps of ``max_flap_rad``.
    on_event : callable, optional
        ``(time_s, name, detail)`` for the events log.
    """

    def __init__(
        self,
        config: CanSitlConfig,
        *,
        max_thrust_n: float | None = None,
        max_flap_rad: float | None = None,
        layout: ActuatorLayout | None = None,
        on_event: EventSink | None = None,
    ) -> None:
        if layout is None:
            if max_thrust_n is None or max_flap_rad is None:
                raise ValueError("max_thrust_n and max_flap_rad are needed without a layout")
            layout = ActuatorLayout(np.full(3, max_thrust_n), np.full(6, max_flap_rad))
        m, s = layout.n_motors, layout.n_servos
        config = config.for_vehicle(m, s)
        assert config.esc_node_ids is not None and config.esc_indices is not None
        assert config.actuator_ids is not None
        self.config = config
        self.layout = layout
        self.n_motors = m
        self.n_servos = s
        self._esc_node_ids: tuple[int, ...] = config.esc_node_ids
        self._esc_indices: tuple[int, ...] = config.esc_indices
        self._actuator_ids: tuple[int, ...] = config.actuator_ids
        self._motor_max_n = layout.motor_max_thrust_n.copy()
        self._servo_limit_rad = layout.servo_limit_rad.copy()
        # Event wording: the Flying Platform's fans and flaps, any other vehicle's rotors.
        self._motor_word = "fan" if s else "rotor"
        self.on_event = on_event
        self.adapter = SlcanAdapter()
        self.stats = CanStats()
        self.decoder = MessageDecoder()
        self.stats.decoder = self.decoder.counters
        nodes = (*self._esc_node_ids, *((config.servo_node_id,) if s else ()))
        self._encoders = {n: MessageEncoder(source_node_id=n) for n in nodes}
        self._pending: collections.deque[tuple[BusFrame, float]] = collections.deque()
        self._tx = bytearray()
        self.esc_cmd = np.zeros(m, dtype=np.int64)
        self.esc_cmd_s = np.full(m, -math.inf)
        self.servo_cmd_rad = np.zeros(s)
        self.servo_cmd_s = np.full(s, -math.inf)
        self._esc_timed_out = [True] * m
        self._servo_timed_out = [True] * s
        self._servo_pos = {aid: j for j, aid in enumerate(self._actuator_ids)}
        # Lockstep: a complete setpoint is a RawCommand and, with servos, an ArrayCommand.
        self._setpoint_types = frozenset(
            (RAW_COMMAND.default_dtid, *((ARRAY_COMMAND.default_dtid,) if s else ()))
        )
        self.engaged_s: float | None = None
        self._got: set[int] = set()
        self._next_esc_s = 0.0
        self._next_act_s = 0.0
        self._next_node_s = 0.0
        self._start_s: float | None = None

    @property
    def engaged(self) -> bool:
        """The CAN nodes drive the plant's actuators."""
        return self.engaged_s is not None

    def _event(self, t: float, name: str, detail: str = "") -> None:
        if self.on_event is not None:
            self.on_event(t, name, detail)

    # ------------------------------------------------------------------ host side
    def receive(self, data: bytes, now_s: float) -> None:
        """Bytes from the slcan pty; frames wait in order for :meth:`process`."""
        for f in self.adapter.feed(data):
            self._pending.append((f, now_s))
        self._tx += self.adapter.take_replies()

    def pop_tx(self) -> bytes:
        """Bytes for the slcan pty (replies and bus frames)."""
        out = bytes(self._tx)
        self._tx.clear()
        return out

    def complete_setpoint(self) -> bool:
        """A RawCommand and (with servos) an ArrayCommand arrived since :meth:`clear_step`
        (lockstep)."""
        return self._setpoint_types <= self._got

    def clear_step(self) -> None:
        """Start collecting the next lockstep period's commands."""
        self._got.clear()

    def process(self, now_s: float, *, stop_at_complete_setpoint: bool = False) -> bool:
        """Handle pending frames at sim time ``now_s``.

        Returns
        -------
        bool
            Lockstep: whether a complete command is in; otherwise whether a command arrived.
        """
        got = False
        while self._pending:
            if stop_at_complete_setpoint and self.complete_setpoint():
                break
            frame, _ = self._pending.popleft()
            try:
                tr = self.decoder.feed(frame.can_id, frame.data, now_s, extended=frame.extended)
            except PayloadError as exc:
                self.stats.decode_errors += 1
                logger.debug("t=%.3f %s", now_s, exc)
                continue
            if tr is None:
                continue
            if tr.data_type_id == RAW_COMMAND.default_dtid:
                self._on_raw(tr.message, now_s)
                got = True
            elif tr.data_type_id == ARRAY_COMMAND.default_dtid:
                self._on_array(tr.message, now_s)
                got = True
            self._got.add(tr.data_type_id)
        if stop_at_complete_setpoint:
            return self.complete_setpoint()
        return got

    def _on_raw(self, msg: Message, now_s: float) -> None:
        self.stats.raw_commands += 1
        cmd = list(msg.cmd)
        for motor, index in enumerate(self._esc_indices):
            if index < len(cmd):
                self.esc_cmd[motor] = cmd[index]
                self.esc_cmd_s[motor] = now_s
        if self.engaged_s is None:
            self.engaged_s = now_s
            logger.info("t=%.3f CAN engaged: actuators follow the ESC and servo nodes", now_s)
            self._event(now_s, "can_engaged", "")

    def _on_array(self, msg: Message, now_s: float) -> None:
        self.stats.array_commands += 1
        for c in msg.commands:
            j = self._servo_pos.get(c.actuator_id)
            v = c.command_value
            if j is None or not math.isfinite(v):
                self.stats.ignored_commands += 1
                continue
            limit = float(self._servo_limit_rad[j])
            if c.command_type == COMMAND_TYPE_POSITION:
                angle = v
            elif c.command_type == COMMAND_TYPE_UNITLESS:
                angle = v * limit
            else:
                self.stats.ignored_commands += 1
                continue
            self.servo_cmd_rad[j] = min(max(angle, -limit), limit)
            self.servo_cmd_s[j] = now_s

    # ------------------------------------------------------------------ plant side
    def actuator_commands(self, now_s: float) -> tuple[FloatArray, FloatArray]:
        """Motor thrust commands (M,), N, and servo commands (S,), rad (the Flying Platform:
        fans 1–3; flaps 1a, 1b, 2a, …), after the node timeouts."""
        timeout = self.config.command_timeout_s
        esc_live = now_s - self.esc_cmd_s <= timeout
        servo_live = now_s - self.servo_cmd_s <= timeout
        for i in range(self.n_motors):
            dead = not bool(esc_live[i])
            if dead and not self._esc_timed_out[i]:
                self.stats.esc_timeouts += 1
                self._event(now_s, "esc_timeout", f"{self._motor_word} {i + 1}: motor stopped")
            self._esc_timed_out[i] = dead
        for j in range(self.n_servos):
            dead = not bool(servo_live[j])
            if dead and not self._servo_timed_out[j]:
                self.stats.servo_timeouts += 1
                self._event(now_s, "servo_timeout", f"flap {j}: to 0 rad")
            self._servo_timed_out[j] = dead
        raw = np.clip(self.esc_cmd, 0, RAW_COMMAND_MAX).astype(np.float64)
        motors = np.where(esc_live, raw / RAW_COMMAND_MAX * self._motor_max_n, 0.0)
        servos = np.where(servo_live, self.servo_cmd_rad, 0.0)
        return motors, servos

    def emit(self, now_s: float, actuators: FloatArray, commands: FloatArray) -> None:
        """Status messages due at ``now_s``.

        Parameters
        ----------
        actuators : array (M + S,)
            Actual motor thrusts, N, then servo angles, rad (after the plant's lag).
        commands : array (M + S,)
            The plant's current commands, same layout.
        """
        cfg = self.config
        m = self.n_motors
        if self._start_s is None:
            self._start_s = now_s
        if now_s + 1e-9 >= self._next_esc_s:
            self._next_esc_s = now_s + 1.0 / cfg.esc_status_rate_hz
            for i, node in enumerate(self._esc_node_ids):
                top = float(self._motor_max_n[i])
                frac = min(max(float(actuators[i]) / top, 0.0), 1.0)
                cmd_frac = min(max(float(commands[i]) / top, 0.0), 1.0)
                msg = ESC_STATUS(
                    error_count=0,
                    voltage=finite("voltage", cfg.supply_voltage_v),
                    current=finite("current", cfg.max_current_a * frac**1.5),
                    temperature=300.0,
                    rpm=round(cfg.max_rpm * math.sqrt(frac)),
                    power_rating_pct=round(100 * cmd_frac),
                    esc_index=self._esc_indices[i],
                )
                self._send(node, msg)
        if self.n_servos and now_s + 1e-9 >= self._next_act_s:
            self._next_act_s = now_s + 1.0 / cfg.actuator_status_rate_hz
            for j, aid in enumerate(self._actuator_ids):
                msg = ACTUATOR_STATUS(
                    actuator_id=aid,
                    position=finite("position", actuators[m + j]),
                    force=0.0,
                    speed=0.0,
                    power_rating_pct=127,  # unknown
                )
                self._send(cfg.servo_node_id, msg)
        if now_s + 1e-9 >= self._next_node_s:
            self._next_node_s = now_s + 1.0 / cfg.node_status_rate_hz
            uptime = int(now_s - self._start_s)
            nodes = list(self._esc_node_ids)
            timed_out = list(self._esc_timed_out)
            if self.n_servos:
                nodes.append(cfg.servo_node_id)
                timed_out.append(any(self._servo_timed_out))
            for node, dead in zip(nodes, timed_out, strict=True):
                health = HEALTH_WARNING if dead else HEALTH_OK
                msg = NODE_STATUS(uptime_sec=uptime, health=health, mode=MODE_OPERATIONAL)
                self._send(node, msg)

    def _send(self, node: int, msg: Message) -> None:
        frames = self._encoders[node].encode(msg, priority=self.config.status_priority)
        for can_id, data in frames:
            self._tx += self.adapter.encode_to_host(BusFrame(can_id, data, True))
        self.stats.status_frames += len(frames)
