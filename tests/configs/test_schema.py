"""configs.schema: the checkers, and tables validated into dataclasses with ``file: table.key``
errors."""

from __future__ import annotations

import ast
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from configs import schema
from configs.schema import (
    ConfigError,
    FieldError,
    boolean,
    choice,
    field,
    from_table,
    from_tables,
    integer,
    integers,
    number,
    string,
    table_of,
    vector,
)

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Box:
    """A small table: every kind of checker, and a rule between two keys."""

    name: str = field("box", string, "a name")
    size_m: float = field(1.0, number(0.0, 10.0, open_lo=True), "edge, m")
    count: int = field(3, integer(1, 9), "how many")
    shiny: bool = field(False, boolean, "polished")
    colour: str = field("red", choice("red", "blue"), "paint")
    corner_m: tuple[float, float, float] = field((0.0, 0.0, 0.0), vector(3), "NED, m")
    ids: tuple[int, ...] = field((1, 2), integers(2, 0, 9, distinct=True), "ids")
    rates_hz: dict[str, float] = field(
        check=table_of(number(0.0), keys=("a", "b"), defaults={"a": 1.0, "b": 2.0}),
        doc="rates, Hz",
        default_factory=lambda: {"a": 1.0, "b": 2.0},
    )
    min_m: float = field(0.0, number(), "lower, m")
    max_m: float = field(1.0, number(), "upper, m")

    def cross_check(self) -> None:
        if self.max_m < self.min_m:
            raise FieldError("max_m", f"must be >= min_m = {self.min_m:g}")


def build(**table: Any) -> Box:
    return from_table(Box, table, source="f.toml", table_name="box")


def test_defaults_conversions_and_sub_tables() -> None:
    assert build() == Box()
    b = build(size_m=2, corner_m=[1, 2.5, -3], ids=[4, 5], rates_hz={"b": 0})
    assert b.size_m == 2.0 and isinstance(b.size_m, float)
    assert b.corner_m == (1.0, 2.5, -3.0) and b.ids == (4, 5)
    assert b.rates_hz == {"a": 1.0, "b": 0.0}  # missing names keep their defaults
    assert schema.describe(Box)[0] == ("name", "box", "a name")
    assert dict((k, d) for k, d, _ in schema.describe(Box))["rates_hz"] == {"a": 1.0, "b": 2.0}


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"sise_m": 1}, "f.toml: box.sise_m: unknown key (known: colour, corner_m, count, ids,"),
        ({"name": 3}, "f.toml: box.name: expected a string, got 3"),
        ({"size_m": "1 m"}, "f.toml: box.size_m: expected a number, got '1 m'"),
        ({"size_m": True}, "f.toml: box.size_m: expected a number, got True"),
        ({"size_m": math.nan}, "f.toml: box.size_m: expected a finite number, got nan"),
        ({"size_m": 0}, "f.toml: box.size_m: must be > 0, got 0"),
        ({"size_m": 10.5}, "f.toml: box.size_m: must be <= 10, got 10.5"),
        ({"count": 2.0}, "f.toml: box.count: expected an integer, got 2.0"),
        ({"count": 0}, "f.toml: box.count: must be in [1, 9], got 0"),
        ({"shiny": 1}, "f.toml: box.shiny: expected true or false, got 1"),
        ({"colour": "green"}, "f.toml: box.colour: expected one of 'red', 'blue', got 'green'"),
        ({"corner_m": [0, 0]}, "f.toml: box.corner_m: expected a list of 3 numbers, got [0, 0]"),
        ({"corner_m": [0, math.inf, 0]}, "f.toml: box.corner_m: expected a list of 3 finite"),
        ({"ids": [1, 1]}, "f.toml: box.ids: must be distinct, got [1, 1]"),
        ({"ids": [1, 10]}, "f.toml: box.ids: each must be in [0, 9], got [1, 10]"),
        ({"rates_hz": {"c": 1}}, "f.toml: box.rates_hz.c: unknown key (known: a, b)"),
        ({"rates_hz": {"a": -1}}, "f.toml: box.rates_hz.a: must be >= 0, got -1"),
        ({"rates_hz": 3}, "f.toml: box.rates_hz: expected a table, got 3"),
        ({"min_m": 2.0}, "f.toml: box.max_m: must be >= min_m = 2"),
    ],
)
def test_errors_name_file_table_and_key(table: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        build(**table)
    assert str(info.value).startswith(message), str(info.value)


def test_overrides_complete_tables_and_own_error_class() -> None:
    base = build(size_m=2.0)
    b = from_table(Box, {"count": 4}, source="f.toml (command line)", table_name="box", base=base)
    assert (b.size_m, b.count) == (2.0, 4)

    class MyError(ValueError):
        pass

    with pytest.raises(MyError, match=r"^f.toml \(command line\): box.count: must be in"):
        from_table(
            Box, {"count": 0}, source="f.toml (command line)", table_name="box", error=MyError
        )
    with pytest.raises(ConfigError, match=r"^f.toml: box.size_m: missing \(required\)"):
        from_table(Box, {"name": "x"}, source="f.toml", table_name="box", complete=True)


def test_documents_of_tables() -> None:
    doc = {"box": {"count": 2}, "theirs": {"anything": 1}}
    tables = from_tables(doc, {"box": Box}, source="f.toml", foreign=("theirs",))
    assert tables == {"box": Box(count=2)}
    with pytest.raises(ConfigError, match=r"^f.toml: bax: unknown table \(known: box, theirs\)"):
        from_tables({"bax": {}}, {"box": Box}, source="f.toml", foreign=("theirs",))
    with pytest.raises(ConfigError, match=r"^f.toml: box: expected a table, got 3"):
        from_tables({"box": 3}, {"box": Box}, source="f.toml")


def test_check_fields_for_direct_construction() -> None:
    schema.check_fields(Box())
    with pytest.raises(FieldError, match=r"^count: must be in \[1, 9\], got 0") as info:
        schema.check_fields(Box(count=0))
    assert info.value.key == "count"


@given(st.floats(allow_nan=True, allow_infinity=True) | st.integers() | st.booleans())
def test_number_accepts_exactly_the_finite_numbers_in_range(v: Any) -> None:
    check = number(-1.0, 1.0, open_lo=True)
    ok = not isinstance(v, bool) and math.isfinite(v) and -1.0 < v <= 1.0
    if ok:
        assert check(v) == float(v) and isinstance(check(v), float)
    else:
        with pytest.raises(ValueError):
            check(v)


def test_schema_is_pure_and_light() -> None:
    # mpc imports it: no file or TOML reading, only the standard library's basics.
    tree = ast.parse((ROOT / "configs" / "schema.py").read_text(encoding="utf-8"))
    imported = {
        alias.name.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.Import | ast.ImportFrom)
        for alias in (
            node.names if isinstance(node, ast.Import) else [ast.alias(node.module or "")]
        )
    }
    assert imported <= {"__future__", "dataclasses", "math", "collections", "typing", "_typeshed"}
    assert "open(" not in (ROOT / "configs" / "schema.py").read_text(encoding="utf-8")
    assert sys.modules["configs.schema"] is schema
