"""Instructions retired per ``Controller.step``, counted by callgrind: a budget you can check.

Wall time on a shared 2-core machine moves with the load; the x86-64 instructions a tick
executes do not. This script counts them for the ticks of ``ihmpc bench mpc`` (``hover``,
``setpoint_shift``, ``goto``), one figure per ``Controller.step`` call with the harness
subtracted, and reports mean, p50, p99 and max per scenario and per path: the ticks whose
returned plan took 1 Algorithm-1 iteration, 2 or more, those whose certificate split pieces
(``Solution.certificate.refinements > 0``, the last iteration's certificate) and those with no
new plan (a fallback, 0 iterations).

Usage (from the repository root)::

    .venv/bin/python benchmarks/instructions.py [--config FILE]
        [--scenarios hover,setpoint_shift,goto] [--ticks N] [--json OUT]

``--config`` is a vehicle file as ``ihmpc bench mpc --config`` takes (its ``[vehicle]``,
``[controller]`` and ``[reference]`` box; default the shipped ``flying_platform.toml``).
``--ticks N`` measures the first N ticks of each scenario as the bench flies it (default 600:
hover's first 6 s, set-point shift's first two flights, goto's approach to its first box
corner); ``--ticks 0`` the whole bench (2000, 1500 and 34 250 ticks). Runtime here: ~110 s
by default, ~41 min with ``--ticks 0`` (30–70 ms of wall time a tick under callgrind, plus
~10 s of start-up; docs/performance.md).

How it counts, and why so
-------------------------
* **The process re-runs itself under** ``valgrind --tool=callgrind`` (child mode, the hidden
  ``--child JOB`` option) and the parent reads the counts. Callgrind counts every guest
  instruction executed (``Ir``), deterministically: the same code path gives the same count on
  a loaded or an idle machine.
* **Markers are callgrind client requests** in a ten-line C library compiled with gcc into a
  temporary directory at run time (``<valgrind/callgrind.h>`` ships with valgrind) and called
  through ctypes: ``begin`` zeroes and switches collection on, ``end`` switches it off and dumps
  with the label ``seg <id>``. Collection is off from the start (``--collect-atstart=no``), so a
  dump holds exactly one marked segment and the harness between ticks (the plant simulation,
  the noise, the bench's bookkeeping) is never counted. Against ``--dump-before=<function>``
  this gives one dump per tick instead of two, depends on no symbol name and on no one else
  calling the marker, and each dump names its segment (``desc: Trigger: Client Request: seg
  N``), which the parent checks against the child's list of segments.
* **The ticks are the bench's own**: the child runs ``ihmpc.bench.run_mpc_bench`` with its
  private ``_fly`` wrapped for the call (``bench.py`` is not edited): the wrapper marks the
  controller's ``step`` (an instance attribute over the method) and cuts the flight to the
  ticks asked. Plant, noise, seeds, set-point events, warm-up and fresh controllers are
  therefore those of ``ihmpc bench mpc`` by construction, not a copy that could drift; a
  scenario not asked for flies 0 ticks (its controller is still built and warmed up).
* **The harness is measured and subtracted**: a segment that calls a function doing nothing
  through the same marked path (``Marker.run``) costs ~3.6 k instructions (the return from
  ``begin``, the Python call, the ctypes call of ``end``); 30 such segments are measured before
  each flight (after 10 discarded warm-ups, for CPython's specialising interpreter) and their
  median is subtracted from every tick. Its median, minimum and maximum are reported.
* **Instrumentation only during the flights** (``--instr-atstart=no``, then
  ``CALLGRIND_START/STOP_INSTRUMENTATION`` around each flight): imports, model building and
  the bench's warm-up run at valgrind's uninstrumented speed, several times faster.
* **Dump volume**: ``--dump-instr=no --dump-line=no`` (≈ 100–300 kB a dump); the parent parses
  each dump while the child runs (``summary:`` from the header, checked against ``totals:`` at
  the end) and deletes it, so the disk holds a few dumps at a time.
* **No garbage collection in the ticks**: the child does ``gc.collect(); gc.freeze();
  gc.disable()`` once its modules are loaded, as ``ihmpcd`` does with ``[realtime] gc_freeze =
  true`` (its default, ``daemon/realtime.py``). A collection is the cost of the process's
  allocation history, not of the tick it lands in: with the collector on, the child's own
  records of the ticks made full collections due, one of 17.6 M instructions in a hover tick
  of 0.36 M (natively the whole bench runs ~10 collections in its 38 k steps, none of the
  oldest generation).
* The child runs with ``OPENBLAS_NUM_THREADS=1``, ``OMP_NUM_THREADS=1`` (as the entry points
  set them; callgrind counts every thread, and an idle pool spinning would be counted) and
  ``PYTHONHASHSEED=0``; the controller's time budget is switched off (a tick under callgrind
  lasts ~100 times its native wall time, so a budget would cut iterations the native tick
  runs).

What the figures are not: instructions are not time (no cache misses, branch mispredictions
or frequency); valgrind's virtual CPU has no AVX-512, so numpy and OpenBLAS may pick other
kernels than natively on this Xeon (AVX2 at most); the path of a tick is its *returned*
solution's (a governed ``goto`` tick may solve Algorithm 1 up to four times).
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import itertools
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("hover", "setpoint_shift", "goto")
DEFAULT_TICKS = 600
HARNESS_WARMUP = 10
"""Harness segments discarded before each flight (CPython specialises after ~8 calls)."""
HARNESS_SEGMENTS = 30
"""Harness segments measured before each flight."""
PATHS = ("all", "1 iteration", "2+ iterations", "refined certificate", "no new plan")

T = TypeVar("T")

__all__ = [
    "HarnessCost",
    "MeasurementError",
    "Run",
    "ScenarioInstructions",
    "build_marker",
    "measure_loops",
    "measure_scenarios",
]

MARKER_SOURCE = r"""
#include <stdio.h>
#include <valgrind/callgrind.h>

