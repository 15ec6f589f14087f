"""The vehicle's configuration file: ``[vehicle]`` and ``[controller]`` into :mod:`mpc` objects.

:mod:`mpc` declares what the tables hold (:class:`~mpc.models.flying_platform.FlyingPlatformParams`
and :class:`mpc.ControllerConfig`, with their checkers in field metadata, :mod:`configs.schema`)
and reads no file; this module reads the file and builds them:

- :func:`load_vehicle` — ``(FlyingPlatformParams, ControllerConfig)`` from a file;
- :func:`load_vehicle_params` — ``[vehicle]`` only (the simulator, the metrics' bounds);
- :func:`load_controller` — the :class:`mpc.Controller` of a file;
- :func:`parse_vehicle` and :func:`build_controller` — the same from tables already read (the
  daemon's, which holds the whole file).

``[vehicle]`` must list every parameter (a vehicle has no silent defaults); ``[controller]``
may be absent or partial (its defaults are Table I's). Other tables are not looked at here.
Errors are :class:`~configs.schema.ConfigError` (a :class:`ValueError`) reading
``file: table.key: what is wrong``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from configs import files, schema

if TYPE_CHECKING:
    from mpc import Controller, ControllerConfig
    from mpc.models.flying_platform import FlyingPlatformParams

__all__ = [
    "build_controller",
    "load_controller",
    "load_vehicle",
    "load_vehicle_params",
    "parse_vehicle",
    "parse_vehicle_params",
]

StrPath = str | os.PathLike[str]


def parse_vehicle_params(document: Mapping[str, Any], *, source: StrPath) -> FlyingPlatformParams:
    """``[vehicle]`` of a TOML document (every key required)."""
    from mpc.models.flying_platform import FlyingPlatformParams

    where = os.fspath(source)
    table = files.require_table(document, "vehicle", source=where)
    return schema.from_table(
        FlyingPlatformParams, table, source=where, table_name="vehicle", complete=True
    )


def parse_vehicle(
    document: Mapping[str, Any], *, source: StrPath
) -> tuple[FlyingPlatformParams, ControllerConfig]:
    """``[vehicle]`` and ``[controller]`` of a TOML document (``[controller]`` optional)."""
    from mpc import ControllerConfig

    where = os.fspath(source)
    params = parse_vehicle_params(document, source=where)
    table = document.get("controller", {})
    if not isinstance(table, Mapping):
        raise schema.ConfigError(f"{where}: controller: expected a table, got {table!r}")
    config = schema.from_table(ControllerConfig, table, source=where, table_name="controller")
    return params, config


def load_vehicle_params(path: StrPath | None = None) -> FlyingPlatformParams:
    """``[vehicle]`` of a file (default: the shipped ``flying_platform.toml``)."""
    file = files.vehicle_config_path() if path is None else path
    return parse_vehicle_params(files.read_toml(file), source=file)


def load_vehicle(path: StrPath | None = None) -> tuple[FlyingPlatformParams, ControllerConfig]:
    """``[vehicle]`` and ``[controller]`` of a file (default: the shipped one)."""
    file = files.vehicle_config_path() if path is None else path
    return parse_vehicle(files.read_toml(file), source=file)


def build_controller(params: FlyingPlatformParams, config: ControllerConfig) -> Controller:
    """The Flying Platform's :class:`mpc.Controller` (its ``model`` attribute is the model)."""
    from mpc import Controller
    from mpc.models.flying_platform import FlyingPlatform

    return Controller.for_model(FlyingPlatform(params), config)


def load_controller(path: StrPath | None = None) -> Controller:
    """The :class:`mpc.Controller` of a vehicle file (default: the shipped one)."""
    return build_controller(*load_vehicle(path))
