"""A ULog writer: PX4's log format, built as bytes (sans-I/O; the caller writes them).

ULog (PX4 docs, ``dev_log/ulog_file_format.md``) is a 16-byte header followed by a stream of
messages, each ``uint16 msg_size`` (payload bytes), ``uint8 msg_type``, payload; everything is
little-endian and unaligned::

    header        b"ULog\\x01\\x12\\x35", version 1, uint64 start timestamp, µs
    'B' flags     compat[8], incompat[8], appended_offsets uint64[3]: always first, 40 bytes
    definitions   'F' formats, 'I' info, 'M' multi info, 'P' parameters
    data          'A' add logged (topic name → msg_id), 'D' data, 'L' logged strings,
                  'O' dropouts (and 'I' / 'M' / 'P', which may also come here)

:class:`ULogWriter` returns each message's bytes and refuses what the format or its readers
cannot take, so a file it built opens in pyulog (PX4's reader, ``ulog_info`` & co.) and in
PlotJuggler:

- a topic is a numpy structured dtype whose first field is ``timestamp`` (``uint64``, µs);
  its format string lists every byte of it (no ``_padding`` fields: ULog has no alignment, and
  readers drop ``_padding*`` values), so any dtype is repacked little-endian without gaps;
- its data is copied byte for byte: float32 stays ``float``, float64 ``double``, NaN payloads
  and infinities included; a topic's timestamps may not go back (the format requires it);
- formats come before the first 'A' (PlotJuggler reads formats only there), and 'L' / 'O'
  after it (PlotJuggler's definitions reader skips an 'L' found before any 'A', and
  pyulog reads 'O' only in the data section);
- parameters are ``int32_t`` or ``float`` (PlotJuggler throws on any other type);
- an info key occurs once per log (readers keep a dictionary).

Example
-------
>>> w = ULogWriter()
>>> dtype = np.dtype([("timestamp", "<u8"), ("thrust_n", "<f4", (3,))])
>>> out = w.header(1_000) + w.format("fan", dtype) + w.info("sys_name", "demo")
>>> msg_id, message = w.add_logged("fan")
>>> out += message + w.data(msg_id, np.zeros(2, dtype))
"""

from __future__ import annotations

import enum
import logging
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

__all__ = [
    "MAGIC",
    "MAX_KEY_BYTES",
    "MAX_PAYLOAD_BYTES",
    "LogLevel",
    "ULogError",
    "ULogWriter",
    "format_string",
    "packed_dtype",
    "split_utf8",
]

MAGIC = b"ULog\x01\x12\x35"
VERSION = 1
#: A message's payload is counted by a uint16.
MAX_PAYLOAD_BYTES = 0xFFFF
#: An info/parameter key (``"type name"``) is counted by a uint8.
MAX_KEY_BYTES = 0xFF

#: numpy (kind, itemsize) → ULog type.
_TYPES = {
    ("u", 1): "uint8_t",
    ("i", 1): "int8_t",
    ("u", 2): "uint16_t",
    ("i", 2): "int16_t",
    ("u", 4): "uint32_t",
    ("i", 4): "int32_t",
    ("u", 8): "uint64_t",
    ("i", 8): "int64_t",
    ("f", 4): "float",
    ("f", 8): "double",
    ("b", 1): "bool",
    ("S", 1): "char",
}
#: Names in formats and keys: C identifiers (readers split on ' ', ';', ':' and '[').
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
#: Info and parameter keys may be dotted (``controller.laguerre_a``, ``unit.topic.field``).
_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*\Z")

_HEADER = struct.Struct("<HB")


class ULogError(ValueError):
    """A message the ULog format or its readers cannot take, or one out of order."""


class LogLevel(enum.IntEnum):
    """Levels of a logged string ('L'), as the Linux kernel's; written as ASCII '0'..'7'."""

    EMERG = 0
    ALERT = 1
    CRIT = 2
    ERR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7

    @property
    def code(self) -> int:
        """The byte in the message: ``ord('0') + level``."""
        return ord("0") + self.value


