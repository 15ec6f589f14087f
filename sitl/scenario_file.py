"""User scenario files: a :class:`~sitl.scenarios.Scenario` written as TOML (docs/flights.md).

``--scenario`` takes a name of :data:`~sitl.scenarios.SCENARIOS`, a path to such a file, or
the name of one shipped in ``configs/scenarios/`` (:func:`resolve_scenario`). The file is
validated strictly, with the daemon's checkers (:mod:`configs.schema`):
unknown keys and tables are refused with the list of known ones, numbers must be finite, and
every error reads ``file: table.key: what is wrong`` (``setpoint[2].position_ned_m``: the third
``[[setpoint]]``, counted from 0). The SITL sends the file's set-points as it sends a named
scenario's: as a ground station would (sitl/sim.py).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from configs import files
from configs.schema import number, string, vector
from sitl.config import SitlConfigError
from sitl.scenarios import (
    SCENARIOS,
    ForcePulse,
    LinkDropout,
    RateImpulse,
    Scenario,
    SetpointEvent,
)

logger = logging.getLogger(__name__)

__all__ = [
    "ScenarioError",
    "is_scenario_file",
    "load_scenario_file",
    "parse_scenario",
    "resolve_scenario",
    "scenario_choices",
]

Check = Callable[[Any], Any]


class ScenarioError(SitlConfigError):
    """An unknown scenario name, or a scenario file that is missing a value or has a wrong one."""


# The checkers of configs.schema, the mechanism of every table of the project; a scenario file
# is arrays of tables whose keys are not all the attributes' names, hence the table below.
_vector3 = vector(3)
_TIME = number(0.0)  # s, >= 0
_DURATION = number(0.0, open_lo=True)  # s, > 0
_YAW = number(-math.pi, math.pi)  # rad

# Each table: the dataclass it builds and, per TOML key, (attribute, check, required).
_Fields = Mapping[str, tuple[str, Check, bool]]
_TABLES: dict[str, tuple[type[Any], _Fields]] = {
    "setpoint": (
        SetpointEvent,
        {
            "t_s": ("time_s", _TIME, True),
            "position_ned_m": ("position_ned_m", _vector3, True),
            "yaw_rad": ("yaw_rad", _YAW, False),
        },
    ),
    "force_pulse": (
        ForcePulse,
        {
            "start_s": ("start_s", _TIME, True),
            "duration_s": ("duration_s", _DURATION, True),
            "force_ned_n": ("force_ned_n", _vector3, True),
        },
    ),
    "rate_impulse": (
        RateImpulse,
        {
            "time_s": ("time_s", _TIME, True),
            "delta_rates_frd_rad_s": ("delta_rates_frd_rad_s", _vector3, True),
        },
    ),
    "dropout": (
        LinkDropout,
        {"start_s": ("start_s", _TIME, True), "duration_s": ("duration_s", _DURATION, True)},
    ),
}
_KEYS: _Fields = {
    "name": ("name", string, False),
    "description": ("description", string, False),
    "duration_s": ("duration_s", _DURATION, True),
    "wind_ned_m_s": ("wind_ned_m_s", _vector3, False),
}


def _values(where: str, label: str, raw: Mapping[str, Any], fields: _Fields) -> dict[str, Any]:
    """Check ``raw`` against ``fields``: the constructor's keyword arguments."""
    prefix = f"{label}." if label else ""
    out: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in fields:
            raise ScenarioError(
                f"{where}: {prefix}{key}: unknown key (known: {', '.join(sorted(fields))})"
            )
        attribute, check, _ = fields[key]
        try:
            out[attribute] = check(value)
        except ValueError as exc:
            raise ScenarioError(f"{where}: {prefix}{key}: {exc}") from None
    for key, (_, _, required) in fields.items():
        if required and key not in raw:
            raise ScenarioError(f"{where}: {prefix}{key}: missing (required)")
    return out


def _events(where: str, name: str, raw: Any) -> tuple[Any, ...]:
    cls, fields = _TABLES[name]
    if not isinstance(raw, list) or not all(isinstance(t, dict) for t in raw):
        raise ScenarioError(f"{where}: {name}: expected an array of tables [[{name}]], got {raw!r}")
    return tuple(cls(**_values(where, f"{name}[{i}]", t, fields)) for i, t in enumerate(raw))


