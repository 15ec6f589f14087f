"""The tick log's format and its crash-safe reader (the writer is :mod:`daemon.recorder`).

Tick log (``*.ihtl``)
---------------------
A streaming, crash-safe binary format::

    magic     8 bytes   b"IHMPCTL1"
    hlen      4 bytes   little-endian uint32, length of the JSON header
    header    hlen      UTF-8 JSON: {"format": 1, "dtype": numpy descr, "record_size",
                        "mode_names", "status_names", "period_s", "lockstep", ...}
    records   N × record_size bytes, each a little-endian packed row of :data:`TICK_DTYPE`
                        whose last field ``crc`` is the CRC-32 (zlib) of the row's other bytes

Beside it, ``*.events`` (:data:`EVENTS_SUFFIX`) holds what a fixed-size record cannot: each
supervisor transition with its reason, estimator resets, set-point changes (JSON lines).

Records are fixed-size and self-checking. :func:`read_tick_log` reads every record whose CRC
holds: a file cut short (power loss, SIGKILL) reads up to its last complete record, and a
damaged region (a flipped bit, a partial write that left the rest of the file out of step) is
skipped — the reader scans it byte by byte for the next record that checks and reads on from
there, aligned or not. :class:`TickLog` reports the bytes skipped, the gaps and the tail.
"""

from __future__ import annotations

import enum
import json
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

MAGIC = b"IHMPCTL1"
FORMAT_VERSION = 1
EVENTS_SUFFIX = ".events"
"""The events file beside a tick log (same stem): one JSON object a line, ``{"t_s": s on the
tick log's clock, "kind": "transition" | "estimator_reset" | "setpoint" | "setpoint_refused",
...}``; a transition has ``old``, ``new`` and ``reason``, the others ``text``."""


#: ESCs the tick log has room for (``esc_*`` fields): as many as a multirotor may have
#: (``mpc.models.multirotor.MAX_ROTORS``, checked in the tests).
ESC_SLOTS = 8


#: One tick. Times are monotonic seconds; NaN where a value does not exist that tick.
class TickStatus(enum.IntEnum):
    """The tick log's ``status`` code: the controller's solution status, or what the tick did
    without one. One definition for the daemon, the readers and replay."""

    CERTIFIED = 0
    UNCERTIFIED = 1
    TIME_BUDGET = 2
    INFEASIBLE = 3
    SOLVER_ERROR = 4
    FALLBACK = 5
    HOLD = 6
    """The supervisor applied the last plan's predicted input (no solve this tick)."""
    NO_PLAN = 7
    UNKNOWN = 254
    """A solution status this table does not know."""
    NONE = 255
    """No solve and no output."""

    @classmethod
    def of(cls, status: object) -> TickStatus:
        """The code of an ``mpc.Status`` (by its value, e.g. ``"fallback"``); 254 unknown."""
        return _BY_VALUE.get(str(getattr(status, "value", status)), cls.UNKNOWN)

    @property
    def solved(self) -> bool:
        """The controller ran this tick (a solution status, not HOLD or none)."""
        return self.value < 6 or self is TickStatus.NO_PLAN


_BY_VALUE = {s.name.lower(): s for s in TickStatus if s.value < 254}

#: Status name → code, as in the tick log's header ``status_names`` (255: no solve).
STATUS_CODES = {s.name.lower(): int(s) for s in TickStatus if s.value < 254}