static int collecting;

int ihmpc_on_valgrind(void) { return RUNNING_ON_VALGRIND; }

void ihmpc_instrument(int on) {
    if (on) { CALLGRIND_START_INSTRUMENTATION; } else { CALLGRIND_STOP_INSTRUMENTATION; }
}

void ihmpc_begin(void) {
    if (!collecting) { CALLGRIND_ZERO_STATS; collecting = 1; CALLGRIND_TOGGLE_COLLECT; }
}

void ihmpc_end(long segment) {
    char label[32];
    if (collecting) { CALLGRIND_TOGGLE_COLLECT; collecting = 0; }
    snprintf(label, sizeof label, "seg %ld", segment);
    CALLGRIND_DUMP_STATS_AT(label);
}

void ihmpc_split(long segment) {
    char label[32];
    snprintf(label, sizeof label, "seg %ld", segment);
    CALLGRIND_DUMP_STATS_AT(label);
}
"""


class MeasurementError(RuntimeError):
    """valgrind, gcc or the callgrind header is missing, or the measured run failed."""


# --- the markers (both sides) ---------------------------------------------------------------


def build_marker(directory: Path) -> Path:
    """Compile the marker library into ``directory``; returns the shared object's path.

    Raises
    ------
    MeasurementError
        No C compiler, or ``<valgrind/callgrind.h>`` is not installed.
    """
    compiler = shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        raise MeasurementError("no C compiler (gcc or cc) on PATH: it builds the markers")
    source = directory / "ihmpc_marker.c"
    library = directory / "libihmpc_marker.so"
    source.write_text(MARKER_SOURCE)
    done = subprocess.run(
        [compiler, "-O2", "-shared", "-fPIC", "-o", str(library), str(source)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        raise MeasurementError(
            f"compiling the markers failed ({compiler}; <valgrind/callgrind.h> ships with "
            f"valgrind, e.g. Debian's valgrind package):\n{done.stderr.strip()}"
        )
    return library


def _nothing() -> None:
    """The harness segment's body."""


def _loop(iterations: int) -> None:
    """A known workload: a pure-Python loop of ``iterations`` turns, each the same (no int
    objects made, unlike ``range`` past the small-int cache)."""
    for _ in itertools.repeat(None, iterations):
        pass