def _check_setpoints(where: str, setpoints: tuple[SetpointEvent, ...]) -> None:
    if not setpoints:
        raise ScenarioError(f"{where}: setpoint: missing (at least one [[setpoint]] at t_s = 0)")
    if setpoints[0].time_s != 0.0:
        raise ScenarioError(
            f"{where}: setpoint[0].t_s: the first set-point is the start set-point, at t_s = 0,"
            f" got {setpoints[0].time_s!r}"
        )
    for i in range(1, len(setpoints)):
        before, t = setpoints[i - 1].time_s, setpoints[i].time_s
        if not t > before:
            raise ScenarioError(
                f"{where}: setpoint[{i}].t_s: must be > setpoint[{i - 1}].t_s = {before!r}"
                f" (sorted by time), got {t!r}"
            )


def parse_scenario(text: str, path: Path | str = "<string>") -> Scenario:
    """Validate a scenario file's TOML text.

    Parameters
    ----------
    text : str
        TOML document (format in docs/flights.md, "Scenario files").
    path : Path or str
        Its file name: for messages, and its stem is the default ``name``.

    Raises
    ------
    ScenarioError
        ``file: table.key: what is wrong``.
    """
    where = str(path)
    doc = files.parse_toml(text, where, error=ScenarioError)
    keys = {k: v for k, v in doc.items() if k in _KEYS}
    for name, value in doc.items():
        if name in _KEYS or name in _TABLES:
            continue
        is_table = isinstance(value, dict) or (
            isinstance(value, list) and value and all(isinstance(t, dict) for t in value)
        )
        kind, known = ("table", _TABLES) if is_table else ("key", _KEYS)
        raise ScenarioError(f"{where}: {name}: unknown {kind} (known: {', '.join(sorted(known))})")
    values = _values(where, "", keys, _KEYS)
    events = {name: _events(where, name, doc.get(name, [])) for name in _TABLES}
    _check_setpoints(where, events["setpoint"])
    values.setdefault("name", Path(path).stem)
    values.setdefault("description", "")
    return Scenario(
        setpoints=events["setpoint"],
        force_pulses=events["force_pulse"],
        rate_impulses=events["rate_impulse"],
        dropouts=events["dropout"],
        **values,
    )


def load_scenario_file(path: Path | str) -> Scenario:
    """Read and validate a scenario file (see :func:`parse_scenario`)."""
    return parse_scenario(files.read_text(path, error=ScenarioError), Path(path))


def is_scenario_file(spec: str) -> bool:
    """True if ``--scenario spec`` names a file: it ends in ``.toml`` or is an existing file."""
    return spec.endswith(".toml") or Path(spec).is_file()


def scenario_choices() -> tuple[str, ...]:
    """What ``--scenario`` takes by name: the named scenarios, then the shipped scenario files
    (``configs/scenarios/*.toml``) whose names are not taken."""
    shipped = tuple(n for n in files.scenario_names() if n not in SCENARIOS)
    return (*SCENARIOS, *shipped)


def resolve_scenario(spec: str) -> Scenario:
    """The scenario ``--scenario spec`` means.

    In this order: a named scenario of :data:`~sitl.scenarios.SCENARIOS`; a scenario file
    (:func:`is_scenario_file`: ends in ``.toml`` or exists); a scenario file shipped in
    ``configs/scenarios/`` by its name (``corner`` is ``configs/scenarios/corner.toml``, found
    through the installed package, from any folder).

    Raises
    ------
    ScenarioError
        An unknown name (with the known ones), or an unreadable or invalid file.
    """
    if spec in SCENARIOS:
        return SCENARIOS[spec]
    if is_scenario_file(spec):
        return load_scenario_file(spec)
    shipped = files.scenario_path(spec)
    if shipped is not None:
        return load_scenario_file(shipped)
    raise ScenarioError(
        f"unknown scenario {spec!r}: give one of {', '.join(scenario_choices())}"
        " or a path to a scenario file (FILE.toml, docs/flights.md)"
    )
