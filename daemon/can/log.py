"""CAN recording in candump ``.log`` format, and readers for replay.

The daemon writes every frame it sends (flag ``T``) and receives (flag ``R``) with
:class:`can.Logger` (``.log`` suffix → python-can's canutils writer, one line per frame:
``(1712345678.123456) can0 10040664#001000200030C0 T``), from a writer thread so that file I/O
never runs on the event loop. Timestamps are Unix time, s.

:func:`read_commands` decodes such a log back into the commands the daemon sent, one row per
tick: the k-th row is the k-th tick whose tick-log record has ``sent = 1`` (both are written in
the same order), so ``ihmpc replay`` can compare them with the ``actuators`` column of the
``.ihtl``.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import numpy.typing as npt

from daemon.can.codec import Transfer, TransferDecoder
from daemon.can.dsdl import (
    RAW_COMMAND_MAX,
    SIGNATURES,
    ActuatorStatus,
    ArrayCommand,
    DsdlError,
    EscStatus,
    RawCommand,
)

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
DEFAULT_ESC_INDICES = (0, 1, 2)
DEFAULT_ACTUATOR_IDS = (1, 2, 3, 4, 5, 6)


class CanLogWriter:
    """candump ``.log`` writer on its own thread.

    A frame is recorded as the transport hands it over (``T``: after ``bus.send`` accepted it;
    ``R``: as received), so the log holds what went on the bus, not what was queued.
    :meth:`close` writes every frame handed over before it; one handed over after it (a
    sender thread that outlived the transport's join) is counted in :attr:`frames_lost`, not
    silently queued behind the end marker. A write error (a full disk) drops that frame
    (counted) and is logged once, its recovery once.

    Parameters
    ----------
    path : Path
        The ``.log`` file (created; parent must exist).
    channel : str
        Channel name written on each line (no whitespace).

    Attributes
    ----------
    frames : int
        Frames written.
    write_errors : int
        Failed writes (each loses its frame).
    """

    #: Longest wait for the writer thread to drain at :meth:`close`, s.
    CLOSE_TIMEOUT_S = 5.0

    def __init__(self, path: Path, *, channel: str = "can0") -> None:
        self.path = Path(path)
        self.channel = channel
        self.frames = 0
        self.write_errors = 0
        self._writer = can.Logger(str(self.path))
        self._queue: queue.SimpleQueue[can.Message | None] = queue.SimpleQueue()
        self._lock = threading.Lock()  # orders the end marker against late frames
        self._closed = False
        self._late = 0  # frames handed over after close
        self._thread = threading.Thread(target=self._run, name="can-log", daemon=True)
        self._thread.start()

    def __call__(self, msg: can.Message) -> None:
        """Queue one frame (thread-safe, never blocks)."""
        msg.channel = self.channel
        with self._lock:
            if self._closed:
                self._late += 1
                if self._late == 1:
                    logger.warning(
                        "CAN log %s: frame handed over after close, not recorded", self.path
                    )
                return
            self._queue.put(msg)

    @property
    def frames_lost(self) -> int:
        """Frames not written: write errors, and frames handed over after :meth:`close`."""
        return self.write_errors + self._late

    def _run(self) -> None:
        failing = False
        while (msg := self._queue.get()) is not None:
            try:
                self._writer.on_message_received(msg)
            except Exception as exc:  # a full disk must not kill the thread, nor flood the log
                self.write_errors += 1  # one frame each
                if not failing:
                    logger.error("CAN log %s: write failed: %s; frames dropped", self.path, exc)
                    failing = True
                continue
            self.frames += 1
            if failing:
                failing = False
                logger.warning(
                    "CAN log %s: writing again (%d frames lost so far)", self.path, self.frames_lost
                )

    def close(self) -> None:
        """Write what is queued, then close the file (blocks for at most CLOSE_TIMEOUT_S)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._queue.put(None)
        self._thread.join(timeout=self.CLOSE_TIMEOUT_S)
        if self._thread.is_alive():
            logger.warning(
                "CAN log %s: writer still busy after %.0f s; closing anyway",
                self.path,
                self.CLOSE_TIMEOUT_S,
            )
        try:
            self._writer.stop()
        except OSError as exc:  # the last buffered lines could not be written
            logger.error("CAN log %s: close failed: %s", self.path, exc)
        if self.frames_lost:
            logger.warning("CAN log %s: %d frames not recorded", self.path, self.frames_lost)


@dataclass(frozen=True, slots=True)
class CommandLog:
    """The commands one node sent, one row per tick.

    Attributes
    ----------
    t_s : ndarray (N,)
        Unix time of the tick's RawCommand, s.
    motor_raw : ndarray (N, M)
        RawCommand values of motors 1 … M (``esc_indices`` order), 0 … 8191.
    motor_fraction : ndarray (N, M)
        ``motor_raw / 8191``: fraction of each motor's thrust at control +1.
    motor_control : ndarray (N, M)
        The same as the normalised control of group 0 (−1 ↔ 0 N, +1 ↔ full thrust).
    servo_rad : ndarray (N, S)
        Servo angles, rad, group-1 order (NaN where the tick's ArrayCommand lacks one; S = 0
        for a vehicle with no servo).
    """

    t_s: FloatArray
    motor_raw: npt.NDArray[np.int64]
    motor_fraction: FloatArray
    motor_control: FloatArray
    servo_rad: FloatArray

    def __len__(self) -> int:
        return len(self.t_s)

    # The Flying Platform's names (fans and flaps), as ``ihmpc`` reads them.
    @property
    def fan_raw(self) -> npt.NDArray[np.int64]:
        """:attr:`motor_raw`."""
        return self.motor_raw

    @property
    def fan_fraction(self) -> FloatArray:
        """:attr:`motor_fraction`."""
        return self.motor_fraction

    @property
    def fan_control(self) -> FloatArray:
        """:attr:`motor_control`."""
        return self.motor_control

    @property
    def flap_rad(self) -> FloatArray:
        """:attr:`servo_rad`."""
        return self.servo_rad


def _decoded(
    path: Path | str, *, sent: bool | None, source_node_id: int | None
) -> Iterator[Transfer]:
    dec = TransferDecoder(SIGNATURES)
    for msg in can.LogReader(str(path)):
        if sent is not None and msg.is_rx == sent:
            continue
        if source_node_id is not None and msg.arbitration_id & 0x7F != source_node_id:
            continue
        tr = dec.feed(
            msg.arbitration_id, bytes(msg.data), msg.timestamp, extended=msg.is_extended_id
        )
        if tr is not None:
            yield tr


def read_commands(
    path: Path | str,
    *,
    node_id: int = 100,
    esc_indices: Sequence[int] = DEFAULT_ESC_INDICES,
    actuator_ids: Sequence[int] = DEFAULT_ACTUATOR_IDS,
) -> CommandLog:
    """Decode the commands ``node_id`` sent (frames flagged ``T``) from a candump ``.log``.

    Each RawCommand starts a tick; the ArrayCommand that follows it (a vehicle with servos)
    completes it.

    Parameters
    ----------
    path : path
        The ``.log`` file.
    node_id : int
        The daemon's node id (``[can] node_id``).
    esc_indices, actuator_ids : sequences
        ``[can] esc_indices`` (one per motor) and ``[can] actuator_ids`` (one per servo; empty
        for a vehicle with no servo). Defaults: the Flying Platform's.
    """
    t: list[float] = []
    motors: list[list[int]] = []
    servos: list[list[float]] = []
    pos = {aid: j for j, aid in enumerate(actuator_ids)}
    for tr in _decoded(path, sent=True, source_node_id=node_id):
        try:
            if tr.data_type_id == RawCommand.DATA_TYPE_ID:
                raw = RawCommand.decode(tr.payload).cmd
                t.append(tr.t_s)
                motors.append([raw[i] if i < len(raw) else 0 for i in esc_indices])
                servos.append([float("nan")] * len(actuator_ids))
            elif tr.data_type_id == ArrayCommand.DATA_TYPE_ID and servos:
                for c in ArrayCommand.decode(tr.payload).commands:
                    if c.actuator_id in pos:
                        servos[-1][pos[c.actuator_id]] = c.command_value
        except DsdlError:
            continue
    motor_raw = np.array(motors, dtype=np.int64).reshape(len(t), len(esc_indices))
    frac = motor_raw / RAW_COMMAND_MAX
    return CommandLog(
        np.array(t, dtype=np.float64),
        motor_raw,
        frac,
        2.0 * frac - 1.0,
        np.array(servos, dtype=np.float64).reshape(len(t), len(actuator_ids)),
    )


@dataclass(frozen=True, slots=True)
class StatusLog:
    """Status messages received, in order.

    Attributes
    ----------
    esc : list of (t_s, source_node_id, EscStatus)
    actuator : list of (t_s, source_node_id, ActuatorStatus)
    """

    esc: list[tuple[float, int, EscStatus]]
    actuator: list[tuple[float, int, ActuatorStatus]]


def read_statuses(path: Path | str) -> StatusLog:
    """esc.Status and actuator.Status received (frames flagged ``R``) in a candump ``.log``."""
    esc: list[tuple[float, int, EscStatus]] = []
    act: list[tuple[float, int, ActuatorStatus]] = []
    for tr in _decoded(path, sent=False, source_node_id=None):
        try:
            if tr.data_type_id == EscStatus.DATA_TYPE_ID:
                esc.append((tr.t_s, tr.source_node_id, EscStatus.decode(tr.payload)))
            elif tr.data_type_id == ActuatorStatus.DATA_TYPE_ID:
                act.append((tr.t_s, tr.source_node_id, ActuatorStatus.decode(tr.payload)))
        except DsdlError:
            continue
    return StatusLog(esc, act)