class Marker:
    """The child's side: marked segments, each one callgrind dump, listed in order."""

    def __init__(self, library: Path) -> None:
        lib = ctypes.CDLL(str(library))
        lib.ihmpc_on_valgrind.restype = ctypes.c_int
        lib.ihmpc_on_valgrind.argtypes = []
        lib.ihmpc_instrument.restype = None
        lib.ihmpc_instrument.argtypes = [ctypes.c_int]
        lib.ihmpc_begin.restype = None
        lib.ihmpc_begin.argtypes = []
        lib.ihmpc_end.restype = None
        lib.ihmpc_end.argtypes = [ctypes.c_long]
        lib.ihmpc_split.restype = None
        lib.ihmpc_split.argtypes = [ctypes.c_long]
        self.on_valgrind = bool(lib.ihmpc_on_valgrind())
        self._instrument = lib.ihmpc_instrument
        self._begin = lib.ihmpc_begin
        self._end = lib.ihmpc_end
        self._split = lib.ihmpc_split
        self.segments: list[dict[str, Any]] = []

    def instrument(self, on: bool) -> None:
        """Start or stop callgrind's instrumentation (it flushes valgrind's code cache)."""
        self._instrument(1 if on else 0)

    def run(self, entry: dict[str, Any], fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> T:
        """``fn(*args, **kwargs)`` as one counted segment, described by ``entry``.

        The counted path is the same for every ``fn``: from the collection switch in ``begin``
        to the one in ``end``; the harness segment (``fn`` doing nothing) measures it.
        """
        entry["id"] = segment = len(self.segments)
        self.segments.append(entry)
        begin, end = self._begin, self._end
        begin()
        try:
            return fn(*args, **kwargs)
        finally:
            end(segment)

    def open(self, entry: dict[str, Any]) -> None:
        """Begin a segment described by ``entry``, to be cut by :meth:`split` and ended by
        :meth:`close` (:meth:`run` in pieces, for a segment that calls back into its caller)."""
        entry["id"] = len(self.segments)
        self.segments.append(entry)
        self._begin()

    def split(self, entry: dict[str, Any]) -> None:
        """End the open segment here and begin ``entry``'s: one dump, collection left on, so
        the two segments partition the work (the dump's own instructions are valgrind's)."""
        entry["id"] = segment = len(self.segments)
        self.segments.append(entry)
        self._split(segment - 1)

    def close(self) -> None:
        """End the open segment (the last one begun)."""
        self._end(len(self.segments) - 1)

    def harness(
        self, label: str, kind: str = "harness", count: int = HARNESS_SEGMENTS, between: int = 0
    ) -> None:
        """Empty segments, after discarded warm-ups. ``between``: turns of an unmarked
        :func:`_loop` before each segment (work that must not be counted)."""
        for _ in range(HARNESS_WARMUP):
            self.run({"kind": "warmup", "scenario": label}, _nothing)
        for _ in range(count):
            _loop(between)
            self.run({"kind": kind, "scenario": label}, _nothing)

    def wrap_step(self, step: Callable[..., Any], scenario: str) -> Callable[..., Any]:
        """``step`` with each call one segment; its solution's path recorded outside it."""

        def marked(*args: Any, **kwargs: Any) -> Any:
            entry: dict[str, Any] = {"kind": "step", "scenario": scenario}
            u, solution = self.run(entry, step, *args, **kwargs)
            certificate = solution.certificate
            entry["iterations"] = int(solution.iterations)
            entry["refinements"] = None if certificate is None else int(certificate.refinements)
            entry["status"] = solution.status.value
            return u, solution

        return marked


# --- the child: runs under callgrind --------------------------------------------------------


def _import_project() -> None:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))


def controller_config(config: Path) -> Any:
    """The file's ``[controller]`` as ``ihmpc bench mpc`` reads it, time budget off.

    Raises
    ------
    configs.schema.ConfigError
        The file or its ``[controller]`` is invalid.
    """
    _import_project()
    import dataclasses

    from configs.files import read_toml
    from mpc import ControllerConfig

    table = read_toml(config).get("controller", {})
    cfg = ControllerConfig.from_table(table, source=str(config))
    return dataclasses.replace(cfg, time_budget_s=0.0)


def _child_loops(marker: Marker, job: dict[str, Any]) -> None:
    marker.instrument(True)
    marker.harness("loops")
    for _ in range(int(job["repeats"])):
        for k in job["loops"]:
            marker.run({"kind": "loop", "scenario": "loops", "k": int(k)}, _loop, int(k))
    marker.harness("loops", kind="empty", count=int(job["empty"]), between=int(job["between"]))
    marker.instrument(False)


