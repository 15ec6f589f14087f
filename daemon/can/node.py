"""The daemon's DroneCAN node, without I/O: controls → command frames, NodeStatus, status watch.

The vehicle is M motors and S servos (:class:`mpc.models.actuator_controls.ActuatorLayout`: the
Flying Platform's 3 fans and 6 flaps, a multirotor's N rotors and no servo). Commands (each tick,
in this order, one transfer each):

* esc.RawCommand (1030): element ``esc_indices[i]`` is motor ``i + 1``:
  ``round((c + 1) / 2 · 8191)`` of the motor's normalised control ``c`` ∈ [−1, 1], i.e. linear in
  thrust, 0 ↔ 0 N (motor stopped), 8191 ↔ the motor's ``motor_max_thrust_n``; elements no motor
  uses are 0.
* actuator.ArrayCommand (1010), only when the vehicle has servos: S commands, ``actuator_ids`` in
  group-1 order (the Flying Platform: fan 1 flap a, fan 1 flap b, fan 2 a, …),
  COMMAND_TYPE_POSITION, the angle in rad (float16).

The input is the output of :meth:`daemon.actuators.ActuatorMap.command` — already through the
final clamp — and is clamped again here on the way to integers and float16: a non-finite value
becomes the channel's safe value (motor 0, servo 0 rad), the RawCommand is kept in [0, 8191], a
servo never exceeds ±its limit even after float16 rounding.

Status: esc.Status (by ``esc_index``) and actuator.Status (by ``actuator_id``) are kept with their
receive time; an ESC or servo that has not reported for ``status_timeout_s`` is *silent*
(:meth:`CanNode.silence_changes` reports each change once).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from daemon.can.codec import CanFrame, Transfer, TransferDecoder, TransferEncoder
from daemon.can.dsdl import (
    RAW_COMMAND_MAX,
    SIGNATURES,
    ActuatorCommand,
    ActuatorStatus,
    ArrayCommand,
    DsdlError,
    EscStatus,
    NodeStatus,
    RawCommand,
    float16_bits,
    float16_value,
)
from mpc.models.actuator_controls import N_CONTROLS, ActuatorLayout

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
MAX_ESC_INDEX = 19
"""RawCommand holds at most 20 elements (``int14[<=20]``)."""
SERVO_MASK_SHIFT = 8
"""NodeStatus vendor code: bit ``i`` is motor ``i + 1`` silent, bit ``8 + j`` servo ``j + 1``."""


def fan_raw_command(control: float) -> int:
    """Normalised motor control (−1 ↔ 0 N, +1 ↔ full thrust) → RawCommand value 0 … 8191."""
    if not math.isfinite(control):
        return 0
    return min(max(round((control + 1.0) * 0.5 * RAW_COMMAND_MAX), 0), RAW_COMMAND_MAX)


def flap_position(angle_rad: float, limit_rad: float) -> float:
    """Servo angle clamped to ±limit, rounded to a float16 that is still within ±limit (rad)."""
    if not math.isfinite(angle_rad):
        return 0.0
    a = min(max(angle_rad, -limit_rad), limit_rad)
    bits = float16_bits(a)
    if abs(float16_value(bits)) > limit_rad:
        bits -= 1  # one ulp towards zero (same sign, smaller magnitude)
    return float16_value(bits)


def command_values(
    controls: npt.ArrayLike, layout: ActuatorLayout
) -> tuple[list[int], list[float]]:
    """What the node puts on the bus for 16 normalised controls (groups 0 and 1, as
    :meth:`daemon.actuators.ActuatorMap.controls` gives them): the RawCommand value of each
    motor (M, 0 … 8191) and the float16 angle of each servo (S, rad, within ±its limit). Also
    what ``ihmpc replay`` expects of a recorded tick."""
    c = np.asarray(controls, dtype=np.float64)
    motors = [fan_raw_command(float(c[i])) for i in range(layout.n_motors)]
    servos = [
        flap_position(float(c[N_CONTROLS + j]) * float(limit), float(limit))
        for j, limit in enumerate(layout.servo_limit_rad)
    ]
    return motors, servos


@dataclass(frozen=True, slots=True)
class StatusSample:
    """The last status message of one ESC or actuator.

    Attributes
    ----------
    t_s : float
        Receive time, monotonic s.
    source_node_id : int
        Node that sent it.
    message : EscStatus or ActuatorStatus
        Decoded.
    """

    t_s: float
    source_node_id: int
    message: EscStatus | ActuatorStatus


@dataclass(frozen=True, slots=True)
class SilenceChange:
    """An ESC or actuator went silent or reported again.

    Attributes
    ----------
    kind : str
        ``"esc"`` or ``"actuator"``.
    index : int
        ESC index or actuator id.
    silent : bool
        True: silent now; False: reporting again.
    age_s : float
        Time since its last status (inf if never heard), s.
    """

    kind: str
    index: int
    silent: bool
    age_s: float

    def describe(self) -> str:
        """A short text for the log and STATUSTEXT."""
        what = f"ESC {self.index}" if self.kind == "esc" else f"servo {self.index}"
        if not self.silent:
            return f"{what} reporting again"
        if math.isinf(self.age_s):
            return f"{what} silent: no status yet"
        return f"{what} silent {self.age_s:.2f} s"


class CanNode:
    """ihmpcd as a DroneCAN node.

    Parameters
    ----------
    node_id : int
        Own node id, 1 … 127.
    priority : int
        Priority of the command transfers, 0 (highest) … 31.
    node_status_priority : int
        Priority of NodeStatus.
    esc_indices : sequence of M int
        RawCommand element of motor 1, 2, … (distinct, 0 … 19).
    actuator_ids : sequence of S int
        Actuator id of servo 1, 2, … in group-1 order (distinct; empty with no servo).
    layout : ActuatorLayout
        The vehicle's motors (their thrust at RawCommand 8191) and servos (their limits).
    status_timeout_s : float
        Status older than this is silence, s.
    start_s : float
        Monotonic time the node started (uptime and "never heard" ages count from it), s.
    """

    def __init__(
        self,
        *,
        node_id: int,
        priority: int,
        node_status_priority: int,
        esc_indices: Sequence[int],
        actuator_ids: Sequence[int],
        layout: ActuatorLayout,
        status_timeout_s: float,
        start_s: float,
    ) -> None:
        m, s = layout.n_motors, layout.n_servos
        if len(esc_indices) != m or len(set(esc_indices)) != m:
            raise ValueError(f"esc_indices must be {m} distinct indices, one per motor")
        if len(actuator_ids) != s or len(set(actuator_ids)) != s:
            raise ValueError(f"actuator_ids must be {s} distinct ids, one per servo")
        if not all(0 <= i <= MAX_ESC_INDEX for i in esc_indices):
            raise ValueError(f"ESC indices must be in [0, {MAX_ESC_INDEX}]")
        self.node_id = node_id
        self.priority = priority
        self.node_status_priority = node_status_priority
        self.esc_indices = tuple(esc_indices)
        self.actuator_ids = tuple(actuator_ids)
        self.layout = layout
        self.n_motors = m
        self.n_servos = s
        self._motor_max = [float(t) for t in layout.motor_max_thrust_n]
        self._servo_limit = [float(a) for a in layout.servo_limit_rad]
        self.status_timeout_s = status_timeout_s
        self.start_s = start_s
        self.encoder = TransferEncoder(source_node_id=node_id)
        self.decoder = TransferDecoder(SIGNATURES, own_node_id=node_id)
        self._raw_len = max(esc_indices) + 1
        self.esc_status: dict[int, StatusSample] = {}
        self.actuator_status: dict[int, StatusSample] = {}
        self.nodes_seen: dict[int, tuple[float, NodeStatus]] = {}
        self._silent: dict[tuple[str, int], bool] = {}
        self.commands_sent = 0
        self.decode_errors = 0

    # ------------------------------------------------------------------ commands
    def command_frames(self, controls: FloatArray) -> list[CanFrame]:
        """RawCommand (then ArrayCommand, with servos) frames for one tick.

        Parameters
        ----------
        controls : array (16,)
            Groups 0 and 1 as :class:`daemon.actuators.ActuatorMap` returns them (motors at
            0 … M−1, servos at 8 … 8+S−1, normalised to [−1, 1]).
        """
        motors = [fan_raw_command(float(controls[i])) for i in range(self.n_motors)]
        servos = [
            float(controls[N_CONTROLS + j]) * limit for j, limit in enumerate(self._servo_limit)
        ]
        return self.frames(motors, servos)

    def physical_frames(self, motor_thrust_n: FloatArray, servo_rad: FloatArray) -> list[CanFrame]:
        """RawCommand (then ArrayCommand) frames of a physical command: motor thrusts (M,), N,
        each motor's RawCommand 0 … 8191 spanning 0 … its ``motor_max_thrust_n``; servo angles
        (S values, any shape), rad."""
        motors = [
            fan_raw_command(2.0 * float(t) / top - 1.0)
            for t, top in zip(motor_thrust_n, self._motor_max, strict=True)
        ]
        return self.frames(motors, [float(a) for a in np.asarray(servo_rad).reshape(-1)])

    def frames(self, motor_raw: Sequence[int], servo_rad: Sequence[float]) -> list[CanFrame]:
        """Frames of one RawCommand (motor values 0 … 8191) and, with servos, one ArrayCommand
        (servo angles, rad)."""
        cmd = [0] * self._raw_len
        for motor, index in enumerate(self.esc_indices):
            v = int(motor_raw[motor])
            cmd[index] = min(max(v, 0), RAW_COMMAND_MAX)
        out = self._encode(RawCommand(tuple(cmd)), self.priority)
        if self.n_servos:
            arr = ArrayCommand(
                tuple(
                    ActuatorCommand(
                        aid,
                        ActuatorCommand.POSITION,
                        flap_position(float(servo_rad[j]), self._servo_limit[j]),
                    )
                    for j, aid in enumerate(self.actuator_ids)
                )
            )
            out += self._encode(arr, self.priority)
        self.commands_sent += 1
        return out

    def node_status_frames(
        self, now_s: float, *, health: int, mode: int, sub_mode: int, vendor: int
    ) -> list[CanFrame]:
        """One NodeStatus transfer (uptime from ``start_s``)."""
        msg = NodeStatus(int(max(0.0, now_s - self.start_s)), health, mode, sub_mode, vendor)
        return self._encode(msg, self.node_status_priority)

    def _encode(self, msg: RawCommand | ArrayCommand | NodeStatus, priority: int) -> list[CanFrame]:
        return self.encoder.encode(
            priority=priority,
            data_type_id=msg.DATA_TYPE_ID,
            signature=msg.SIGNATURE,
            payload=msg.encode(),
        )

    # ------------------------------------------------------------------ input
    def on_frame(
        self, can_id: int, data: bytes, t_s: float, *, extended: bool = True
    ) -> Transfer | None:
        """Feed one received frame; status messages update the tables."""
        tr = self.decoder.feed(can_id, data, t_s, extended=extended)
        if tr is None:
            return None
        try:
            if tr.data_type_id == EscStatus.DATA_TYPE_ID:
                esc = EscStatus.decode(tr.payload)
                self.esc_status[esc.esc_index] = StatusSample(t_s, tr.source_node_id, esc)
            elif tr.data_type_id == ActuatorStatus.DATA_TYPE_ID:
                act = ActuatorStatus.decode(tr.payload)
                self.actuator_status[act.actuator_id] = StatusSample(t_s, tr.source_node_id, act)
            elif tr.data_type_id == NodeStatus.DATA_TYPE_ID:
                self.nodes_seen[tr.source_node_id] = (t_s, NodeStatus.decode(tr.payload))
        except DsdlError:
            self.decode_errors += 1
        return tr

    def status_into(
        self,
        now_s: float,
        *,
        esc_rpm: FloatArray,
        esc_current_a: FloatArray,
        esc_age_s: FloatArray,
        servo_position_rad: FloatArray,
    ) -> float:
        """The latest status of each motor and servo, written into preallocated arrays.

        Parameters
        ----------
        now_s : float
            Monotonic time, s (ages count to it).
        esc_rpm, esc_current_a, esc_age_s : arrays (M,), written
            Motors 1 … M (``esc_indices`` order): rpm, rev/min; current, A; age of the last
            esc.Status, s. NaN for a motor never heard.
        servo_position_rad : array (S,), written
            Servos in group-1 order (``actuator_ids``): the last actuator.Status position, rad;
            NaN for a servo never heard.

        Returns
        -------
        float
            Age of the stalest servo's last actuator.Status, s: NaN if no servo has reported
            (or there is none), inf if some have and another never has.
        """
        nan = math.nan
        for i, idx in enumerate(self.esc_indices):
            s = self.esc_status.get(idx)
            if s is None:
                esc_rpm[i] = esc_current_a[i] = esc_age_s[i] = nan
            else:
                m = s.message
                assert isinstance(m, EscStatus)
                esc_rpm[i] = m.rpm
                esc_current_a[i] = m.current
                esc_age_s[i] = now_s - s.t_s
        oldest = -math.inf
        heard = 0
        for j, aid in enumerate(self.actuator_ids):
            a = self.actuator_status.get(aid)
            if a is None:
                servo_position_rad[j] = nan
                oldest = math.inf
            else:
                act = a.message
                assert isinstance(act, ActuatorStatus)
                servo_position_rad[j] = act.position
                oldest = max(oldest, now_s - a.t_s)
                heard += 1
        return oldest if heard else nan

    # ------------------------------------------------------------------ watch
    def _age(self, table: dict[int, StatusSample], key: int, now_s: float) -> float:
        s = table.get(key)
        return math.inf if s is None else now_s - s.t_s

    def silent_mask(self, now_s: float) -> int:
        """Bit ``i``: motor ``i + 1`` silent (bits 0 … M−1); bit ``8 + j``: servo ``j + 1``
        (group-1 order) silent. The Flying Platform: bits 0–2 fans, 8–13 flaps."""
        mask = 0
        for i, idx in enumerate(self.esc_indices):
            if self._age(self.esc_status, idx, now_s) > self.status_timeout_s:
                mask |= 1 << i
        for j, aid in enumerate(self.actuator_ids):
            if self._age(self.actuator_status, aid, now_s) > self.status_timeout_s:
                mask |= 1 << (SERVO_MASK_SHIFT + j)
        return mask

    def silence_changes(self, now_s: float) -> list[SilenceChange]:
        """ESCs and actuators that went silent or came back since the last call.

        Nothing is reported during the first ``status_timeout_s`` after ``start_s``.
        """
        if now_s - self.start_s <= self.status_timeout_s:
            return []
        out = []
        for kind, table, keys in (
            ("esc", self.esc_status, self.esc_indices),
            ("actuator", self.actuator_status, self.actuator_ids),
        ):
            for key in keys:
                age = self._age(table, key, now_s)
                silent = age > self.status_timeout_s
                if self._silent.get((kind, key), False) != silent:
                    self._silent[(kind, key)] = silent
                    out.append(SilenceChange(kind, key, silent, age))
        return out
