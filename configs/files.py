"""Reading TOML configuration files, and finding the ones this package ships.

The shipped files are package data of :mod:`configs`, found through :mod:`importlib.resources`
(so a wheel install has them, wherever it runs from): :func:`vehicle_config_path`
(``flying_platform.toml``), :func:`sitl_config_path` (``sitl.toml``) and the scenario files
under ``scenarios/`` (:func:`scenario_path`, :func:`scenario_names`).

:func:`read_toml` is the one place a configuration file is read: a missing or unreadable file,
one that is not UTF-8 and one that is not valid TOML each give one :class:`ConfigError`
naming the file. What the tables mean is checked by their owners with :mod:`configs.schema`.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from configs.schema import ConfigError

__all__ = [
    "ConfigError",
    "package_file",
    "parse_toml",
    "read_text",
    "read_toml",
    "require_table",
    "scenario_names",
    "scenario_path",
    "sitl_config_path",
    "vehicle_config_path",
]

VEHICLE_CONFIG_NAME = "flying_platform.toml"
SITL_CONFIG_NAME = "sitl.toml"
SCENARIOS_FOLDER = "scenarios"

_extracted = contextlib.ExitStack()  # files copied out of a zip import, removed at exit
atexit.register(_extracted.close)


def parse_toml(
    text: str, source: str | os.PathLike[str], *, error: type[ValueError] = ConfigError
) -> dict[str, Any]:
    """A TOML document from text; ``error("source: invalid TOML: ...")`` if it is not one."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{os.fspath(source)}: invalid TOML: {exc}") from None


def read_toml(
    path: str | os.PathLike[str], *, error: type[ValueError] = ConfigError
) -> dict[str, Any]:
    """Read a TOML file.

    Parameters
    ----------
    path
        The file.
    error
        The exception class to raise (a package's own :class:`ValueError`).

    Raises
    ------
    error
        ``file: cannot read: ...``, ``file: not UTF-8 text: ...`` or ``file: invalid TOML: ...``.
    """
    return parse_toml(read_text(path, error=error), path, error=error)


def read_text(path: str | os.PathLike[str], *, error: type[ValueError] = ConfigError) -> str:
    """A configuration file's text (UTF-8, as TOML requires); ``error`` naming the file."""
    name = os.fspath(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise error(f"{name}: cannot read: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{name}: not UTF-8 text (TOML files are UTF-8): {exc}") from None


def require_table(
    document: Mapping[str, Any],
    name: str,
    *,
    source: str | os.PathLike[str],
    error: type[ValueError] = ConfigError,
) -> Mapping[str, Any]:
    """``document[name]``, which must be a table: ``source: name: missing table`` otherwise."""
    table = document.get(name)
    if table is None:
        raise error(f"{os.fspath(source)}: {name}: missing table [{name}]")
    if not isinstance(table, Mapping):
        raise error(f"{os.fspath(source)}: {name}: expected a table, got {table!r}")
    return table


# ------------------------------------------------------------------------ shipped files
def package_file(name: str) -> Path:
    """The file ``name`` (e.g. ``"sitl.toml"``, ``"scenarios/corner.toml"``) of this package.

    A path on disk, found through :mod:`importlib.resources`: the package's own folder for an
    ordinary install or a checkout; a temporary copy (removed at exit) when the package is
    imported from a zip. The file may not exist: callers that need it read it and get the
    usual ``cannot read`` error.
    """
    import importlib.resources

    resource = importlib.resources.files("configs").joinpath(*name.split("/"))
    if isinstance(resource, Path):
        return resource
    return _extracted.enter_context(importlib.resources.as_file(resource))


def vehicle_config_path() -> Path:
    """The shipped vehicle, controller and daemon configuration, ``flying_platform.toml``."""
    return package_file(VEHICLE_CONFIG_NAME)


def sitl_config_path() -> Path:
    """The shipped SITL configuration, ``sitl.toml``."""
    return package_file(SITL_CONFIG_NAME)


def scenario_names() -> tuple[str, ...]:
    """The names (file stems) of the shipped scenario files, sorted."""
    import importlib.resources

    folder = importlib.resources.files("configs").joinpath(SCENARIOS_FOLDER)
    if not folder.is_dir():
        return ()
    return tuple(
        sorted(e.name.removesuffix(".toml") for e in folder.iterdir() if e.name.endswith(".toml"))
    )


def scenario_path(name: str) -> Path | None:
    """The shipped scenario file ``scenarios/<name>.toml``, or None if there is none."""
    if name not in scenario_names():
        return None
    return package_file(f"{SCENARIOS_FOLDER}/{name}.toml")