def packed_dtype(dtype: npt.DTypeLike) -> np.dtype[Any]:
    """``dtype`` as ULog lays it out: the same fields in the same order, little-endian and
    packed (no gaps, no trailing bytes).

    Raises
    ------
    ULogError
        A field ULog cannot describe: a nested structure, a multi-dimensional array, a type
        without a ULog name (complex, datetime, object, unicode), a name that is not a C
        identifier or starts with ``_padding`` (readers drop those fields).
    """
    dt = np.dtype(dtype)
    if dt.names is None:
        raise ULogError(f"{dt}: not a structured dtype")
    fields: list[tuple[Any, ...]] = []
    for name in dt.names:
        sub = dt.fields[name][0] if dt.fields else dt
        _check_name(name, "field")
        if name.startswith("_padding"):
            raise ULogError(f"field {name}: readers ignore _padding fields")
        base, shape = sub.base, sub.shape
        if len(shape) > 1:
            raise ULogError(f"field {name}: {len(shape)}-dimensional; ULog arrays are 1-D")
        if base.names is not None:
            raise ULogError(f"field {name}: nested structures are not supported")
        if base.kind == "S" and base.itemsize > 1:
            if shape:
                raise ULogError(f"field {name}: an array of strings")
            shape = (base.itemsize,)  # S8 is char[8]
            base = np.dtype("S1")
        _ulog_type(base, name)
        le = base.newbyteorder("<") if base.itemsize > 1 else base
        fields.append((name, le, shape) if shape else (name, le))
    return np.dtype(fields)


def format_string(name: str, dtype: npt.DTypeLike) -> str:
    """The 'F' message text of a topic: ``name:uint64_t timestamp;float[3] thrust_n;``."""
    _check_name(name, "format")
    dt = packed_dtype(dtype)
    parts = []
    for field in dt.names or ():
        sub = dt.fields[field][0] if dt.fields else dt
        kind = _ulog_type(sub.base, field)
        parts.append(f"{kind}[{sub.shape[0]}] {field};" if sub.shape else f"{kind} {field};")
    return f"{name}:{''.join(parts)}"


def split_utf8(text: str, max_bytes: int) -> Iterator[bytes]:
    """``text`` as UTF-8 in pieces of at most ``max_bytes`` bytes, never splitting a
    character (readers decode each piece on its own)."""
    if max_bytes < 4:
        raise ULogError(f"pieces of {max_bytes} bytes cannot hold every UTF-8 character")
    data = text.encode("utf-8")
    start = 0
    while start < len(data):
        end = min(start + max_bytes, len(data))
        while end < len(data) and (data[end] & 0xC0) == 0x80:  # a continuation byte
            end -= 1
        yield data[start:end]
        start = end


@dataclass(frozen=True, slots=True)
class _Subscription:
    msg_id: int
    name: str
    multi_id: int
    dtype: np.dtype[Any]