TICK_DTYPE = np.dtype(
    [
        ("t_s", "<f8"),  # tick start, monotonic, s
        ("tick", "<u4"),  # tick index (missed ticks included)
        ("mode", "u1"),  # supervisor Mode code
        ("status", "u1"),  # TickStatus code (header "status_names"), 255 = no solve
        ("certified", "u1"),  # 1 when the solution's constraint certificate holds
        ("sent", "u1"),  # 1 when a setpoint was written this tick
        ("iterations", "<u2"),  # Algorithm 1 iterations
        ("missed", "<u2"),  # deadlines skipped just before this tick
        ("lateness_s", "<f4"),  # start − deadline, s (lockstep: start − state receive)
        ("compute_s", "<f4"),  # tick start → setpoint written, s
        ("solve_time_s", "<f4"),  # controller's own solve time, s
        ("state_age_s", "<f4"),  # age of the state used, s
        ("latency_s", "<f4"),  # state received → setpoint written, s
        ("cost", "<f8"),  # QP cost
        ("state", "<f8", (12,)),  # absolute: NED pos m, NED vel m/s, roll pitch yaw rad, FRD rates
        ("x", "<f8", (12,)),  # deviation fed to the controller, yaw-fixed frame
        ("reference", "<f8", (12,)),  # requested reference, absolute, same layout as state
        ("effective_reference", "<f8", (12,)),  # the governor's reference of the plan applied
        # After the clamp, N: the Flying Platform's thrust vectors T1, T2, T3 (body); a
        # multirotor's rotor thrusts, motors 1…N first (PX4's order), the rest NaN.
        ("u", "<f8", (9,)),
        ("actuators", "<f4", (16,)),  # SET_ACTUATOR_CONTROL_TARGET groups 0 and 1, −1..1
        # DroneCAN status (output = can; NaN with MAVLink output or before the first status).
        # Motors 1–8 ([can] esc_indices order; 8: PX4's pass-through motors, the most a
        # multirotor has here); NaN where no motor is. Logs before 8 had 3 (the fans).
        ("esc_rpm", "<f4", (ESC_SLOTS,)),  # esc.Status rpm, rev/min
        ("esc_current_a", "<f4", (ESC_SLOTS,)),  # esc.Status current, A
        ("esc_age_s", "<f4", (ESC_SLOTS,)),  # age of each motor's last esc.Status, s
        ("servo_position_rad", "<f4", (6,)),  # actuator.Status position, group-1 order, rad
        ("servo_age_s", "<f4"),  # age of the stalest flap's last actuator.Status, s
        ("crc", "<u4"),  # CRC-32 of the bytes before it
    ],
    align=False,
)
RECORD_SIZE = TICK_DTYPE.itemsize

_STRUCT_CODES = {"<f8": "d", "<f4": "f", "|u1": "B", "<u2": "H", "<u4": "I"}
#: Every field but ``crc`` as ``(name, width, little-endian dtype)``, width 0 for a scalar
#: (:class:`TickRow`; an array field is packed as its bytes).
_ROW_FIELDS: tuple[tuple[str, int, np.dtype[Any]], ...] = tuple(
    (
        name,
        int(np.prod(TICK_DTYPE[name].shape)) if TICK_DTYPE[name].shape else 0,
        TICK_DTYPE[name].base,
    )
    for name in TICK_DTYPE.names or ()
    if name != "crc"
)
_ROW_STRUCT = struct.Struct(
    "<"
    + "".join(
        f"{width * dtype.itemsize}s" if width else _STRUCT_CODES[dtype.str]
        for _, width, dtype in _ROW_FIELDS
    )
)
assert _ROW_STRUCT.size == RECORD_SIZE - 4, "TICK_DTYPE is packed, its crc last"


def _field_bytes(value: Any, name: str) -> bytes:
    """An array field's bytes from anything but an ndarray of its own dtype and width."""
    width, dtype = _ARRAY_FIELDS[name]
    if value.__class__ is float and value != value:
        return _NAN_FILLED[name]
    if value.__class__ is np.ndarray:
        if value.shape != (width,):
            raise ValueError(f"tick-log field {name}: shape {value.shape}, not ({width},)")
        return bytes(value.astype(dtype).tobytes())  # another dtype: converted as numpy does
    array = np.asarray(value, dtype=dtype)
    if array.ndim:
        if array.shape != (width,):
            raise ValueError(f"tick-log field {name}: {array.shape[0]} values, not {width}")
        return bytes(array.tobytes())
    return bytes(np.full(width, array, dtype).tobytes())