def _child_scenarios(marker: Marker, job: dict[str, Any]) -> None:
    _import_project()
    from ihmpc import bench

    limit: int | None = int(job["ticks"]) or None
    left: dict[str, int | None] = {name: limit for name in job["scenarios"]}
    original = bench._fly

    def fly(controller: Any, name: str, ticks: int, *args: Any, **kwargs: Any) -> Any:
        budget = left.get(name, 0)
        n = ticks if budget is None else min(ticks, budget)
        if budget is not None:
            left[name] = budget - n
        if n == 0:
            return original(controller, name, 0, *args, **kwargs)
        controller.step = marker.wrap_step(controller.step, name)
        marker.instrument(True)
        try:
            marker.harness(name)
            return original(controller, name, n, *args, **kwargs)
        finally:
            marker.instrument(False)
            del controller.step  # the method again

    bench._fly = fly
    try:
        config = Path(job["config"])
        bench.run_mpc_bench(config=controller_config(config), vehicle=config)
    finally:
        bench._fly = original


def _child(job_file: Path) -> int:
    job = json.loads(job_file.read_text())
    marker = Marker(Path(job["library"]))
    if not marker.on_valgrind:
        print("instructions.py --child runs under valgrind only", file=sys.stderr)
        return 2
    if job["kind"] != "loops":
        _import_project()
        import ihmpc.bench  # noqa: F401  (everything loaded before the collector is frozen)
    # As ihmpcd with [realtime] gc_freeze = true (its default, daemon/realtime.py).
    gc.collect()
    gc.freeze()
    gc.disable()
    if job["kind"] == "loops":
        _child_loops(marker, job)
    else:
        _child_scenarios(marker, job)
    Path(job["manifest"]).write_text(json.dumps(marker.segments))
    return 0


# --- the parent: runs the child, reads the dumps --------------------------------------------

_DUMP_NAME = re.compile(r"^callgrind\.out\.(\d+)$")
_TRIGGER = re.compile(r"^desc: Trigger: Client Request: seg (\d+)$")


def _read_dump(path: Path) -> tuple[int | None, int]:
    """``(segment id or None, Ir)`` of one dump: ``summary:`` in the header, ``totals:`` at
    the end, which must agree."""
    segment: int | None = None
    summary: int | None = None
    with path.open("rb") as f:
        for raw in f:
            line = raw.decode("utf-8", "replace").rstrip("\n")
            if line.startswith("desc: Trigger:"):
                match = _TRIGGER.match(line)
                segment = int(match.group(1)) if match else None
            elif line.startswith("summary:"):
                summary = int(line.split()[1])
                break
        f.seek(max(0, path.stat().st_size - 4096))
        tail = f.read().decode("utf-8", "replace").splitlines()
    totals = next((int(t.split()[1]) for t in reversed(tail) if t.startswith("totals:")), None)
    if summary is None and totals is None:
        raise MeasurementError(f"{path.name}: neither summary: nor totals:")
    if summary is not None and totals is not None and summary != totals:
        raise MeasurementError(f"{path.name}: summary {summary} ≠ totals {totals}")
    return segment, summary if summary is not None else int(totals or 0)


@dataclass
class _DumpReader:
    """Parses and deletes the child's dumps as they complete (dump N is whole once N+1
    exists, or once the child has exited)."""

    directory: Path
    counts: dict[int, int] = field(default_factory=dict)

    def collect(self, *, final: bool) -> None:
        numbered = sorted(
            (int(m.group(1)), p)
            for p in self.directory.iterdir()
            if (m := _DUMP_NAME.match(p.name)) is not None
        )
        if not final:
            numbered = numbered[:-1]
        for _, path in numbered:
            segment, ir = _read_dump(path)
            path.unlink()
            if segment is None:
                continue  # not one of ours (callgrind's own dumps: none with these options)
            if segment in self.counts:
                raise MeasurementError(f"segment {segment} dumped twice")
            self.counts[segment] = ir


