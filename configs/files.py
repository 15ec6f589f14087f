"""Reading TOML configuration files, and finding the ones this package ships.

The shipped files are package data of :mod:`configs`, found through :mod:`importlib.resources`
(so a wheel install has them, wherever it runs from): :func:`vehicle_config_path`
(``flying_platform.toml``), :func:`sitl_config_path` (``sitl.toml``) and the scenario files
under ``scenarios/`` (:func:`scenario_path`, :func:`scenario_names`).

:func:`read_toml` is the one place a configuration file is read: a missing or unreadable file,
a folder, one that is not UTF-8 and one that is not valid TOML each give one
:class:`ConfigError` naming the file. What the tables mean is checked by their owners with
:mod:`configs.schema`.

:func:`writable_dir` and :func:`writable_file` check the folders and files that a
configuration or a command line names for a program to write (log folders, reports) before it
starts: each creates what is missing and really creates a file there, so that a problem is one
message naming the path (``logs: cannot create: Permission denied``), not a traceback later.
:func:`os_error_text` words an :class:`OSError` that still happens later the same way.
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import os
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from configs.schema import ConfigError

__all__ = [
    "ConfigError",
    "os_error_text",
    "package_file",
    "parse_toml",
    "read_text",
    "read_toml",
    "require_table",
    "scenario_names",
    "scenario_path",
    "sitl_config_path",
    "vehicle_config_path",
    "writable_dir",
    "writable_file",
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
        ``file: cannot read: REASON`` (missing, a folder, permission denied: the system's
        words), ``file: not UTF-8 text (byte 0xe9 at offset 12)`` or
        ``file: invalid TOML: ...``.
    """
    return parse_toml(read_text(path, error=error), path, error=error)


def read_text(path: str | os.PathLike[str], *, error: type[ValueError] = ConfigError) -> str:
    """A configuration file's text (UTF-8, as TOML requires); ``error`` naming the file.

    The messages are those of :func:`read_toml`; a non-UTF-8 file's names the first byte
    that is not UTF-8 and its offset in the file (a hex editor's, from 0).
    """
    name = os.fspath(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise error(f"{name}: cannot read: {_reason(exc)}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        byte = data[exc.start]
        raise error(f"{name}: not UTF-8 text (byte 0x{byte:02x} at offset {exc.start})") from None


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


# ------------------------------------------------------------------------ written paths
def _reason(exc: OSError) -> str:
    """The system's words for ``exc`` (``Permission denied``), without errno or path."""
    return exc.strerror or str(exc)


def os_error_text(exc: OSError) -> str:
    """``PATH: REASON`` for an :class:`OSError` (``PATH -> PATH2: REASON`` for a link or a
    rename); the error's own text if it names no file."""
    if exc.filename is None:
        return str(exc)
    name = os.fsdecode(exc.filename)
    if exc.filename2 is not None:
        name = f"{name} -> {os.fsdecode(exc.filename2)}"
    return f"{name}: {_reason(exc)}"


def writable_dir(path: str | os.PathLike[str], *, error: type[ValueError] = ConfigError) -> Path:
    """Create the folder ``path`` (and its parents) if needed and check that files can be
    created in it.

    A real probe, not :func:`os.access` (which answers for the real user id and knows nothing
    of read-only mounts or full quotas): a temporary file is created in the folder with
    ``O_CREAT | O_EXCL`` and removed.

    Returns
    -------
    Path
        The folder, absolute (resolved against the current folder).

    Raises
    ------
    error
        ``path: cannot create: REASON`` (a missing folder that cannot be made, e.g. a parent
        that is a file) or ``path: cannot write: REASON`` (not a folder, or no file can be
        created in it), naming ``path`` as given.
    """
    problem = _folder_problem(Path(path))
    if problem is not None:
        raise error(f"{os.fspath(path)}: {problem[0]}: {problem[1]}")
    return Path(path).absolute()


def _folder_problem(folder: Path) -> tuple[str, str] | None:
    """Create ``folder`` if needed and probe it; ``(what failed, the system's reason)`` or None."""
    if folder.exists() and not folder.is_dir():
        return "cannot write", os.strerror(errno.ENOTDIR)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return "cannot create", _reason(exc)
    try:
        fd, probe = tempfile.mkstemp(prefix=".ihmpc-probe-", dir=folder)  # O_CREAT | O_EXCL
    except OSError as exc:
        return "cannot write", _reason(exc)
    os.close(fd)
    os.unlink(probe)
    return None


def writable_file(path: str | os.PathLike[str], *, error: type[ValueError] = ConfigError) -> Path:
    """Check that the file ``path`` can be written: its folder is created if needed and probed
    (:func:`writable_dir`); an existing file is opened for appending (and left unchanged).

    Returns
    -------
    Path
        The file, absolute.

    Raises
    ------
    error
        ``path: cannot write: REASON`` (a folder, a folder that cannot be made or written, a
        read-only file).
    """
    name = os.fspath(path)
    file = Path(path)
    if file.is_dir():
        raise error(f"{name}: cannot write: {os.strerror(errno.EISDIR)}")
    problem = _folder_problem(file.parent)
    if problem is not None:
        raise error(f"{name}: cannot write: {problem[1]}")
    if file.exists():
        try:
            with file.open("ab"):
                pass
        except OSError as exc:
            raise error(f"{name}: cannot write: {_reason(exc)}") from None
    return file.absolute()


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