def _packer() -> Any:
    """``pack(row, buffer, offset)``: one ``struct.pack_into`` of every field, written out from
    :data:`_ROW_FIELDS` (straight-line code: a loop over the fields costs as much again)."""
    args = []
    for name, width, dtype in _ROW_FIELDS:
        if not width:
            args.append(f"row[{name!r}]")
        else:
            # An ndarray of the field's width (its dtype, or cast as numpy casts), NaN, or else.
            nbytes = width * dtype.itemsize
            args.append(
                f"(b if (v := row[{name!r}]).__class__ is ndarray and v.dtype is _{dtype.char}"
                f" and len(b := v.tobytes()) == {nbytes}"
                f" else NAN_{name} if v.__class__ is float and v != v"
                f" else LIST_{name}(*v) if v.__class__ is list and len(v) == {width}"
                f" else field_bytes(v, {name!r}))"
            )
    source = (
        "def pack(row, buffer, offset):\n    pack_into(buffer, offset, " + ", ".join(args) + ")\n"
    )
    scope: dict[str, Any] = {
        "pack_into": _ROW_STRUCT.pack_into,
        "ndarray": np.ndarray,
        "field_bytes": _field_bytes,
        **{f"NAN_{name}": blob for name, blob in _NAN_FILLED.items()},
        **{
            f"LIST_{name}": struct.Struct(f"<{width}{_STRUCT_CODES[dtype.str]}").pack
            for name, (width, dtype) in _ARRAY_FIELDS.items()
        },
        "_d": np.dtype("<f8"),
        "_f": np.dtype("<f4"),
    }
    exec(compile(source, "<daemon.ticklog._packer>", "exec"), scope)
    return scope["pack"]


class TickRow(dict[str, Any]):
    """One tick's record as the daemon fills it, packed into a :data:`TICK_DTYPE` row at once.

    ``row[name] = value`` as on a structured scalar of :data:`TICK_DTYPE` (so the control core
    fills either), but the values are kept, not converted: a scalar, or for an array field a
    float (every element) or an ndarray or sequence of its width. They are read by
    :meth:`pack_into`, which must run before any array given is changed (the daemon packs at
    the end of the tick that filled it). Every field starts at 0 and keeps its last value.
    The ``crc`` field is not the row's: the recorder's writer computes it.
    """

    __slots__ = ()

    def __init__(self) -> None:
        super().__init__((name, 0) for name, _, _ in _ROW_FIELDS)

    def pack_into(self, buffer: Any, offset: int) -> None:
        """Pack every field but ``crc`` into ``buffer[offset:offset + RECORD_SIZE - 4]``,
        little-endian, with one ``struct.pack_into`` (an array field as its bytes, converted
        as numpy assigns it: float64 to float32 rounds to nearest).

        Raises
        ------
        ValueError
            A field unknown to :data:`TICK_DTYPE` was set, or an array of another width.
        struct.error, OverflowError
            A scalar does not fit its field (an integer out of range, a float beyond float32).
        """
        if len(self) != len(_ROW_FIELDS):
            unknown = sorted(set(self) - {name for name, _, _ in _ROW_FIELDS})
            raise ValueError(f"unknown tick-log fields: {unknown}")
        _pack(self, buffer, offset)


_NAN_FILLED = {
    name: np.full(width, np.nan, dtype).tobytes() for name, width, dtype in _ROW_FIELDS if width
}
"""An array field's bytes when NaN fills it (no value this tick)."""
_ARRAY_FIELDS = {name: (width, dtype) for name, width, dtype in _ROW_FIELDS if width}
_pack = _packer()


#: Fields added after format 1's first dtype (the CAN status, issue 6): a log written before
#: them reads with these set to NaN (:func:`read_tick_log`).
CAN_STATUS_FIELDS = ("esc_rpm", "esc_current_a", "esc_age_s", "servo_position_rad", "servo_age_s")

#: Added with the reference governor (issue 9); NaN in older logs.
GOVERNOR_FIELDS = ("effective_reference",)


@dataclass(frozen=True, slots=True)
class TickLog:
    """A tick log read back.

    Attributes
    ----------
    header : dict
        The JSON header.
    records : numpy structured array of TICK_DTYPE
        Every complete, CRC-valid record, in order.
    ignored_bytes : int
        Bytes after the last good record: a tail cut short, or damage with no good record
        after it. 0 for a file closed cleanly.
    missing_fields : tuple of str
        Fields of :data:`TICK_DTYPE` the file does not have (an older log); they read as NaN
        (floats) or 0 (integers).
    skipped_bytes : int
        Bytes between good records that did not form one (corrupt records, the remains of a
        partial write), over all gaps.
    gaps : int
        Damaged regions skipped: places where ``records`` is not contiguous in the file. The
        ticks lost in them show as jumps of the ``tick`` field.
    """

    header: dict[str, Any]
    records: npt.NDArray[Any]
    ignored_bytes: int
    missing_fields: tuple[str, ...] = ()
    skipped_bytes: int = 0
    gaps: int = 0

    def current_records(self) -> npt.NDArray[Any]:
        """The records as :data:`TICK_DTYPE` (a copy when the file's dtype differs).

        Fields the file lacks are NaN (floats) or 0 (integers). A file with fields that
        :data:`TICK_DTYPE` does not know (a newer writer) is returned as it is.
        """
        return _upgrade(self.records)[0]