@dataclass(frozen=True)
class HarnessCost:
    """The instructions of an empty marked segment: what every figure has subtracted."""

    median: float
    minimum: int
    maximum: int
    segments: int


@dataclass(frozen=True)
class Run:
    """One callgrind run: the child's segments in order and each one's raw ``Ir``."""

    segments: tuple[dict[str, Any], ...]
    instructions: NDArray[np.int64]
    """Raw instructions per segment, indexed as ``segments``."""
    wall_s: float
    command: tuple[str, ...]
    valgrind_version: str

    def of_kind(self, kind: str) -> list[int]:
        """Indices of the segments of one kind (``step``, ``harness``, ``loop``, ``empty``)."""
        return [i for i, s in enumerate(self.segments) if s["kind"] == kind]

    @property
    def harness(self) -> HarnessCost:
        """The empty segments' cost (warm-ups excluded)."""
        raw = self.instructions[self.of_kind("harness")]
        if raw.size == 0:
            raise MeasurementError("no harness segment was measured")
        return HarnessCost(float(np.median(raw)), int(raw.min()), int(raw.max()), int(raw.size))

    def net(self, indices: Sequence[int]) -> NDArray[np.float64]:
        """Instructions of those segments with the harness median subtracted."""
        return self.instructions[list(indices)].astype(np.float64) - self.harness.median


def _run_child(job: dict[str, Any], *, progress: bool = False, script: Path | None = None) -> Run:
    """Run ``script --child JOB`` (default: this file) under callgrind and read its dumps."""
    script = Path(__file__) if script is None else script
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        raise MeasurementError("valgrind not found on PATH (Debian: apt-get install valgrind)")
    version = subprocess.run(
        [valgrind, "--version"], capture_output=True, text=True, check=False
    ).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="ihmpc-callgrind-") as name:
        tmp = Path(name)
        dumps = tmp / "dumps"
        dumps.mkdir()
        log = tmp / "valgrind.log"
        job_file = tmp / "job.json"
        manifest = tmp / "segments.json"
        job = {**job, "library": str(build_marker(tmp)), "manifest": str(manifest)}
        job_file.write_text(json.dumps(job))
        options = (
            "--tool=callgrind",
            "--instr-atstart=no",
            "--collect-atstart=no",
            "--dump-instr=no",
            "--dump-line=no",
        )
        command = (
            valgrind,
            *options,
            f"--log-file={log}",
            f"--callgrind-out-file={dumps / 'callgrind.out'}",
            sys.executable,
            str(script.resolve()),
            "--child",
            str(job_file),
        )
        env = {
            **os.environ,
            "OPENBLAS_NUM_THREADS": "1",
            "OMP_NUM_THREADS": "1",
            "PYTHONHASHSEED": "0",
        }
        reader = _DumpReader(dumps)
        start = time.monotonic()
        shown = start
        process = subprocess.Popen(command, env=env)
        try:
            while True:
                try:
                    process.wait(timeout=0.25)
                    break
                except subprocess.TimeoutExpired:
                    reader.collect(final=False)
                if progress and time.monotonic() - shown > 30.0:
                    shown = time.monotonic()
                    print(
                        f"  … {len(reader.counts)} segments in {shown - start:.0f} s",
                        file=sys.stderr,
                    )
        finally:
            if process.poll() is None:  # interrupted: end the child we started
                process.kill()
                process.wait()
        wall = time.monotonic() - start
        reader.collect(final=True)
        if process.returncode != 0 or not manifest.exists():
            tail = log.read_text(errors="replace").splitlines()[-15:] if log.exists() else []
            raise MeasurementError(
                f"the callgrind run exited {process.returncode}; valgrind's log ends:\n"
                + "\n".join(tail)
            )
        segments = tuple(json.loads(manifest.read_text()))
    missing = [s["id"] for s in segments if s["id"] not in reader.counts]
    extra = sorted(set(reader.counts) - {s["id"] for s in segments})
    if missing or extra:
        raise MeasurementError(
            f"dumps and segments differ: missing {missing[:5]}, extra {extra[:5]}"
        )
    raw = np.array([reader.counts[s["id"]] for s in segments], dtype=np.int64)
    shown_command = (valgrind, *options, sys.executable, str(script), "--child", "JOB")
    return Run(segments, raw, wall, shown_command, version)


