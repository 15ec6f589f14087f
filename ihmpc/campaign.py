"""``ihmpc campaign``: many lockstep flights against perturbed plants, in parallel.

docs/campaign.md describes the spec, the seeds, resuming and the cluster.

Each flight is one ``ihmpc fly --lockstep`` run — its own process, its own SITL and daemon on
their own pty pair, its own log folder — started with the command line a person would type
(:meth:`FlightTask.fly_args`), so that any flight can be flown again alone and nothing in the
flight knows it is part of a campaign. The figures come from its ``--json`` summary and its
logs (:func:`run_flight`), one row per flight.

The output folder (``--out``) holds:

``campaign.json``
    the spec's name, file and digest (another spec is refused rather than resumed);
``journal.jsonl``
    one row per finished flight, as a JSON line, flushed and fsync'd as each flight ends: the
    campaign's record, from which an interrupted run resumes (its finished flights are not
    flown again);
``perturbations/NNNNN.toml``, ``flights/NNNNN/``
    each flight's drawn perturbation (the file handed to ``ihmpc fly --perturbation``) and its
    log folder (``summary.json``, ``fly.log`` — its output —, and the logs of docs/flights.md);
``flights.parquet`` (or ``flights.csv`` without pyarrow), ``summary.json``, ``summary.txt``,
``distributions.png``
    the table, its summary and its plots (:mod:`ihmpc.campaign_report`), written at the end
    and after an interruption.

Flights run on a local pool of ``--workers`` threads, each waiting on its flight's process
(the work is in the processes), or on an existing Dask cluster (``--cluster ADDRESS``), whose
workers call the same :func:`run_flight`. A ``campaign.lock`` (``flock``) is held by the
campaign and inherited by each local flight's process, so that a campaign killed with SIGKILL
is resumed only once its orphaned flights have finished.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import fcntl
import json
import logging
import math
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import IO, Any

from .campaign_spec import CampaignSpec, SpecError, draw

logger = logging.getLogger(__name__)

__all__ = [
    "CampaignInterruptedError",
    "CampaignResult",
    "FlightTask",
    "make_task",
    "read_journal",
    "run_campaign",
    "run_flight",
]

CAMPAIGN_FILE = "campaign.json"
JOURNAL_FILE = "journal.jsonl"
LOCK_FILE = "campaign.lock"
FLIGHTS_DIR = "flights"
PERTURBATIONS_DIR = "perturbations"
SUMMARY_JSON = "summary.json"
STOP_GRACE_S = 20.0  # SIGTERM to SIGKILL of a flight's process (it stops its own children), s

#: The figures of ``ihmpc fly --json`` kept as columns, in order (docs/flights.md).
SCALAR_FIGURES = (
    "ticks", "missed_ticks", "rms_position_error_m", "max_position_error_m", "recovery_time_s",
    "input_bound_violation", "certified_fraction", "lockstep", "offboard_s", "settled_s",
    "recovery_from_s", "actuator_bound_violation", "commanded_bound_violation",
    "plant_thrust_excess_n", "clock", "output", "final_position_error_m",
)  # fmt: skip
PERCENTILE_FIGURES = ("solve_ms", "latency_ms", "jitter_ms", "compute_ms")
STATUS_NAMES = (
    "certified", "uncertified", "time_budget", "infeasible", "solver_error", "fallback", "hold",
    "no_plan", "unknown", "none",
)  # fmt: skip
NO_PLAN_STATUSES = ("uncertified", "time_budget", "infeasible", "solver_error", "no_plan")
"""A tick that solved and applied no certified plan (neither a new one nor the shifted one):
``ticks_without_plan``, as ``ihmpc bench mpc`` counts them."""
TIMING_COLUMNS = (
    *(f"{name}_{p}" for name in PERCENTILE_FIGURES for p in ("p50", "p99", "max")),
    "wall_s",
)
"""Columns that measure the machine, not the flight: they differ between two runs of the same
flight (every other column is the same, lockstep flights being deterministic)."""
PATH_COLUMNS = ("command", "log_dir")
"""Columns that name the output folder."""


class CampaignInterruptedError(Exception):
    """SIGINT or SIGTERM: the running flights were stopped; the finished ones are kept."""


# ------------------------------------------------------------------------------ one flight
@dataclass(frozen=True)
class FlightTask:
    """One flight of a campaign: what :func:`run_flight` needs, picklable for a cluster.

    Attributes
    ----------
    index : int
        The flight's index in the campaign.
    campaign_seed : int
        The campaign's seed (with ``index``, what the draw came from).
    scenario : str
        ``ihmpc fly --scenario``.
    noise_seed : int
        ``ihmpc fly --seed``.
    perturbation : dict
        The drawn perturbation's table (``[perturbation]``, every key in full).
    perturbation_toml : str
        The same as a perturbation file's text, written to ``perturbation_path``.
    perturbation_path, log_dir : str
        Absolute paths of the perturbation file and of the flight's log folder.
    config : str
        The vehicle and daemon file (``--config``), absolute.
    duration_s : float or None
        ``--duration`` (None: the scenario's).
    output : str
        ``--output``.
    timeout_s : float
        Wall time after which the flight is stopped and counted as failed, s.
    """

    index: int
    campaign_seed: int
    scenario: str
    noise_seed: int
    perturbation: dict[str, Any]
    perturbation_toml: str
    perturbation_path: str
    log_dir: str
    config: str
    duration_s: float | None
    output: str
    timeout_s: float

    def fly_args(self) -> list[str]:
        """``ihmpc fly``'s arguments for this flight."""
        return [
            "fly", "--scenario", self.scenario, "--lockstep", "--seed", str(self.noise_seed),
            "--config", self.config, "--perturbation", self.perturbation_path,
            *(["--duration", repr(self.duration_s)] if self.duration_s is not None else []),
            *(["--output", self.output] if self.output != "mavlink" else []),
            "--log-dir", self.log_dir, "--json", str(Path(self.log_dir) / SUMMARY_JSON),
        ]  # fmt: skip

    def command(self) -> str:
        """The shell command that flies it alone."""
        return shlex.join(["ihmpc", *self.fly_args()])


def make_task(spec: CampaignSpec, index: int, out: Path, *, timeout_s: float) -> FlightTask:
    """Flight ``index`` of ``spec``, with its files under ``out``."""
    d = draw(spec, index)
    name = f"{index:05d}"
    return FlightTask(
        index=index,
        campaign_seed=spec.seed,
        scenario=d.scenario,
        noise_seed=d.noise_seed,
        perturbation=d.perturbation.to_table(),
        perturbation_toml=d.perturbation.to_toml(),
        perturbation_path=str(out / PERTURBATIONS_DIR / f"{name}.toml"),
        log_dir=str(out / FLIGHTS_DIR / name),
        config=str(spec.config),
        duration_s=spec.duration_s,
        output=spec.output,
        timeout_s=timeout_s,
    )


def default_timeout_s(spec: CampaignSpec) -> float:
    """A flight's wall-time limit: ``ihmpc fly``'s own budget (90 s + 10 × (duration + 10 s
    engage timeout)) and a minute to spare, s."""
    from sitl.scenario_file import resolve_scenario

    longest = max(
        spec.duration_s if spec.duration_s is not None else resolve_scenario(s).duration_s
        for s in spec.scenarios
    )
    return 150.0 + 10.0 * (longest + 10.0)


def columns(perturbation: dict[str, Any]) -> list[str]:
    """The row's columns, in order, for a perturbation table of this shape."""
    out = ["index", "scenario", "noise_seed", "campaign_seed"]
    for key, value in perturbation.items():
        if isinstance(value, list):
            out += [f"p_{key}_{i}" for i in range(len(value))]
        else:
            out.append(f"p_{key}")
    out += list(SCALAR_FIGURES)
    out += [f"{name}_{p}" for name in PERCENTILE_FIGURES for p in ("p50", "p99", "max")]
    out += [f"status_{name}" for name in STATUS_NAMES]
    out += ["setpoints", "ticks_without_plan", "supervisor_transitions", "hold_ticks"]
    out += ["failsafe_ticks", "error", "wall_s", "command", "log_dir"]
    return out


_RUNNING: set[subprocess.Popen[bytes]] = set()
_RUNNING_LOCK = threading.Lock()
_STOPPING = threading.Event()


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM (``ihmpc fly`` then stops its SITL and daemon), SIGKILL after a grace period."""
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        proc.wait()


def stop_running_flights() -> None:
    """Stop every flight this process is running (an interrupted campaign)."""
    _STOPPING.set()
    with _RUNNING_LOCK:
        running = list(_RUNNING)
    for proc in running:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)


def run_flight(
    task: FlightTask, *, python: str | None = None, pass_fds: tuple[int, ...] = ()
) -> dict[str, Any]:
    """Fly one task; its row (every column of :func:`columns`, None where a flight that failed
    has no figure, ``error`` the first line of what went wrong).

    Never raises for a flight that fails: a crash, a timeout or unreadable logs are a row
    with its error, not a lost campaign.
    """
    t0 = time.monotonic()
    log_dir = Path(task.log_dir)
    error: str | None = None
    summary: dict[str, Any] | None = None
    extras: dict[str, int | None] = {}
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
        (log_dir / SUMMARY_JSON).unlink(missing_ok=True)
        perturbation_file = Path(task.perturbation_path)
        perturbation_file.parent.mkdir(parents=True, exist_ok=True)
        perturbation_file.write_text(task.perturbation_toml)
        argv = [python or sys.executable, "-m", "ihmpc.cli", *task.fly_args()]
        with (log_dir / "fly.log").open("wb") as out:
            rc = _run(argv, out, task.timeout_s, pass_fds)
        if rc is None:
            error = f"timed out after {task.timeout_s:g} s of wall time (logs in {log_dir})"
        elif rc != 0:
            error = _fly_error(log_dir / "fly.log", rc)
        else:
            summary = json.loads((log_dir / SUMMARY_JSON).read_text())
            if summary.get("perturbation") != task.perturbation:
                error = "the SITL reports another perturbation than the one drawn"
            extras = _log_figures(log_dir)
    except Exception as exc:  # a row, whatever happened (the campaign goes on)
        logger.debug("flight %d", task.index, exc_info=True)
        error = f"{type(exc).__name__}: {exc}".splitlines()[0]
    return _row(task, summary, extras, error, time.monotonic() - t0)


def _run(
    argv: list[str], out: IO[bytes], timeout_s: float, pass_fds: tuple[int, ...]
) -> int | None:
    """Run ``argv`` to its end; its exit status, None if it took longer than ``timeout_s``."""
    from .fly import _child_env

    if _STOPPING.is_set():
        return -int(signal.SIGTERM)
    # Its own session: a Ctrl-C on the terminal reaches the campaign only, which stops the
    # flights in order.
    proc = subprocess.Popen(
        argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=_child_env(),
        start_new_session=True, pass_fds=pass_fds,
    )  # fmt: skip
    with _RUNNING_LOCK:
        _RUNNING.add(proc)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _stop(proc)
        return None
    finally:
        with _RUNNING_LOCK:
            _RUNNING.discard(proc)
        if proc.poll() is None:  # an exception while waiting (this thread interrupted)
            _stop(proc)


def _fly_error(log: Path, rc: int) -> str:
    """The first line of ``ihmpc fly``'s own error message (after its banner), else its exit
    status."""
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        lines = []
    said = [line.removeprefix("ihmpc fly: ") for line in lines if line.startswith("ihmpc fly: ")]
    if said and "), logs in " in said[0]:  # the banner: "SCENARIO (lockstep, ...), logs in DIR"
        said = said[1:]
    return f"{said[0]} (exit {rc})" if said else f"ihmpc fly exited {rc} (see {log})"


def _log_figures(log_dir: Path) -> dict[str, int | None]:
    """What the summary does not have, from the tick log's flown part: supervisor mode changes
    and the ticks spent in HOLD and FAILSAFE."""
    import numpy as np

    from .flightlog import load_flight
    from .metrics import flight_ticks

    flight = load_flight(log_dir)
    if flight.ticks is None:
        return {}
    mode = flight.ticks.records["mode"][flight_ticks(flight)].astype(np.int64)
    return {
        "supervisor_transitions": int(np.count_nonzero(np.diff(mode))),
        "hold_ticks": int(np.count_nonzero(mode == 3)),  # daemon.supervisor.Mode.HOLD
        "failsafe_ticks": int(np.count_nonzero(mode == 4)),  # Mode.FAILSAFE
    }


def _row(
    task: FlightTask,
    summary: dict[str, Any] | None,
    extras: dict[str, int | None],
    error: str | None,
    wall_s: float,
) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(columns(task.perturbation))
    row.update(
        index=task.index, scenario=task.scenario, noise_seed=task.noise_seed,
        campaign_seed=task.campaign_seed,
    )  # fmt: skip
    for key, value in task.perturbation.items():
        if isinstance(value, list):
            row.update({f"p_{key}_{i}": float(v) for i, v in enumerate(value)})
        else:
            row[f"p_{key}"] = float(value)
    if summary is not None:
        for name in SCALAR_FIGURES:
            row[name] = summary.get(name)
        for name in PERCENTILE_FIGURES:
            for p in ("p50", "p99", "max"):
                row[f"{name}_{p}"] = (summary.get(name) or {}).get(p)
        statuses = summary.get("statuses") or {}
        for name in STATUS_NAMES:
            row[f"status_{name}"] = int(statuses.get(name, 0))
        row["setpoints"] = json.dumps(summary.get("setpoints"))
        row["ticks_without_plan"] = sum(int(statuses.get(n, 0)) for n in NO_PLAN_STATUSES)
        row.update(extras)
    row.update(error=error, wall_s=wall_s, command=task.command(), log_dir=task.log_dir)
    return row


# ------------------------------------------------------------------------------ the journal
def read_journal(out: Path) -> dict[int, dict[str, Any]]:
    """The finished flights' rows by index (a last line cut by a kill is skipped)."""
    rows: dict[int, dict[str, Any]] = {}
    path = out / JOURNAL_FILE
    if not path.exists():
        return rows
    for n, line in enumerate(path.read_text().splitlines()):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            logger.warning("%s: line %d: not a whole row (cut by a kill?), skipped", path, n + 1)
            continue
        rows.setdefault(int(row["index"]), row)
    return rows


class _Journal:
    """Appends rows, each one line, flushed and fsync'd before the next."""

    def __init__(self, path: Path) -> None:
        self._file = path.open("a", encoding="utf-8")

    def append(self, row: dict[str, Any]) -> None:
        self._file.write(json.dumps(row, allow_nan=False) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


@contextlib.contextmanager
def _locked(out: Path, notice: Callable[[str], None]) -> Iterator[int]:
    """Hold ``out/campaign.lock`` (waiting, with a notice, while another holds it); its fd."""
    fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            notice(
                f"waiting for {out / LOCK_FILE}: another campaign, or the flights of a killed"
                " one, still use this folder"
            )
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield fd
    finally:
        os.close(fd)


def _check_folder(spec: CampaignSpec, out: Path, flights: int) -> None:
    """``campaign.json``: written for a new folder; for an old one, the same spec's."""
    path = out / CAMPAIGN_FILE
    digest = spec.digest()
    if path.exists():
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise SpecError(f"{path}: unreadable ({exc}): give another --out") from None
        if record.get("digest") != digest:
            raise SpecError(
                f"{out}: holds the flights of another campaign ({record.get('spec')}, digest"
                f" {str(record.get('digest'))[:12]}): give another --out"
            )
        flights = max(flights, int(record.get("flights", 0)))
    record = {
        "name": spec.name, "spec": str(spec.path.resolve()), "digest": digest,
        "seed": spec.seed, "flights": flights,
    }  # fmt: skip
    path.write_text(json.dumps(record, indent=2) + "\n")


# ------------------------------------------------------------------------------ the campaign
@dataclass(frozen=True)
class CampaignResult:
    """What a campaign run leaves: every finished flight's row, sorted by index.

    Attributes
    ----------
    rows : list of dict
        One per finished flight (this run's and an earlier, interrupted run's).
    flown : int
        Flights flown by this run.
    wall_s : float
        This run's wall time, s.
    """

    rows: list[dict[str, Any]]
    flown: int
    wall_s: float

    @property
    def failed(self) -> int:
        """Rows with an error."""
        return sum(1 for r in self.rows if r.get("error"))


class _Progress:
    """A progress bar on a terminal (rewritten in place), a line per tenth elsewhere."""

    def __init__(self, stream: IO[str] | None, total: int, done: int) -> None:
        self.stream, self.total, self.start_done = stream, total, done
        self.done, self.failed = done, 0
        self.t0 = time.monotonic()
        self.tty = stream is not None and stream.isatty()
        self._last_tenth = -1

    def update(self, *, failed: bool = False) -> None:
        self.done += 1
        self.failed += int(failed)
        self.show()

    def show(self) -> None:
        if self.stream is None:
            return
        frac = self.done / self.total if self.total else 1.0
        elapsed = time.monotonic() - self.t0
        this_run = self.done - self.start_done
        eta = elapsed / this_run * (self.total - self.done) if this_run else math.nan
        width = 30
        bar = "#" * round(width * frac) + "-" * (width - round(width * frac))
        text = (
            f"campaign [{bar}] {self.done}/{self.total} flights, {self.failed} failed,"
            f" {_clock(elapsed)} elapsed, ETA {_clock(eta)}"
        )
        if self.tty:
            self.stream.write("\r" + text)
            self.stream.flush()
        elif math.floor(frac * 10) != self._last_tenth:
            self._last_tenth = math.floor(frac * 10)
            self.stream.write(text + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.tty and self.stream is not None:
            self.stream.write("\n")
            self.stream.flush()


def _clock(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    m, sec = divmod(round(s), 60)
    return f"{m // 60}:{m % 60:02d}:{sec:02d}" if m >= 60 else f"{m}:{sec:02d}"


@contextlib.contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    """SIGTERM raises :class:`CampaignInterruptedError` in the main thread (as Ctrl-C does)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: FrameType | None) -> None:
        raise CampaignInterruptedError(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _local(
    tasks: list[FlightTask], workers: int, lock_fd: int
) -> tuple[Iterable[dict[str, Any]], Callable[[], None]]:
    """The rows of ``tasks`` as they finish on a local pool; and how to stop it."""
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="flight")
    futures = [pool.submit(run_flight, t, pass_fds=(lock_fd,)) for t in tasks]

    def rows() -> Iterator[dict[str, Any]]:
        for fut in concurrent.futures.as_completed(futures):
            yield fut.result()
        pool.shutdown()

    def stop() -> None:
        stop_running_flights()
        pool.shutdown(wait=True, cancel_futures=True)

    return rows(), stop


def _cluster(
    tasks: list[FlightTask], address: str
) -> tuple[Iterable[dict[str, Any]], Callable[[], None]]:
    """The rows of ``tasks`` as they finish on the Dask cluster at ``address``."""
    from distributed import Client, as_completed

    client = Client(address, timeout="30s")
    futures = client.map(
        run_flight, tasks, pure=False, key=[f"ihmpc-flight-{t.index}-{os.getpid()}" for t in tasks]
    )

    def rows() -> Iterator[dict[str, Any]]:
        by_future = dict(zip(futures, tasks, strict=True))
        for fut in as_completed(futures):
            try:
                yield fut.result()
            except Exception as exc:  # the worker itself failed: still a row
                yield _row(by_future[fut], None, {}, f"cluster: {type(exc).__name__}: {exc}", 0.0)
        client.close()

    def stop() -> None:
        # Flights already running on the workers finish there; their rows are not kept.
        client.cancel(futures)
        client.close()

    return rows(), stop


def run_campaign(
    spec: CampaignSpec,
    out: Path,
    *,
    flights: int | None = None,
    workers: int | None = None,
    cluster: str | None = None,
    timeout_s: float | None = None,
    progress: IO[str] | None = None,
    notice: Callable[[str], None] = lambda text: None,
) -> CampaignResult:
    """Fly the flights of ``spec`` not yet in ``out``'s journal; every finished row.

    Parameters
    ----------
    spec : CampaignSpec
        The campaign.
    out : Path
        Its output folder (created and checked by the caller).
    flights : int, optional
        N (default: the spec's).
    workers : int, optional
        Flights at a time on the local pool (default: the core count).
    cluster : str, optional
        A Dask scheduler's address: fly there instead of locally.
    timeout_s : float, optional
        A flight's wall-time limit, s (default :func:`default_timeout_s`).
    progress : file, optional
        Where the progress bar goes.
    notice : callable
        Called with a line for the user (waiting for the lock).

    Raises
    ------
    SpecError
        ``out`` holds another campaign's flights.
    CampaignInterruptedError
        SIGINT (as KeyboardInterrupt) or SIGTERM: the running flights were stopped, every
        finished one is in the journal; run again to resume.
    """
    n = spec.flights if flights is None else flights
    if cluster is None:
        workers = workers or os.cpu_count() or 1
    timeout = default_timeout_s(spec) if timeout_s is None else timeout_s
    t0 = time.monotonic()
    _STOPPING.clear()
    with _locked(out, notice) as lock_fd:
        _check_folder(spec, out, n)
        done = {i: r for i, r in read_journal(out).items() if i < n}
        tasks = [make_task(spec, i, out, timeout_s=timeout) for i in range(n) if i not in done]
        bar = _Progress(progress, n, len(done))
        bar.show()
        journal = _Journal(out / JOURNAL_FILE)
        flown = 0
        stop: Callable[[], None] | None = None
        try:
            with _sigterm_interrupts():
                try:
                    if tasks:
                        rows, stop = (
                            _local(tasks, workers or 1, lock_fd)
                            if cluster is None
                            else _cluster(tasks, cluster)
                        )
                        for row in rows:
                            journal.append(row)
                            done[int(row["index"])] = row
                            flown += 1
                            bar.update(failed=bool(row["error"]))
                except KeyboardInterrupt:
                    raise CampaignInterruptedError("SIGINT") from None
        except CampaignInterruptedError:
            if stop is not None:
                stop()
            raise
        finally:
            journal.close()
            bar.close()
    return CampaignResult([done[i] for i in sorted(done)], flown, time.monotonic() - t0)
