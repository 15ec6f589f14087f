"""Config schema: checkers declared in dataclass field metadata, tables validated into them.

Every configuration table of the project (the daemon's, the SITL's, the vehicle's and the
controller's) is a frozen dataclass whose fields carry a *checker* and a one-line *doc* in their
metadata::

    @dataclass(frozen=True, slots=True)
    class LinkConfig:
        device: str = field("/dev/ttyS1", string, "serial device path")
        baud: int = field(921600, integer(1200, 12_000_000), "baud rate, symbols/s")

:func:`from_table` validates a table (a mapping, as :mod:`tomllib` reads it) into such a class:
an unknown key is refused with the known ones listed, each value goes through its field's
checker (type and range; an integer given for a float becomes a float, a list a tuple), and
rules between fields are checked by the class's ``cross_check`` method, if it has one. Every
error reads ``source: table.key: what is wrong``. :func:`from_tables` does the same for a whole
document of such tables.

A checker is a function ``value -> value`` raising :class:`ValueError` with what is wrong
(``"must be >= 0, got -1"``); the helpers here build the common ones. A checker of a nested
value (a sub-table) and a ``cross_check`` raise :class:`FieldError` to name the key at fault.

Pure: no I/O, and only the standard library's ``dataclasses``, ``math`` and ``typing``, so that
:mod:`mpc` can declare its checkers here (file reading is in :mod:`configs.files`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Collection, Mapping
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

__all__ = [
    "Check",
    "ConfigError",
    "FieldError",
    "boolean",
    "check_fields",
    "choice",
    "describe",
    "field",
    "from_table",
    "from_tables",
    "integer",
    "integers",
    "number",
    "string",
    "table_of",
    "vector",
]

Check = Callable[[Any], Any]
"""A checker: the value as read -> the value to store; :class:`ValueError` if it is wrong."""

T = TypeVar("T", bound="DataclassInstance")


class ConfigError(ValueError):
    """The base of this package's errors: a configuration is invalid; the message reads
    ``source: table.key: what``."""


class FieldError(ConfigError):
    """A value is wrong, and ``key`` says which part of the table (or value) is at fault.

    Raised by ``cross_check`` methods and ``__post_init__`` checks (``key`` is a field of the
    table) and by checkers of nested values (``key`` is the sub-key); :func:`from_table` turns
    it into ``source: table.key: what``. It does not know the file: ``str()`` is ``key: what``.
    """

    def __init__(self, key: str | None, what: str) -> None:
        super().__init__(f"{key}: {what}" if key else what)
        self.key = key
        self.what = what


# ----------------------------------------------------------------------- field metadata
def field(
    default: Any = dataclasses.MISSING,
    check: Check | None = None,
    doc: str = "",
    *,
    default_factory: Callable[[], Any] | Any = dataclasses.MISSING,
) -> Any:
    """A dataclass field with its checker and its one-line doc (units included) in metadata."""
    if check is None:
        raise TypeError("field: a checker is required")
    metadata = {"check": check, "doc": doc}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def describe(cls: type[DataclassInstance]) -> list[tuple[str, Any, str]]:
    """Every key of a table as ``(key, default, doc)``, in declaration order (for docs)."""
    rows = []
    for f in dataclasses.fields(cls):
        default = f.default
        if default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        rows.append((f.name, default, f.metadata["doc"]))
    return rows


# ----------------------------------------------------------------------- checkers
def _bound(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _out_of_range(
    x: float, lo: float | None, hi: float | None, open_lo: bool, open_hi: bool
) -> str | None:
    """What is wrong with ``x`` for the range, e.g. ``"must be > 0"``; None if it is in it."""
    if lo is not None and (x <= lo if open_lo else x < lo):
        return f"must be {'>' if open_lo else '>='} {_bound(lo)}"
    if hi is not None and (x >= hi if open_hi else x > hi):
        return f"must be {'<' if open_hi else '<='} {_bound(hi)}"
    return None


def number(
    lo: float | None = None,
    hi: float | None = None,
    *,
    open_lo: bool = False,
    open_hi: bool = False,
) -> Check:
    """A finite number (TOML integer or float; not a boolean) in ``[lo, hi]``, as a float.

    ``open_lo`` / ``open_hi`` exclude the bound itself (``> lo`` / ``< hi``).
    """

    def check(v: Any) -> float:
        if not _is_number(v):
            raise ValueError(f"expected a number, got {v!r}")
        x = float(v)
        if not math.isfinite(x):
            raise ValueError(f"expected a finite number, got {v!r}")
        what = _out_of_range(x, lo, hi, open_lo, open_hi)
        if what is not None:
            raise ValueError(f"{what}, got {v!r}")
        return x

    return check


def integer(lo: int | None = None, hi: int | None = None) -> Check:
    """An integer (not a boolean, not a float) in ``[lo, hi]``."""

    def check(v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"expected an integer, got {v!r}")
        if lo is not None and hi is not None and not lo <= v <= hi:
            raise ValueError(f"must be in [{lo}, {hi}], got {v!r}")
        if lo is not None and v < lo:
            raise ValueError(f"must be >= {lo}, got {v!r}")
        if hi is not None and v > hi:
            raise ValueError(f"must be <= {hi}, got {v!r}")
        return int(v)

    return check


def boolean(v: Any) -> bool:
    """``true`` or ``false`` (not 0 or 1)."""
    if not isinstance(v, bool):
        raise ValueError(f"expected true or false, got {v!r}")
    return v


def string(v: Any) -> str:
    """A string."""
    if not isinstance(v, str):
        raise ValueError(f"expected a string, got {v!r}")
    return v


def choice(*options: str) -> Check:
    """One of the strings ``options``."""

    def check(v: Any) -> str:
        if not isinstance(v, str) or v not in options:
            raise ValueError(f"expected one of {', '.join(map(repr, options))}, got {v!r}")
        return v

    return check


def vector(
    n: int,
    lo: float | None = None,
    hi: float | None = None,
    *,
    open_lo: bool = False,
) -> Check:
    """A list of ``n`` finite numbers, each in ``[lo, hi]`` (``(lo, hi]`` with ``open_lo``),
    as a tuple of floats."""

    def check(v: Any) -> tuple[float, ...]:
        if not isinstance(v, list | tuple) or len(v) != n or not all(map(_is_number, v)):
            raise ValueError(f"expected a list of {n} numbers, got {v!r}")
        if not all(math.isfinite(x) for x in v):
            raise ValueError(f"expected a list of {n} finite numbers, got {v!r}")
        for x in v:
            what = _out_of_range(x, lo, hi, open_lo, False)
            if what is not None:
                raise ValueError(f"each {what}, got {v!r}")
        return tuple(float(x) for x in v)

    return check


def integer_list(
    lo: int, hi: int, *, max_len: int, min_len: int = 0, distinct: bool = False
) -> Check:
    """A list of ``min_len`` … ``max_len`` integers, each in ``[lo, hi]`` (and all different
    if ``distinct``), as a tuple."""

    def check(v: Any) -> tuple[int, ...]:
        if (
            not isinstance(v, list | tuple)
            or not min_len <= len(v) <= max_len
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in v)
        ):
            raise ValueError(f"expected a list of {min_len} to {max_len} integers, got {v!r}")
        if not all(lo <= x <= hi for x in v):
            raise ValueError(f"each must be in [{lo}, {hi}], got {v!r}")
        if distinct and len(set(v)) != len(v):
            raise ValueError(f"must be distinct, got {v!r}")
        return tuple(int(x) for x in v)

    return check


def integers(n: int, lo: int, hi: int, *, distinct: bool = False) -> Check:
    """A list of ``n`` integers, each in ``[lo, hi]`` (and all different if ``distinct``), as
    a tuple."""

    def check(v: Any) -> tuple[int, ...]:
        if (
            not isinstance(v, list | tuple)
            or len(v) != n
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in v)
        ):
            raise ValueError(f"expected a list of {n} integers, got {v!r}")
        if not all(lo <= x <= hi for x in v):
            raise ValueError(f"each must be in [{lo}, {hi}], got {v!r}")
        if distinct and len(set(v)) != n:
            raise ValueError(f"must be distinct, got {v!r}")
        return tuple(int(x) for x in v)

    return check


def table_of(
    value: Check, *, keys: Collection[str] | None = None, defaults: Mapping[str, Any] | None = None
) -> Check:
    """A sub-table ``{name: value}``: each value checked by ``value``; names from ``keys`` if
    given; missing names taken from ``defaults``. Returns a new ``dict``."""

    def check(v: Any) -> dict[str, Any]:
        if not isinstance(v, Mapping):
            raise ValueError(f"expected a table, got {v!r}")
        out = dict(defaults or {})
        for name, item in v.items():
            if keys is not None and name not in keys:
                raise FieldError(name, f"unknown key (known: {', '.join(sorted(keys))})")
            try:
                out[name] = value(item)
            except ValueError as exc:
                raise FieldError(name, str(exc)) from None
        return out

    return check


# ----------------------------------------------------------------------- tables
def check_fields(obj: DataclassInstance) -> None:
    """Run every field's checker on an instance's values (for ``__post_init__`` of a class
    that validates on construction too); :class:`FieldError` naming the first wrong field."""
    for f in dataclasses.fields(obj):
        try:
            f.metadata["check"](getattr(obj, f.name))
        except ValueError as exc:
            raise FieldError(f.name, str(exc)) from None


def _message(source: str, path: str, exc: ValueError) -> str:
    if isinstance(exc, FieldError) and exc.key:
        return f"{source}: {path}.{exc.key}: {exc.what}"
    return f"{source}: {path}: {exc}"


def from_table(
    cls: type[T],
    table: Mapping[str, Any],
    *,
    source: str,
    table_name: str,
    base: T | None = None,
    complete: bool = False,
    error: type[ValueError] = ConfigError,
) -> T:
    """Validate one table into ``cls``, a dataclass whose fields were made by :func:`field`.

    Parameters
    ----------
    cls
        The table's dataclass.
    table
        Its keys and values as read.
    source
        The file (or ``"file (command line)"``), the start of every message.
    table_name
        The table's name in the file (``"link"``, ``"px4"``).
    base
        Start from this instance instead of the defaults (overrides: only the given keys change).
    complete
        Every key must be given (the vehicle's parameters have no silent defaults).
    error
        The exception class to raise (a package's own, a :class:`ValueError`).

    Raises
    ------
    error
        ``source: table.key: what is wrong``: an unknown key (the known ones listed), a value
        of the wrong type or out of range, a missing key (``complete``), a rule between keys.
    """
    known = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key not in known:
            raise error(
                f"{source}: {table_name}.{key}: unknown key (known: {', '.join(sorted(known))})"
            )
        try:
            values[key] = known[key].metadata["check"](value)
        except ValueError as exc:
            raise error(_message(source, f"{table_name}.{key}", exc)) from None
    if complete:
        for key in known:
            if key not in table:
                raise error(f"{source}: {table_name}.{key}: missing (required)")
    try:
        obj = cls(**values) if base is None else dataclasses.replace(base, **values)
        cross_check = getattr(obj, "cross_check", None)
        if cross_check is not None:
            cross_check()
    except ValueError as exc:
        raise error(_message(source, table_name, exc)) from None
    return obj


def from_tables(
    document: Mapping[str, Any],
    tables: Mapping[str, type[DataclassInstance]],
    *,
    source: str,
    foreign: Collection[str] = (),
    error: type[ValueError] = ConfigError,
) -> dict[str, Any]:
    """Validate a document of tables: ``{name: instance}`` for the tables it has.

    ``tables`` maps each table's name to its dataclass; names in ``foreign`` belong to
    someone else and are passed over (they must still be tables). Any other name is refused
    with the known ones listed. Missing tables are left out (the caller's defaults apply).
    """
    out: dict[str, Any] = {}
    for name, raw in document.items():
        if name not in tables and name not in foreign:
            known = ", ".join(sorted((*tables, *foreign)))
            raise error(f"{source}: {name}: unknown table (known: {known})")
        if not isinstance(raw, Mapping):
            raise error(f"{source}: {name}: expected a table, got {raw!r}")
        if name in tables:
            out[name] = from_table(tables[name], raw, source=source, table_name=name, error=error)
    return out