def _upgrade(records: npt.NDArray[Any]) -> tuple[npt.NDArray[Any], tuple[str, ...]]:
    """Records of another dtype as :data:`TICK_DTYPE`: common fields copied, new ones NaN/0.

    Fields the file has and :data:`TICK_DTYPE` does not (a newer writer) are kept as they
    are: then the records are returned unchanged.
    """
    names = records.dtype.names or ()
    current = TICK_DTYPE.names or ()
    if records.dtype == TICK_DTYPE or any(n not in current for n in names):
        return records, ()
    out = np.zeros(len(records), dtype=TICK_DTYPE)
    missing = tuple(n for n in current if n not in names)
    for n in missing:
        if out.dtype[n].base.kind == "f":
            out[n] = np.nan
    for n in names:
        old, new = records.dtype[n].shape, TICK_DTYPE[n].shape
        if old != new and len(old) == len(new) == 1 and old[0] < new[0]:
            # A field grown since (esc_*: 3 → 8): the file's elements first, NaN after.
            out[n][:, old[0] :] = np.nan
            out[n][:, : old[0]] = records[n]
        else:
            out[n] = records[n]
    return out, missing


#: Records whose CRCs are checked per step of the reader's aligned path (the first steps after
#: a resync are smaller, so that damage close behind costs little).
_RUN_BLOCK = 1024
#: Byte offsets tested per vectorised step of the reader's resync scan (growing from one record).
_SCAN_CHUNK = 1 << 16


def read_tick_log(path: str | os.PathLike[str]) -> TickLog:
    """Read every complete, CRC-valid record of a tick log, skipping damaged regions.

    Parameters
    ----------
    path : path-like
        The ``.ihtl`` file.

    The record layout comes from the file's header, so logs written with an older
    :data:`TICK_DTYPE` (e.g. before the CAN status fields) still read: ``records`` keeps the
    file's own dtype (byte for byte what was written), ``missing_fields`` names the fields of
    the current dtype it lacks and :meth:`TickLog.current_records` converts (NaN for those).

    Records are read at header + k · record_size while their CRCs hold. After a record that
    does not check, every byte offset from the next byte on is tried (so a stream a partial
    write put out of step is found again) until a record checks whose ``tick`` and ``t_s`` do
    not go back from the last good record's; reading goes on, aligned, from there. A CRC-32
    match by chance is negligible (2⁻³² per offset tried, and the plausibility filter first).
    The undamaged path costs one ``zlib.crc32`` per record; the byte-wise scan runs only
    over damaged bytes.

    Returns
    -------
    TickLog
        ``log.records["t_s"]``, ``log.records["state"][:, 2]`` etc. for plotting;
        ``log.gaps`` and ``log.skipped_bytes`` say what was skipped, ``log.ignored_bytes`` the
        tail after the last good record.

    Raises
    ------
    ValueError
        When the file is not a tick log or its header is cut short.
    """
    data = Path(path).read_bytes()
    header, hlen = _header(data, path)
    dtype = np.dtype(
        [tuple(f) if len(f) == 2 else (f[0], f[1], tuple(f[2])) for f in header["dtype"]]
    )
    size = dtype.itemsize
    body = memoryview(data)[12 + hlen :]
    runs: list[tuple[int, int]] = []  # (byte offset in body, records) of contiguous good runs
    pos = skipped = gaps = 0
    while True:
        k = _valid_run(body, pos, size)
        if k:
            runs.append((pos, k))
            pos += k * size
        if len(body) - pos < size:
            break
        after = _last_time(body, runs, dtype)
        found = _resync(body, pos + 1, dtype, after)
        if found is None:
            break
        skipped += found - pos
        gaps += 1
        pos = found
    good = bytearray().join(body[s : s + k * size] for s, k in runs)
    records = np.frombuffer(good, dtype=dtype)
    names = dtype.names or ()
    missing = tuple(n for n in TICK_DTYPE.names or () if n not in names)
    return TickLog(header, records, len(body) - pos, missing, skipped, gaps)


