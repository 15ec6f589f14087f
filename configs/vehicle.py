"""The vehicle's configuration file: ``[vehicle]`` and ``[controller]`` into :mod:`mpc` objects.

:mod:`mpc` declares what the tables hold (:class:`~mpc.models.flying_platform.FlyingPlatformParams`,
:class:`~mpc.models.multirotor.MultirotorParams` and :class:`mpc.ControllerConfig`, with their
checkers in field metadata, :mod:`configs.schema`) and reads no file; this module reads the file
and builds them. ``[vehicle] kind`` says which vehicle the file describes (:data:`VEHICLE_KINDS`):

- ``"flying_platform"`` (the default when ``kind`` is absent, so older files keep working): the
  paper's vehicle, :class:`~mpc.models.flying_platform.FlyingPlatform`;
- ``"multirotor"``: any multirotor from its geometry, :class:`~mpc.models.multirotor.Multirotor`,
  with one ``[[vehicle.rotors]]`` table per rotor and an optional ``[vehicle.cost]``.

Functions:

- :func:`vehicle_kind` — the ``kind`` of a document;
- :func:`load_vehicle` — ``(params, ControllerConfig)`` from a file;
- :func:`load_vehicle_params` — ``[vehicle]`` only (the simulator, the metrics' bounds);
- :func:`build_model` — the model of a params object;
- :func:`load_controller` — the :class:`mpc.Controller` of a file;
- :func:`parse_vehicle` and :func:`build_controller` — the same from tables already read (the
  daemon's, which holds the whole file).

``[vehicle]`` must list every parameter (a vehicle has no silent defaults) except the few a
multirotor documents as optional (:data:`MULTIROTOR_OPTIONAL_KEYS`,
:data:`ROTOR_OPTIONAL_KEYS`; ``[vehicle.cost]`` and each of its keys); ``[controller]`` may be
absent or partial (its defaults are Table I's). Other tables are not looked at here. Errors are
:class:`~configs.schema.ConfigError` (a :class:`ValueError`) reading ``file: table.key: what is
wrong``, e.g. ``x500.toml: vehicle.rotors[2].position_frd_m: expected a list of 3 numbers``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, TypeAlias

from configs import files, schema

if TYPE_CHECKING:
    from mpc import Controller, ControllerConfig
    from mpc.models.flying_platform import FlyingPlatform, FlyingPlatformParams
    from mpc.models.multirotor import Multirotor, MultirotorParams

    VehicleParams: TypeAlias = FlyingPlatformParams | MultirotorParams
    VehicleModel: TypeAlias = FlyingPlatform | Multirotor

__all__ = [
    "MULTIROTOR_OPTIONAL_KEYS",
    "ROTOR_OPTIONAL_KEYS",
    "VEHICLE_KINDS",
    "build_controller",
    "build_model",
    "load_controller",
    "load_model",
    "load_vehicle",
    "load_vehicle_params",
    "parse_vehicle",
    "parse_vehicle_params",
    "vehicle_kind",
]

StrPath = str | os.PathLike[str]

VEHICLE_KINDS = ("flying_platform", "multirotor")
"""The values of ``[vehicle] kind``; absent means the first."""

MULTIROTOR_OPTIONAL_KEYS = ("inertia_products_kg_m2", "cost")
"""``[vehicle]`` keys of a multirotor that may be left out (zero products of inertia, the
default Bryson scales)."""

ROTOR_OPTIONAL_KEYS = ("min_thrust_n", "axis_frd", "name")
"""``[[vehicle.rotors]]`` keys that may be left out (0 N, thrust up, no label)."""


def vehicle_kind(document: Mapping[str, Any], *, source: StrPath = "<config>") -> str:
    """``[vehicle] kind`` of a TOML document: one of :data:`VEHICLE_KINDS`.

    Raises
    ------
    configs.schema.ConfigError
        ``source: vehicle: missing table``, or ``source: vehicle.kind: ...`` listing the kinds.
    """
    where = os.fspath(source)
    table = files.require_table(document, "vehicle", source=where)
    kind = table.get("kind", VEHICLE_KINDS[0])
    if kind not in VEHICLE_KINDS:
        raise schema.ConfigError(
            f"{where}: vehicle.kind: unknown vehicle kind {kind!r} "
            f"(known: {', '.join(VEHICLE_KINDS)})"
        )
    return str(kind)


def _check_keys(
    table: Mapping[str, Any], cls: type[Any], optional: tuple[str, ...], where: str, name: str
) -> None:
    """No unknown key (the known ones listed), and every key of ``cls`` not in ``optional``.

    Checked before the values so that a key left out is not reported as something else (the
    dataclass defaults are the x500's, not silent defaults of the file).
    """
    known = {f.name for f in dataclasses.fields(cls)}
    for key in table:
        if key not in known:
            raise schema.ConfigError(
                f"{where}: {name}.{key}: unknown key (known: {', '.join(sorted(known))})"
            )
    for f in dataclasses.fields(cls):
        if f.name not in optional and f.name not in table:
            raise schema.ConfigError(f"{where}: {name}.{f.name}: missing (required)")


def _parse_multirotor(table: Mapping[str, Any], where: str) -> MultirotorParams:
    """``[vehicle]`` of a multirotor: its keys, ``[[vehicle.rotors]]`` and ``[vehicle.cost]``."""
    from mpc.models.multirotor import CostScales, MultirotorParams, RotorParams

    values = {k: v for k, v in table.items() if k != "kind"}
    _check_keys(values, MultirotorParams, MULTIROTOR_OPTIONAL_KEYS, where, "vehicle")
    raw_rotors = table["rotors"]
    if (
        not isinstance(raw_rotors, list | tuple)
        or not raw_rotors
        or not all(isinstance(r, Mapping) for r in raw_rotors)
    ):
        raise schema.ConfigError(
            f"{where}: vehicle.rotors: expected [[vehicle.rotors]] tables, got {raw_rotors!r}"
        )
    rotors = []
    for i, raw in enumerate(raw_rotors):
        name = f"vehicle.rotors[{i}]"
        _check_keys(raw, RotorParams, ROTOR_OPTIONAL_KEYS, where, name)
        rotors.append(schema.from_table(RotorParams, raw, source=where, table_name=name))
    cost = CostScales()
    if "cost" in table:
        raw_cost = table["cost"]
        if not isinstance(raw_cost, Mapping):
            raise schema.ConfigError(f"{where}: vehicle.cost: expected a table, got {raw_cost!r}")
        cost = schema.from_table(CostScales, raw_cost, source=where, table_name="vehicle.cost")
    values.update(rotors=tuple(rotors), cost=cost)
    return schema.from_table(MultirotorParams, values, source=where, table_name="vehicle")


def parse_vehicle_params(document: Mapping[str, Any], *, source: StrPath) -> VehicleParams:
    """``[vehicle]`` of a TOML document, as its ``kind`` says (:func:`vehicle_kind`)."""
    from mpc.models.flying_platform import FlyingPlatformParams

    where = os.fspath(source)
    kind = vehicle_kind(document, source=where)
    table = files.require_table(document, "vehicle", source=where)
    if kind == "multirotor":
        return _parse_multirotor(table, where)
    table = {k: v for k, v in table.items() if k != "kind"}
    return schema.from_table(
        FlyingPlatformParams, table, source=where, table_name="vehicle", complete=True
    )


def parse_vehicle(
    document: Mapping[str, Any], *, source: StrPath
) -> tuple[VehicleParams, ControllerConfig]:
    """``[vehicle]`` and ``[controller]`` of a TOML document (``[controller]`` optional)."""
    from mpc import ControllerConfig

    where = os.fspath(source)
    params = parse_vehicle_params(document, source=where)
    table = document.get("controller", {})
    if not isinstance(table, Mapping):
        raise schema.ConfigError(f"{where}: controller: expected a table, got {table!r}")
    config = schema.from_table(ControllerConfig, table, source=where, table_name="controller")
    return params, config


def load_vehicle_params(path: StrPath | None = None) -> VehicleParams:
    """``[vehicle]`` of a file (default: the shipped ``flying_platform.toml``)."""
    file = files.vehicle_config_path() if path is None else path
    return parse_vehicle_params(files.read_toml(file), source=file)


def load_vehicle(
    path: StrPath | None = None,
) -> tuple[VehicleParams, ControllerConfig]:
    """``[vehicle]`` and ``[controller]`` of a file (default: the shipped one)."""
    file = files.vehicle_config_path() if path is None else path
    return parse_vehicle(files.read_toml(file), source=file)


def build_model(params: VehicleParams) -> VehicleModel:
    """The vehicle model of a params object: :class:`FlyingPlatform` or :class:`Multirotor`."""
    from mpc.models.flying_platform import FlyingPlatform, FlyingPlatformParams
    from mpc.models.multirotor import Multirotor, MultirotorParams

    if isinstance(params, FlyingPlatformParams):
        return FlyingPlatform(params)
    if isinstance(params, MultirotorParams):
        return Multirotor(params)
    raise TypeError(f"build_model: not a vehicle's parameters: {params!r}")


def load_model(path: StrPath | None = None) -> VehicleModel:
    """The vehicle model of a file (default: the shipped one)."""
    return build_model(load_vehicle_params(path))


def build_controller(params: VehicleParams, config: ControllerConfig) -> Controller:
    """The vehicle's :class:`mpc.Controller` (its ``model`` attribute is the model)."""
    from mpc import Controller

    return Controller.for_model(build_model(params), config)


def load_controller(path: StrPath | None = None) -> Controller:
    """The :class:`mpc.Controller` of a vehicle file (default: the shipped one)."""
    return build_controller(*load_vehicle(path))