class ULogWriter:
    """Builds a ULog file message by message; every method returns the bytes to append.

    Keeps what it needs to check the order and the uniqueness rules (section, formats, info
    keys, subscriptions, each topic's last timestamp); it never writes anything itself.
    Call :meth:`header` first.
    """

    def __init__(self) -> None:
        self._started = False
        self._data_section = False  # from the first 'A' on
        self._formats: dict[str, np.dtype[Any]] = {}
        self._info_keys: set[str] = set()
        self._subs: dict[int, _Subscription] = {}
        self._sub_names: set[tuple[str, int]] = set()
        self._last_us: dict[int, int] = {}

    # -- header and definitions -------------------------------------------------------------

    def header(self, timestamp_us: int) -> bytes:
        """The file header and the flag bits ('B', 40 bytes, nothing appended).

        Parameters
        ----------
        timestamp_us : int
            Start of the log, µs, on the clock of the messages' timestamps.
        """
        if self._started:
            raise ULogError("the header is written once, first")
        self._started = True
        flags = bytes(8) + bytes(8) + struct.pack("<3Q", 0, 0, 0)
        return (
            MAGIC
            + bytes([VERSION])
            + struct.pack("<Q", _u64(timestamp_us, "start timestamp"))
            + _message("B", flags)
        )

    def format(self, name: str, dtype: npt.DTypeLike) -> bytes:
        """A format definition ('F') of the topic ``name`` with the fields of ``dtype``.

        Raises
        ------
        ULogError
            After the first :meth:`add_logged`, a name defined twice, a field ULog cannot
            describe (:func:`packed_dtype`).
        """
        self._check_started()
        if self._data_section:
            raise ULogError(f"format {name}: formats come before the first add_logged")
        if name in self._formats:
            raise ULogError(f"format {name}: defined twice")
        text = format_string(name, dtype)
        self._formats[name] = packed_dtype(dtype)
        return _message("F", text.encode("ascii"))

    def info(self, key: str, value: str | bytes | bool | int | float | np.generic) -> bytes:
        """An information message ('I').

        The type follows the value: ``str`` → ``char[n]`` (UTF-8 bytes), ``bytes`` →
        ``uint8_t[n]``, ``bool`` → ``bool``, ``int`` → ``int32_t`` (``int64_t`` beyond),
        ``float`` → ``double``, a numpy scalar → its own type (``np.uint32(…)`` for
        ``ver_sw_release``).

        Raises
        ------
        ULogError
            A key used before (in 'I'), a key too long or not a dotted identifier.
        """
        self._check_started()
        if key in self._info_keys:
            raise ULogError(f"info {key}: a key occurs once per log")
        body = _keyed(key, value)
        self._info_keys.add(key)
        return _message("I", body)

    def info_multiple(self, key: str, value: str | bytes, *, continued: bool = False) -> bytes:
        """One multi information message ('M'): ``continued`` appends to the previous value of
        the same key (readers keep a list of lists)."""
        self._check_started()
        return _message("M", bytes([int(continued)]) + _keyed(key, value))

    def info_multiple_text(self, key: str, text: str, *, max_bytes: int = MAX_KEY_BYTES) -> bytes:
        """``text`` as one multi-info value in 'M' messages of at most ``max_bytes`` bytes of key
        and value together (the first one not continued, the rest continued), split between
        characters.

        The format allows 64 KiB a message; the default keeps each within the 255 bytes PX4's
        own logger has for key and value (``ulog_message_info_multiple_header_s``), so that a
        reader sized on it takes them too. ``"".join(chunks)`` restores ``text`` exactly.
        """
        room = max_bytes - len(f"char[{max_bytes}] {key}".encode())
        out = bytearray()
        pieces = list(split_utf8(text, room)) or [b""]  # an empty text is one empty value
        for k, piece in enumerate(pieces):
            out += self.info_multiple(key, piece.decode("utf-8"), continued=k > 0)
        return bytes(out)

    def parameter(self, name: str, value: bool | int | float | np.generic) -> bytes:
        """A parameter ('P'): ``int32_t`` for integers and booleans (0/1), ``float`` (32-bit)
        for the rest. Before the data section it is an initial value, after it a change.

        Raises
        ------
        ULogError
            An integer outside int32, a finite float beyond float32's range, or a bad name.
        """
        self._check_started()
        if isinstance(value, bool | np.bool_):
            scalar: np.generic = np.int32(int(value))
        elif isinstance(value, int | np.integer):
            if not -(2**31) <= int(value) < 2**31:
                raise ULogError(f"parameter {name}: {value} does not fit int32")
            scalar = np.int32(int(value))
        elif isinstance(value, float | np.floating):
            v = float(value)
            if np.isfinite(v) and abs(v) > float(np.finfo(np.float32).max):
                raise ULogError(f"parameter {name}: {v!r} does not fit float32")
            scalar = np.float32(v)
        else:
            raise ULogError(f"parameter {name}: {type(value).__name__} is not int or float")
        return _message("P", _keyed(name, scalar))

    # -- data section -----------------------------------------------------------------------

    def add_logged(self, name: str, *, multi_id: int = 0) -> tuple[int, bytes]:
        """Subscribe the topic ``name`` (defined by :meth:`format`): its ``msg_id`` (0, 1, …
        in order) and the 'A' message. The data section starts here.

        Raises
        ------
        ULogError
            An undefined format, one without a leading ``uint64_t timestamp``, a topic and
            instance subscribed twice, more than 65536 subscriptions.
        """
        self._check_started()
        dtype = self._formats.get(name)
        if dtype is None:
            raise ULogError(f"add_logged {name}: no format of that name")
        names = dtype.names or ()
        if not names or names[0] != "timestamp" or dtype["timestamp"] != np.dtype("<u8"):
            raise ULogError(f"add_logged {name}: a topic's first field is uint64_t timestamp")
        if (name, multi_id) in self._sub_names:
            raise ULogError(f"add_logged {name} (instance {multi_id}): subscribed twice")
        if not 0 <= multi_id <= 0xFF:
            raise ULogError(f"add_logged {name}: multi_id {multi_id} is not a uint8")
        msg_id = len(self._subs)
        if msg_id > 0xFFFF:
            raise ULogError("add_logged: msg_id is a uint16; no more subscriptions")
        self._data_section = True
        self._subs[msg_id] = _Subscription(msg_id, name, multi_id, dtype)
        self._sub_names.add((name, multi_id))
        body = struct.pack("<BH", multi_id, msg_id) + name.encode("ascii")
        return msg_id, _message("A", body)

    def data_rows(self, msg_id: int, records: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
        """The 'D' messages of ``records`` as a 2-D array, one message a row (so that a caller
        can interleave topics with ``np.hstack`` before writing ``.tobytes()``).

        Parameters
        ----------
        msg_id : int
            From :meth:`add_logged`.
        records : numpy structured array (or one record)
            The topic's fields, by name and in order, each of the format's type and shape
            (any byte order or alignment); copied byte for byte.

        Raises
        ------
        ULogError
            An unknown ``msg_id``, fields that differ from the format, a timestamp that goes
            back (within ``records`` or from the last call for this ``msg_id``).
        """
        sub = self._subs.get(msg_id)
        if sub is None:
            raise ULogError(f"data: msg_id {msg_id} was not subscribed (add_logged)")
        recs = np.atleast_1d(np.asarray(records))
        if recs.ndim != 1:
            raise ULogError(f"data {sub.name}: records must be one-dimensional")
        try:
            same = packed_dtype(recs.dtype) == sub.dtype
        except ULogError:
            same = False
        if not same:
            raise ULogError(f"data {sub.name}: fields {recs.dtype} differ from {sub.dtype}")
        ts = recs["timestamp"].astype(np.uint64)
        if ts.size:
            last = self._last_us.get(msg_id, 0)
            if int(ts[0]) < last or bool(np.any(ts[1:] < ts[:-1])):
                raise ULogError(f"data {sub.name}: timestamps go back")
            self._last_us[msg_id] = int(ts[-1])
        item = sub.dtype.itemsize
        if 2 + item > MAX_PAYLOAD_BYTES:
            raise ULogError(f"data {sub.name}: {2 + item} bytes a message, more than 65535")
        n = len(recs)
        out = np.empty((n, 5 + item), dtype=np.uint8)
        out[:, :5] = np.frombuffer(
            _HEADER.pack(2 + item, ord("D")) + struct.pack("<H", msg_id), np.uint8
        )
        body = out[:, 5:]
        if recs.dtype == sub.dtype:  # the usual case: one copy of the whole block
            body[...] = np.ascontiguousarray(recs).view(np.uint8).reshape(n, item)
        else:  # another byte order, alignment or S<n> for char[n]: field by field, as bytes
            for name in sub.dtype.names or ():
                dt, offset = sub.dtype.fields[name][:2] if sub.dtype.fields else (None, 0)
                assert dt is not None
                body[:, offset : offset + dt.itemsize] = _field_bytes(recs[name], n, dt.itemsize)
        return out

    def data(self, msg_id: int, records: npt.NDArray[Any]) -> bytes:
        """The 'D' messages of ``records``, in order (:meth:`data_rows`)."""
        return self.data_rows(msg_id, records).tobytes()

    def logging(self, level: LogLevel | int, timestamp_us: int, text: str) -> bytes:
        """A logged string ('L') at ``timestamp_us`` (µs, the topics' clock).

        Raises
        ------
        ULogError
            Before the first :meth:`add_logged`, or a text longer than a message holds.
        """
        self._check_data("logging")
        body = struct.pack("<BQ", LogLevel(level).code, _u64(timestamp_us, "timestamp"))
        return _message("L", body + text.encode("utf-8"))

    def dropout(self, duration_ms: int) -> bytes:
        """A dropout ('O'): ``duration_ms`` ms of messages lost just before this point."""
        self._check_data("dropout")
        if not 0 <= duration_ms <= 0xFFFF:
            raise ULogError(f"dropout: {duration_ms} ms is not a uint16")
        return _message("O", struct.pack("<H", duration_ms))

    def _check_started(self) -> None:
        if not self._started:
            raise ULogError("the header comes first")

    def _check_data(self, what: str) -> None:
        self._check_started()
        if not self._data_section:
            raise ULogError(f"{what}: only in the data section (after the first add_logged)")


def _message(kind: str, payload: bytes) -> bytes:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ULogError(f"'{kind}' message of {len(payload)} bytes; at most 65535")
    return _HEADER.pack(len(payload), ord(kind)) + payload


def _keyed(key: str, value: str | bytes | bool | int | float | np.generic) -> bytes:
    """``uint8 key_len, "type key", value`` of an info or parameter message."""
    if not _KEY.match(key):
        raise ULogError(f"key {key!r}: not a (dotted) identifier")
    if isinstance(value, str):
        raw = value.encode("utf-8")
        kind = f"char[{len(raw)}]"
    elif isinstance(value, bytes):
        raw, kind = value, f"uint8_t[{len(value)}]"
    else:
        if isinstance(value, bool):
            scalar: np.generic = np.bool_(value)
        elif isinstance(value, int):
            if not -(2**63) <= value < 2**63:
                raise ULogError(f"info {key}: {value} does not fit int64")
            scalar = np.int32(value) if -(2**31) <= value < 2**31 else np.int64(value)
        elif isinstance(value, float):
            scalar = np.float64(value)
        elif isinstance(value, np.generic):
            scalar = value
        else:
            raise ULogError(f"info {key}: {type(value).__name__} has no ULog type")
        base = scalar.dtype
        kind = _ulog_type(base, key)
        raw = scalar.astype(base.newbyteorder("<") if base.itemsize > 1 else base).tobytes()
    type_key = f"{kind} {key}".encode("ascii")
    if len(type_key) > MAX_KEY_BYTES:
        raise ULogError(f"key {key}: {len(type_key)} bytes with its type; at most 255")
    return bytes([len(type_key)]) + type_key + raw


def _field_bytes(values: npt.NDArray[Any], n: int, size: int) -> npt.NDArray[np.uint8]:
    """A field's values as ``(n, size)`` little-endian bytes (a byte swap, never a cast)."""
    arr = np.ascontiguousarray(values)
    if arr.dtype.base.byteorder == ">":
        arr = arr.byteswap().view(arr.dtype.newbyteorder("<"))
    return arr.view(np.uint8).reshape(n, size)


def _ulog_type(base: np.dtype[Any], name: str) -> str:
    kind = _TYPES.get((base.kind, base.itemsize))
    if kind is None:
        raise ULogError(f"{name}: numpy type {base} has no ULog type")
    return kind


def _check_name(name: str, what: str) -> None:
    if not _NAME.match(name):
        raise ULogError(f"{what} name {name!r}: not a C identifier")


def _u64(value: int, what: str) -> int:
    if not 0 <= int(value) < 2**64:
        raise ULogError(f"{what} {value}: not a uint64")
    return int(value)