def read_tick_log_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Only the JSON header of a tick log (``period_s``, ``lockstep``, ``config``, …).

    Raises
    ------
    ValueError
        When the file is not a tick log or its header is cut short.
    """
    with open(path, "rb") as f:
        head = f.read(12)
        if len(head) == 12 and head[:8] == MAGIC:
            head += f.read(struct.unpack_from("<I", head, 8)[0])
    return _header(head, path)[0]


def _header(data: bytes, path: str | os.PathLike[str]) -> tuple[dict[str, Any], int]:
    if len(data) < 12 or data[:8] != MAGIC:
        raise ValueError(f"{path}: not an ihmpc tick log")
    (hlen,) = struct.unpack_from("<I", data, 8)
    if len(data) < 12 + hlen:
        raise ValueError(f"{path}: header cut short")
    return json.loads(data[12 : 12 + hlen].decode("utf-8")), hlen


def _valid_run(body: memoryview, pos: int, size: int) -> int:
    """How many consecutive records from byte ``pos`` of ``body`` have a valid CRC."""
    n = (len(body) - pos) // size
    good, block = 0, 64
    while good < n:
        m = min(block, n - good)
        block = min(4 * block, _RUN_BLOCK)
        base = pos + good * size
        stored = np.ndarray((m,), "<u4", buffer=body, offset=base + size - 4, strides=(size,))
        offsets = range(base, base + m * size, size)
        crc = np.fromiter((zlib.crc32(body[o : o + size - 4]) for o in offsets), np.uint32, m)
        bad = np.flatnonzero(crc != stored)
        if bad.size:
            return good + int(bad[0])
        good += m
    return good


def _last_time(
    body: memoryview, runs: list[tuple[int, int]], dtype: np.dtype[Any]
) -> tuple[float, int] | None:
    """``(t_s, tick)`` of the last good record, None before the first or without the fields."""
    fields: dict[str, Any] = dict(dtype.fields or {})
    if not runs or "t_s" not in fields or "tick" not in fields:
        return None
    start, k = runs[-1]
    last = np.frombuffer(body, dtype=dtype, count=1, offset=start + (k - 1) * dtype.itemsize)
    return float(last["t_s"][0]), int(last["tick"][0])


def _resync(
    body: memoryview, start: int, dtype: np.dtype[Any], after: tuple[float, int] | None
) -> int | None:
    """The first byte offset ≥ ``start`` of a record with a valid CRC that can follow
    ``after`` (its ``t_s`` and ``tick`` not smaller); None if there is none."""
    size = dtype.itemsize
    end = len(body) - size + 1  # offsets at which a whole record fits
    raw = np.frombuffer(body, dtype=np.uint8)
    fields: dict[str, Any] = dict(dtype.fields or {})
    lo, chunk = start, size
    while lo < end:
        offsets = np.arange(lo, min(lo + chunk, end))
        lo += chunk
        chunk = min(4 * chunk, _SCAN_CHUNK)
        if after is not None:  # vectorised pre-filter: most garbage fails it
            t_s = _gather(raw, offsets + fields["t_s"][1], fields["t_s"][0])
            tick = _gather(raw, offsets + fields["tick"][1], fields["tick"][0])
            offsets = offsets[~(t_s < after[0]) & (tick >= after[1])]
        for o in offsets.tolist():
            if zlib.crc32(body[o : o + size - 4]) == int.from_bytes(
                body[o + size - 4 : o + size], "little"
            ):
                return int(o)
    return None


def _gather(raw: npt.NDArray[np.uint8], at: npt.NDArray[np.intp], dtype: np.dtype[Any]) -> Any:
    """The scalar of ``dtype`` starting at each byte offset ``at`` of ``raw``."""
    return raw[at[:, None] + np.arange(dtype.itemsize)].view(dtype)[:, 0]