def measure_loops(
    loops: Iterable[int], *, repeats: int = 3, empty: int = 20, between: int = 5000
) -> Run:
    """Callgrind counts of the known workload (:func:`_loop`) and of empty segments.

    The harness check: each ``k`` in ``loops`` run ``repeats`` times, then ``empty`` segments
    marked like the harness, measured after it (kind ``empty``), each after ``between`` turns
    of the loop run unmarked (which must not count).
    """
    job = {
        "kind": "loops",
        "loops": [int(k) for k in loops],
        "repeats": repeats,
        "empty": empty,
        "between": between,
    }
    return _run_child(job)


@dataclass(frozen=True)
class ScenarioInstructions:
    """Instructions per ``Controller.step`` of one scenario, harness subtracted."""

    name: str
    instructions: NDArray[np.float64]
    iterations: NDArray[np.int64]
    refinements: NDArray[np.int64]
    """Certificate refinements of the returned solution; −1: no certificate (fallback)."""
    statuses: dict[str, int]

    def mask(self, path: str) -> NDArray[np.bool_]:
        """The ticks of one of :data:`PATHS`."""
        masks = {
            "all": np.ones(self.iterations.size, dtype=bool),
            "1 iteration": self.iterations == 1,
            "2+ iterations": self.iterations >= 2,
            "refined certificate": self.refinements > 0,
            "no new plan": self.iterations == 0,
        }
        selected: NDArray[np.bool_] = masks[path]
        return selected

    def figures(self, path: str = "all") -> dict[str, float | int | None]:
        """``ticks``, ``mean``, ``p50``, ``p99``, ``max`` instructions of a path's ticks."""
        values = self.instructions[self.mask(path)]
        if values.size == 0:
            return {"ticks": 0, "mean": None, "p50": None, "p99": None, "max": None}
        return {
            "ticks": int(values.size),
            "mean": float(values.mean()),
            "p50": float(np.percentile(values, 50)),
            "p99": float(np.percentile(values, 99)),
            "max": float(values.max()),
        }


def measure_scenarios(
    config: Path | None = None,
    scenarios: Sequence[str] = SCENARIOS,
    ticks: int = DEFAULT_TICKS,
    *,
    progress: bool = False,
) -> tuple[Run, dict[str, ScenarioInstructions]]:
    """Count the bench's ticks under callgrind.

    Parameters
    ----------
    config
        Vehicle file (``ihmpc bench mpc --config``); None: the shipped one.
    scenarios
        Among :data:`SCENARIOS`.
    ticks
        The first ``ticks`` ticks of each scenario; 0: all of them.
    """
    _check_arguments(scenarios, ticks)
    path = _config_path(config)
    controller_config(path)  # a bad file fails here, before valgrind starts
    job = {"kind": "scenarios", "config": str(path), "scenarios": list(scenarios), "ticks": ticks}
    run = _run_child(job, progress=progress)
    out: dict[str, ScenarioInstructions] = {}
    for name in scenarios:
        steps = [i for i in run.of_kind("step") if run.segments[i]["scenario"] == name]
        entries = [run.segments[i] for i in steps]
        statuses: dict[str, int] = {}
        for e in entries:
            statuses[e["status"]] = statuses.get(e["status"], 0) + 1
        out[name] = ScenarioInstructions(
            name,
            run.net(steps),
            np.array([e["iterations"] for e in entries], dtype=np.int64),
            np.array(
                [-1 if e["refinements"] is None else e["refinements"] for e in entries],
                dtype=np.int64,
            ),
            statuses,
        )
    return run, out


def _check_arguments(scenarios: Sequence[str], ticks: int) -> None:
    unknown = sorted(set(scenarios) - set(SCENARIOS))
    if unknown or not scenarios:
        raise ValueError(f"scenarios: expected some of {', '.join(SCENARIOS)}, got {unknown}")
    if ticks < 0:
        raise ValueError(f"ticks: must be ≥ 0, got {ticks}")


def _config_path(config: Path | None) -> Path:
    if config is not None:
        return Path(config).resolve()
    _import_project()
    from configs.files import vehicle_config_path

    return Path(vehicle_config_path())


# --- the command ----------------------------------------------------------------------------


