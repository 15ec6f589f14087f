"""``ihmpc fly``: a loopback flight — ``ihmpc-sitl`` and ``ihmpcd`` as two processes on one pty.

Nothing is special-cased for the flight: the SITL is started with its own command line
(``python -m sitl --link PATH ...``), the daemon with its own (``python -m daemon --config FILE
--device PATH ...``) and a configuration derived from the vehicle's: the same file with
``[offboard] enable = true``, written to ``<log dir>/ihmpcd.toml`` so the flight can be
reproduced by hand. Sequence:

1. the SITL creates the pty and its symlink (in a private temporary folder), starts armed in a
   PX4 hold mode;
2. the daemon connects, streams setpoints for ``[offboard] stream_before_s`` and asks for
   OFFBOARD; scenario time starts when the SITL engages it. With ``output = "can"`` the SITL
   also emulates the DroneCAN bus on a second pty (``--can-link``), the daemon drives it
   (``--output can --can-interface slcan --can-channel``) and scenario time starts at the
   first RawCommand (CAN engagement; the PX4 stays in its hold mode, off the actuator path);
3. the SITL exits by itself after ``--duration`` s of scenario time (exit 3 if OFFBOARD never
   engaged within ``--engage-timeout`` s of sim time);
4. the daemon gets SIGTERM and exits 0 after flushing its logs.

Both children run in their own sessions, so a Ctrl-C reaches only ``ihmpc``, which then stops
them in order (SIGTERM, then SIGKILL after a grace period). Nothing outlives the flight.
They run in the private temporary folder, with the folder this package was imported from
(:data:`ROOT`: a checkout, or site-packages of an installed wheel) first on ``PYTHONPATH``, and
take every file as an absolute path (resolved here, against the caller's folder): ``ihmpc fly``
works from any folder, and neither child writes anywhere but the log folder.

Before anything starts, :func:`check_spec` checks what can be checked (the scenario, the
configuration file and its tables, as both programs will) and :func:`fly` creates and probes the
log folder, so that a bad file or folder is one :class:`FlightError` line, not a child's exit
status and log tail.

Length: the two processes' lifecycle (start, engage, progress, stop, exit statuses) is one
sequence; split, its error paths would be harder to follow.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any

from configs.files import ConfigError, read_toml, vehicle_config_path, writable_dir

logger = logging.getLogger(__name__)

__all__ = [
    "FlightError",
    "FlightResult",
    "FlightSpec",
    "Progress",
    "applied_perturbation",
    "check_spec",
    "derive_daemon_config",
    "fly",
    "write_toml",
]

ROOT = Path(__file__).resolve().parents[1]
"""The folder that holds the ``ihmpc`` package (a checkout, or site-packages): the children
import from it first, as this process does, wherever ``ihmpc fly`` runs."""
DAEMON_CONFIG_NAME = "ihmpcd.toml"
OUTPUTS = ("mavlink", "can")
LINK_TIMEOUT_S = 20.0  # wall time for the SITL to create its pty, s
ENGAGE_HOLD_MARGIN_S = 0.2
"""Lockstep: the SITL holds sim time for the OFFBOARD request this long after the daemon's
``[offboard] stream_before_s`` (its stream starts within a tick or two of t = 0), s."""
STOP_GRACE_S = 15.0  # wall time between SIGTERM and SIGKILL, s


class FlightError(RuntimeError):
    """The flight could not be flown (a process failed, OFFBOARD never engaged, a timeout)."""


@dataclass(frozen=True)
class FlightSpec:
    """What to fly.

    Attributes
    ----------
    scenario : str
        A name of ``sitl.scenarios.SCENARIOS``, or a path to a scenario file (anything ending
        in ``.toml``, or an existing file; ``sitl.scenario_file``). A relative path is resolved
        against the current directory before it is handed to the SITL.
    lockstep : bool
        Lockstep clock (the SITL waits for each setpoint; as fast as the daemon goes) instead
        of real time.
    duration_s : float or None
        Scenario time to fly, s, counted from OFFBOARD engagement (None: the scenario's own).
    seed : int
        SITL noise seed.
    config : Path
        Vehicle and daemon TOML (``[vehicle]``, ``[controller]``, the daemon's tables);
        default the shipped ``flying_platform.toml`` (:func:`configs.files.vehicle_config_path`).
        A relative path is resolved against the current directory.
    engage_timeout_s : float
        Sim time by which OFFBOARD must have engaged, s.
    sitl_args : tuple of str
        Extra ``ihmpc-sitl`` arguments (e.g. ``("--latency-ms", "2")``).
    tick_on_state : bool or None
        Run the daemon's tick on each new state message (its ``--lockstep`` flag) rather than
        on its 10 ms clock; None: the same as ``lockstep``. True with ``lockstep = False`` is
        the SITL in real time and the daemon ticking on the state stream.
    output : str
        The daemon's actuator output: ``"mavlink"`` (SET_ACTUATOR_CONTROL_TARGET to the
        emulated PX4) or ``"can"`` (DroneCAN: the SITL's ``--can-link`` slcan pty, the daemon's
        ``--output can --can-interface slcan --can-channel``; docs/can.md).
    signing : bool
        MAVLink 2 signing on the link: a fresh key (``mavlink.key`` in the log folder, mode
        0600) for the SITL's ``--signing-key`` and the daemon's ``[mavlink] signing_key_file``.
    ulog : Path or None
        Replay this PX4 flight log instead of simulating (the SITL's ``--ulog``, open loop;
        docs/ulog.md): ``scenario`` is not used, ``duration_s`` cuts the log (None: all of it),
        the daemon runs without the OFFBOARD handshake (the log's modes are the flight's).
    ulog_origin : str
        The SITL's ``--ulog-origin``: ``"first"`` or ``"log"``.
    perturbation : Path or None
        A perturbation file for the SITL's plant (its ``--perturbation``; sitl/perturbation.py,
        docs/sitl.md): the controller's model and the daemon are not touched. The SITL writes
        the perturbation it applied to ``perturbation.toml`` in the log folder
        (:func:`applied_perturbation`).
    """

    scenario: str
    lockstep: bool = True
    duration_s: float | None = None
    seed: int = 0
    config: Path = field(default_factory=vehicle_config_path)
    engage_timeout_s: float = 10.0
    sitl_args: tuple[str, ...] = ()
    tick_on_state: bool | None = None
    output: str = "mavlink"
    signing: bool = False
    ulog: Path | None = None
    ulog_origin: str = "first"
    perturbation: Path | None = None


@dataclass(frozen=True)
class FlightResult:
    """How the flight went (the figures are computed from the logs by :mod:`ihmpc.metrics`).

    Attributes
    ----------
    log_dir : Path
        Where the logs are.
    sitl_returncode, daemon_returncode : int
        Exit statuses (negative: killed by that signal).
    wall_s : float
        Wall time from start to both processes stopped, s.
    """

    log_dir: Path
    sitl_returncode: int
    daemon_returncode: int
    wall_s: float


@dataclass(frozen=True)
class Progress:
    """One progress sample from the tail of ``truth.csv``.

    Attributes
    ----------
    mode : str
        PX4 mode.
    sim_t_s : float
        Sim time, s.
    scenario_t_s : float
        Scenario time, s (NaN before OFFBOARD).
    duration_s : float
        Scenario time to fly, s.
    position_error_m : float
        Distance from the true position to the set-point, m.
    """

    mode: str
    sim_t_s: float
    scenario_t_s: float
    duration_s: float
    position_error_m: float


# ------------------------------------------------------------------------------- config
def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):  # an inline table: a multirotor's [[vehicle.rotors]] entries
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _toml_key(key: str) -> str:
    bare = key.replace("_", "").replace("-", "").isalnum() and key.isascii()
    return key if bare else json.dumps(key)


def write_toml(document: dict[str, Any], path: Path) -> Path:
    """Write a document of tables (nested tables allowed) of scalars and arrays (of tables
    too, written inline) as TOML."""
    lines: list[str] = []

    def table(prefix: str, body: dict[str, Any]) -> None:
        scalars = {k: v for k, v in body.items() if not isinstance(v, dict)}
        if prefix:
            lines.append(f"[{prefix}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
        lines.append("")
        for k, v in body.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", document)
    path.write_text("\n".join(lines).lstrip("\n"))
    return path


def derive_daemon_config(
    config: Path, out: Path, *, signing_key: Path | None = None, offboard: bool = True
) -> Path:
    """The vehicle config with ``[offboard] enable = true`` (``offboard``), written to ``out``.

    The daemon then streams setpoints and asks the (emulated) PX4 for OFFBOARD; it does not
    arm (the SITL starts armed). A replayed log is open loop: ``offboard = False`` leaves the
    handshake off (the file's own ``[offboard]`` is overridden either way). With
    ``signing_key``, ``[mavlink] signing_key_file`` is that file. Everything else is the file
    as given.
    """
    document = read_toml(config)
    document.setdefault("offboard", {})["enable"] = offboard
    if signing_key is not None:
        document.setdefault("mavlink", {})["signing_key_file"] = str(signing_key)
    return write_toml(document, out)


def write_signing_key(path: Path) -> Path:
    """A fresh random 32-byte key as 64 hex digits, in a file only its owner can read."""
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(os.urandom(32).hex() + "\n")
    return path


# ------------------------------------------------------------------------------- processes
def _stop(proc: subprocess.Popen[bytes], name: str, grace_s: float = STOP_GRACE_S) -> int:
    """SIGTERM, wait ``grace_s``, then SIGKILL; the exit status."""
    if proc.poll() is None:
        logger.debug("stopping %s (pid %d)", name, proc.pid)
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            logger.warning("%s did not stop within %.0f s: SIGKILL", name, grace_s)
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            proc.wait()
    return int(proc.returncode)


class _InterruptedError(Exception):
    pass


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """Turn SIGTERM into an exception while flying, so the children are always stopped."""
    if not _in_main_thread():
        yield
        return

    def handler(signum: int, _frame: FrameType | None) -> None:
        raise _InterruptedError(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _tail(path: Path, nbytes: int = 3000) -> str:
    try:
        with path.open("rb") as fh:
            fh.seek(max(0, path.stat().st_size - nbytes))
            return fh.read().decode("utf-8", "replace")
    except OSError:
        return ""


def read_progress(truth_csv: Path, duration_s: float) -> Progress | None:
    """The last complete row of a growing ``truth.csv`` (None if none yet)."""
    from sitl.truthlog import TRUTH_COLUMNS

    try:
        with truth_csv.open("rb") as fh:
            size = truth_csv.stat().st_size
            fh.seek(max(0, size - 8192))
            lines = fh.read().decode("utf-8", "replace").split("\n")
    except OSError:
        return None
    for line in reversed(lines[:-1]):  # the last piece may be a row being written
        fields = line.split(",")
        if len(fields) != len(TRUTH_COLUMNS) or fields[0] == "t_s":
            continue
        row = dict(zip(TRUTH_COLUMNS, fields, strict=True))
        try:
            err = math.dist(
                [float(row[k]) for k in ("x_ned_m", "y_ned_m", "z_ned_m")],
                [float(row[k]) for k in ("sp_x_ned_m", "sp_y_ned_m", "sp_z_ned_m")],
            )
            return Progress(
                row["mode"], float(row["t_s"]), float(row["scenario_t_s"]), duration_s, err
            )
        except ValueError:
            return None
    return None


def _tick_on_state(spec: FlightSpec) -> bool:
    return spec.lockstep if spec.tick_on_state is None else spec.tick_on_state


def _sitl_scenario(scenario: str) -> str:
    """``--scenario`` for the SITL, which runs in another folder: a file as an absolute path,
    a name (of a named scenario or a shipped scenario file) as it is."""
    from sitl.scenario_file import is_scenario_file
    from sitl.scenarios import SCENARIOS

    if scenario in SCENARIOS or not is_scenario_file(scenario):
        return scenario
    return str(Path(scenario).resolve())


def _child_env() -> dict[str, str]:
    """The children's environment: unbuffered, importing from :data:`ROOT` first."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path}


def _ulog_duration(spec: FlightSpec) -> float:
    """A replay's length, s: the log's states (read now: a bad log is one line), or less."""
    from sitl.ulog_flight import UlogError
    from sitl.ulog_player import load_for_replay

    assert spec.ulog is not None
    if spec.output != "mavlink":
        raise FlightError(f"{spec.ulog}: a replayed log has no CAN bus (output mavlink only)")
    if spec.ulog_origin not in ("first", "log"):
        raise FlightError(f"ulog origin {spec.ulog_origin!r}: not first or log")
    try:
        flight = load_for_replay(spec.ulog)
    except (UlogError, OSError) as exc:
        raise FlightError(str(exc)) from None
    full = flight.duration_s()
    return full if spec.duration_s is None else min(full, spec.duration_s)


def check_spec(spec: FlightSpec) -> float:
    """Check a flight before flying it; the scenario time to fly, s.

    The scenario (a name, or a file read and validated), the output, the duration, and the
    configuration file: read, its daemon tables validated as ``ihmpcd`` will
    (:func:`daemon.config.load_config`) and its ``[vehicle]`` and ``[controller]`` as
    ``ihmpcd`` and ``ihmpc-sitl`` will (:func:`configs.vehicle.parse_vehicle`).

    Raises
    ------
    FlightError
        One line naming the file and the key (``my.toml: recording.flush_period_s: ...``).
    """
    from configs.vehicle import parse_vehicle
    from daemon.config import load_config
    from sitl.scenario_file import ScenarioError, resolve_scenario

    if spec.output not in OUTPUTS:
        raise FlightError(f"output {spec.output!r}: not one of {', '.join(OUTPUTS)}")
    if spec.ulog is not None and spec.perturbation is not None:
        raise FlightError(f"{spec.perturbation}: a replayed log has no plant to perturb")
    if spec.ulog is not None:
        duration = _ulog_duration(spec)
    else:
        try:
            scenario = resolve_scenario(spec.scenario)
        except ScenarioError as exc:
            raise FlightError(str(exc)) from None
        duration = spec.duration_s if spec.duration_s is not None else scenario.duration_s
    if not duration > 0:
        raise FlightError(f"duration {duration!r} s: must be > 0")
    try:
        cfg = load_config(spec.config)
        params, _ = parse_vehicle(
            {"vehicle": cfg.vehicle, "controller": cfg.controller}, source=cfg.path
        )
        if spec.output == "can":  # [can] against the vehicle's motors and servos, named by file
            from configs.vehicle import build_model
            from daemon.actuators import ActuatorMap
            from daemon.can.backend import check_can_layout

            layout = ActuatorMap.for_model(build_model(params)).layout
            check_can_layout(cfg.can, layout, source=str(cfg.path))
        if spec.perturbation is not None:
            _check_perturbation(spec.perturbation, params)
    except ValueError as exc:  # daemon.errors.ConfigError, configs.schema.ConfigError
        raise FlightError(str(exc)) from None
    return duration


def _check_perturbation(path: Path, params: Any) -> None:
    """The perturbation file read and checked against the vehicle and the shipped sensors, as
    the SITL will (``file: perturbation.key: what``)."""
    from configs.schema import FieldError
    from configs.vehicle import build_model
    from sitl.config import ActuatorConfig, SensorConfig
    from sitl.perturbation import TABLE, PerturbationError, load_perturbation
    from sitl.vehicle import sim_vehicle

    perturbation = load_perturbation(path)
    try:
        perturbation.for_vehicle(sim_vehicle(build_model(params), ActuatorConfig()))
        perturbation.sensors(SensorConfig())
    except FieldError as exc:
        raise PerturbationError(f"{path}: {TABLE}.{exc.key}: {exc.what}") from None


def _engage_hold_s(config: Path) -> float:
    """Sim time at which the SITL waits for the OFFBOARD request in lockstep, s."""
    from daemon.config import load_config

    return float(load_config(config).offboard.stream_before_s) + ENGAGE_HOLD_MARGIN_S


def applied_perturbation(log_dir: Path) -> dict[str, Any] | None:
    """The perturbation the SITL applied in a flight (its ``perturbation.toml``, every key in
    full), as a table; None if the flight had none."""
    from sitl.perturbation import PERTURBATION_FILE_NAME, TABLE

    path = log_dir / PERTURBATION_FILE_NAME
    if not path.exists():
        return None
    table: dict[str, Any] = read_toml(path).get(TABLE, {})
    return table


def fly(
    spec: FlightSpec,
    log_dir: Path,
    *,
    progress: Callable[[Progress], None] | None = None,
    python: str = sys.executable,
) -> FlightResult:
    """Fly ``spec`` and leave the logs in ``log_dir``.

    Parameters
    ----------
    spec : FlightSpec
        What to fly.
    log_dir : Path
        Folder for both programs' logs (created and probed; a relative path is resolved against
        the current directory): the daemon's ``*.ihtl`` and ``*.tlog``, the SITL's
        ``truth.csv`` and ``events.csv``, their stderr (``sitl.log``, ``ihmpcd.log``),
        ``ihmpcd.toml`` and ``flight.json``.
    progress : callable, optional
        Called about four times a second of wall time with the latest :class:`Progress`.
    python : str
        Interpreter that runs ``-m sitl`` and ``-m daemon``.

    Raises
    ------
    FlightError
        A bad spec (:func:`check_spec`), a log folder that cannot be created or written, a
        program that failed to start or exited early, OFFBOARD not engaged, or a timeout.
    """
    duration = check_spec(spec)
    try:
        # Both programs run in a private folder, not in ours: every path they get is absolute.
        log_dir = writable_dir(log_dir).resolve()
    except ConfigError as exc:
        raise FlightError(f"log folder {exc}") from None
    config = spec.config.resolve()
    for stale in (
        *log_dir.glob("perturbation.toml"),  # the SITL writes the one it applies
        *log_dir.glob("*.ihtl"),
        *log_dir.glob("*.events"),
        *log_dir.glob("*.tlog"),
        *log_dir.glob("ihmpcd-*.log"),
    ):
        stale.unlink()  # one flight per folder: the readers take the only tick log
    key = write_signing_key(log_dir / "mavlink.key") if spec.signing else None
    try:
        daemon_cfg = derive_daemon_config(
            config, log_dir / DAEMON_CONFIG_NAME, signing_key=key, offboard=spec.ulog is None
        )
    except ConfigError as exc:
        raise FlightError(str(exc)) from None
    link_dir = Path(tempfile.mkdtemp(prefix="ihmpc-fly-"))
    link = link_dir / "px4"
    can_link = link_dir / "can" if spec.output == "can" else None
    can_sitl = [] if can_link is None else ["--can-link", str(can_link)]
    can_daemon = (
        []
        if can_link is None
        else ["--output", "can", "--can-interface", "slcan", "--can-channel", str(can_link)]
    )
    what = (
        ["--ulog", str(spec.ulog.resolve()), "--ulog-origin", spec.ulog_origin]
        if spec.ulog is not None
        else ["--scenario", _sitl_scenario(spec.scenario)]
    )
    sitl_cmd = [
        python, "-m", "sitl", "--link", str(link), "--config", str(config),
        *what, "--duration", repr(duration),
        "--seed", str(spec.seed), "--log-dir", str(log_dir),
        # Real time: the SITL's own --engage-timeout restarts its real-time clock anchor once
        # OFFBOARD engages (sitl/__main__.py runs the runner twice; RealTimeRunner.run takes
        # t0 = now each time), which freezes the sim for engage-timeout s of wall time. So in
        # real time the engage timeout is enforced here, from truth.csv, instead.
        *(["--lockstep"] if spec.lockstep else []),
        *(["--engage-timeout", repr(spec.engage_timeout_s)]
          if spec.lockstep and spec.ulog is None else []),
        # The daemon polls its OFFBOARD handshake on the wall clock: without the hold, the sim
        # time of engagement (and so the whole flight) would depend on the machine's speed.
        *(["--engage-hold", repr(_engage_hold_s(config))]
          if spec.lockstep and spec.ulog is None else []),
        *can_sitl,
        *([] if key is None else ["--signing-key", str(key)]),
        *([] if spec.perturbation is None
          else ["--perturbation", str(spec.perturbation.resolve())]),
        *spec.sitl_args,
    ]  # fmt: skip
    daemon_cmd = [
        python, "-m", "daemon", "--config", str(daemon_cfg), "--device", str(link),
        "--log-dir", str(log_dir), "--log-level", "INFO",
        *(["--lockstep"] if _tick_on_state(spec) else []),
        *can_daemon,
    ]  # fmt: skip
    meta: dict[str, Any] = {
        **asdict(spec),
        "config": str(config),
        "ulog": None if spec.ulog is None else str(spec.ulog.resolve()),
        "perturbation": None if spec.perturbation is None else str(spec.perturbation.resolve()),
        "duration_s": duration,
        "sitl_command": sitl_cmd,
        "daemon_command": daemon_cmd,
        "started_unix_s": time.time(),
    }
    # Lockstep runs as fast as the daemon; allow a slow, loaded machine 10x real time.
    budget_s = 90.0 + 10.0 * (duration + spec.engage_timeout_s)
    # The children run in the private link folder (so nothing in the caller's folder shadows
    # a package), importing from ROOT (a checkout or the installed wheel) first.
    env = _child_env()
    t0 = time.monotonic()
    sitl: subprocess.Popen[bytes] | None = None
    daemon: subprocess.Popen[bytes] | None = None
    files: list[IO[bytes]] = []
    sitl_rc = daemon_rc = -1
    try:
        with _sigterm_raises():
            sitl_out = (log_dir / "sitl.log").open("wb")
            daemon_out = (log_dir / "ihmpcd.log").open("wb")
            files += [sitl_out, daemon_out]
            logger.info("starting: %s", " ".join(sitl_cmd))
            sitl = subprocess.Popen(
                sitl_cmd, cwd=link_dir, stdout=sitl_out, stderr=subprocess.STDOUT, env=env,
                start_new_session=True,
            )  # fmt: skip
            # Both ptys exist once their symlinks do (the SITL opens the pty first).
            while not (link.exists() and (can_link is None or can_link.exists())):
                if sitl.poll() is not None:
                    raise FlightError(
                        f"ihmpc-sitl exited {sitl.returncode} before creating the link:\n"
                        + _tail(log_dir / "sitl.log")
                    )
                if time.monotonic() - t0 > LINK_TIMEOUT_S:
                    raise FlightError(f"ihmpc-sitl did not create its links in {LINK_TIMEOUT_S} s")
                time.sleep(0.02)
            logger.info("starting: %s", " ".join(daemon_cmd))
            daemon = subprocess.Popen(
                daemon_cmd, cwd=link_dir, stdout=daemon_out, stderr=subprocess.STDOUT, env=env,
                start_new_session=True,
            )  # fmt: skip
            last_progress = 0.0
            while sitl.poll() is None:
                if daemon.poll() is not None:
                    raise FlightError(
                        f"ihmpcd exited {daemon.returncode} during the flight:\n"
                        + _tail(log_dir / "ihmpcd.log")
                    )
                if time.monotonic() - t0 > budget_s:
                    raise FlightError(f"the flight took more than {budget_s:.0f} s of wall time")
                now = time.monotonic()
                if now - last_progress >= 0.25 and spec.ulog is None:
                    last_progress = now
                    p = read_progress(log_dir / "truth.csv", duration)
                    if p is not None and progress is not None:
                        progress(p)
                    if (
                        not spec.lockstep
                        and p is not None
                        and math.isnan(p.scenario_t_s)
                        and p.sim_t_s > spec.engage_timeout_s
                    ):
                        sitl_rc = 3
                        break
                time.sleep(0.05)
            if sitl_rc != 3:
                sitl_rc = int(sitl.returncode)
            daemon_rc = _stop(daemon, "ihmpcd")
    except _InterruptedError as exc:
        raise FlightError(f"interrupted ({exc})") from None
    finally:
        # Whatever happened, both stop here: the daemon first (it survives a vanished link
        # anyway), then the SITL.
        for proc, name in ((daemon, "ihmpcd"), (sitl, "ihmpc-sitl")):
            if proc is not None:
                rc = _stop(proc, name)
                if name == "ihmpcd" and daemon_rc == -1:
                    daemon_rc = rc
        for f in files:
            f.close()
        shutil.rmtree(link_dir, ignore_errors=True)
        meta.update(
            sitl_returncode=sitl_rc,
            daemon_returncode=daemon_rc,
            wall_s=time.monotonic() - t0,
        )
        with contextlib.suppress(OSError):
            (log_dir / "flight.json").write_text(json.dumps(meta, indent=2) + "\n")
    if sitl_rc == 3:
        raise FlightError(
            f"OFFBOARD was not engaged within {spec.engage_timeout_s} s of sim time "
            f"(logs in {log_dir}):\n" + _tail(log_dir / "ihmpcd.log")
        )
    if sitl_rc != 0:
        raise FlightError(f"ihmpc-sitl exited {sitl_rc}:\n" + _tail(log_dir / "sitl.log"))
    if daemon_rc != 0:
        raise FlightError(f"ihmpcd exited {daemon_rc}:\n" + _tail(log_dir / "ihmpcd.log"))
    return FlightResult(log_dir, sitl_rc, daemon_rc, time.monotonic() - t0)