def _count(value: float | int | None) -> str:
    return "—" if value is None else f"{value:,.0f}"


def _report(
    run: Run, results: dict[str, ScenarioInstructions], header: str, command: str
) -> list[str]:
    h = run.harness
    lines = [
        header,
        f"harness subtracted: {h.median:,.0f} instructions (median of {h.segments} empty"
        f" segments, {h.minimum:,}–{h.maximum:,})",
        f"{'scenario':<16}{'path':<21}{'ticks':>7}{'mean':>12}{'p50':>12}{'p99':>12}{'max':>12}",
    ]
    for name, result in results.items():
        for path in PATHS:
            f = result.figures(path)
            lines.append(
                f"{name if path == 'all' else '':<16}{path:<21}{f['ticks']:>7}"
                + "".join(f"{_count(f[k]):>12}" for k in ("mean", "p50", "p99", "max"))
            )
        lines.append(f"{'':<16}statuses {result.statuses}")
    return lines + run_footer(run, command)


def run_footer(run: Run, command: str) -> list[str]:
    """The report's last lines: the command, callgrind's, the wall time."""
    return [
        f"command: {command}",
        f"callgrind: {shlex.join(run.command)}",
        f"wall time: {run.wall_s:.0f} s under callgrind ({run.valgrind_version})",
    ]


def run_metadata(run: Run, command: str) -> dict[str, Any]:
    """The ``--json`` fields every callgrind run has."""
    return {
        "command": command,
        "callgrind_command": list(run.command),
        "valgrind": run.valgrind_version,
        "wall_s": run.wall_s,
    }


def command_line(
    doc: str | None,
    argv: Sequence[str] | None,
    *,
    config_help: str,
    ticks_default: int,
    ticks_help: str,
) -> tuple[argparse.Namespace, list[str], str]:
    """The scripts' shared options parsed: ``(args, scenarios, the command as run)``."""
    parser = argparse.ArgumentParser(description=(doc or "").splitlines()[0])
    parser.add_argument("--config", type=Path, default=None, help=config_help)
    parser.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated")
    parser.add_argument("--ticks", type=int, default=ticks_default, help=ticks_help)
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    command = shlex.join(getattr(sys, "orig_argv", sys.argv) if argv is None else list(argv))
    return args, scenarios, command


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    args, scenarios, command = command_line(
        __doc__,
        argv,
        config_help="vehicle TOML (bench's)",
        ticks_default=DEFAULT_TICKS,
        ticks_help="first N ticks a scenario; 0: all",
    )
    if args.child is not None:
        return _child(args.child)
    try:
        _check_arguments(scenarios, args.ticks)
        path = _config_path(args.config)
        cfg = controller_config(path)
        _import_project()
        from ihmpc.bench import bench_vehicle

        model, _ = bench_vehicle(path)
        print(f"callgrind: {', '.join(scenarios)}, ticks {args.ticks or 'all'} …", file=sys.stderr)
        run, results = measure_scenarios(path, scenarios, args.ticks, progress=True)
    except (MeasurementError, ValueError) as exc:  # ConfigError is a ValueError
        print(f"instructions: {exc}", file=sys.stderr)
        return 2
    header = (
        f"instructions per Controller.step — {path.name} ({type(model).__name__}), backend"
        f" {cfg.backend}, MAXITER {cfg.max_iterations}, s = {cfg.basis_size},"
        f" λ = {cfg.decay_per_s} 1/s; callgrind Ir, harness subtracted"
    )
    print("\n".join(_report(run, results, header, command)))
    if args.json is not None:
        h = run.harness
        out = {
            "config": str(path),
            "vehicle": type(model).__name__,
            "backend": cfg.backend,
            "max_iterations": cfg.max_iterations,
            "ticks_limit": args.ticks,
            **run_metadata(run, command),
            "harness": {
                "median": h.median,
                "min": h.minimum,
                "max": h.maximum,
                "segments": h.segments,
            },
            "scenarios": {
                name: {
                    "paths": {p: r.figures(p) for p in PATHS},
                    "statuses": r.statuses,
                    "instructions": [round(float(v)) for v in r.instructions],
                    "iterations": r.iterations.tolist(),
                    "refinements": r.refinements.tolist(),
                }
                for name, r in results.items()
            },
        }
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
