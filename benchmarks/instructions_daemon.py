"""Instructions retired per full daemon tick, counted by callgrind: the daemon's budget.

The controller mode (``instructions.py``) counts ``Controller.step`` alone. This script counts
everything ``ihmpcd`` does per tick, in-process over the frames of a recorded flight
(``daemon_ticks.py``): decode (the read callback: framing, CRC, the state estimator, the .tlog
record) → tick (supervisor, controller, actuator map) → encode (the setpoint frames and their
write) → record (the tick-log row). Each tick is cut in three by the controller's step, so the
report gives the full tick, the controller's part and the daemon's own share (the tick minus
``Controller.step``), each harness-subtracted, mean, p50, p99 and max per scenario.

Usage (from the repository root)::

    .venv/bin/python benchmarks/instructions_daemon.py [--config FILE]
        [--scenarios hover,setpoint_shift,goto] [--ticks N] [--json OUT]

Each scenario is first flown with ``ihmpc fly --lockstep`` (seed 0; ~5 s each, natively) and
its ``.tlog`` replayed; ``goto`` is ``benchmarks/scenarios/goto.toml``, the bench's first
``goto`` step (hover to the set-point box's corner), as no daemon flight of the bench's whole
``goto`` exists. The ticks before OFFBOARD engaged are replayed unmeasured (and
uninstrumented: they warm the interpreter up); ``--ticks N`` measures the first N scenario ticks
(default: all, 500, 500 and 800; ~2.5 min here, ~2 of them goto's controller under callgrind).
The flights are made by the daemon under test: its stream requests decide which frames a tick
carries (docs/performance.md).

How it counts: as ``instructions.py`` (its module docstring), with its markers and its parent
(the child re-runs under valgrind, collection off outside the marked segments, gc frozen,
one BLAS thread, the controller's time budget off), and:

* **A tick is three segments**: from the read callback to the controller's step (``before``),
  the step (``step``), from its return to the tick-log commit (``after``), cut by
  ``CALLGRIND_DUMP_STATS_AT`` with collection on (:meth:`instructions.Marker.split`), so the
  three partition the tick. A tick without a step (HOLD, WAIT_*) is one segment (``whole``).
* **The harness**: empty ticks through the same marked path (``open``, a call, ``split``,
  a call, ``split``, a call, ``close``; and ``open``, a call, ``close``), 30 each after 10
  warm-ups; each part's median is subtracted from that part.
* **Between ticks, unmarked**: the recorder's hand-off every 20 ticks, and a wait for its
  writer thread (callgrind counts every thread, and the thread's work is not the tick's).
"""

from __future__ import annotations

import contextlib
import gc
import json
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import daemon_ticks  # noqa: E402  (beside this file, as instructions.py)
import instructions  # noqa: E402
from instructions import HARNESS_SEGMENTS, HARNESS_WARMUP, Marker, MeasurementError, Run  # noqa: E402

SCENARIOS = ("hover", "setpoint_shift", "goto")
PARTS = ("before", "step", "after", "whole")
FIGURES = ("tick", "daemon", "controller")
"""Per tick: the full tick, the daemon's own share (tick − step), the controller's step."""

__all__ = ["DaemonTicks", "MeasurementError", "measure_daemon"]


# --- the child: runs under callgrind --------------------------------------------------------


def _nothing(*_args: Any, **_kwargs: Any) -> None:
    """An empty part."""


def _split_step(marker: Marker, scenario: str, step: Callable[..., Any]) -> Callable[..., Any]:
    """``step`` as its own segment, between the open ``<prefix>before`` segment and a new
    ``<prefix>after`` one (``prefix``: ``""``, ``harness-`` or ``warmup-``)."""

    def marked(*args: Any, **kwargs: Any) -> Any:
        tick = marker.segments[-1]
        prefix = tick["kind"][: -len("before")]
        marker.split({"kind": f"{prefix}step", "scenario": scenario, "tick": tick["tick"]})
        try:
            return step(*args, **kwargs)
        finally:
            marker.split({"kind": f"{prefix}after", "scenario": scenario, "tick": tick["tick"]})

    return marked


def _harness(marker: Marker, scenario: str) -> None:
    """Empty ticks through the marked path, split and whole, after discarded warm-ups."""
    split = _split_step(marker, scenario, _nothing)
    for k in range(HARNESS_WARMUP + HARNESS_SEGMENTS):
        kind = "warmup" if k < HARNESS_WARMUP else "harness"
        marker.open({"kind": f"{kind}-before", "scenario": scenario, "tick": -1})
        _nothing(split())
        marker.close()
        marker.open({"kind": f"{kind}-whole", "scenario": scenario, "tick": -1})
        _nothing(_nothing())
        marker.close()


def _child_daemon(marker: Marker, job: dict[str, Any]) -> None:
    limit: int | None = int(job["ticks"]) or None
    flush = daemon_ticks.FLUSH_TICKS
    with contextlib.ExitStack() as stack:
        rigs: dict[str, tuple[Any, list[Any]]] = {}
        for name, log_dir in job["recordings"].items():
            out = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ihmpc-rig-")))
            rig = daemon_ticks.DaemonRig(Path(job["config"]), out)
            stack.callback(rig.close)
            rigs[name] = (rig, daemon_ticks.load_ticks(Path(log_dir)))
        # As ihmpcd with [realtime] gc_freeze = true (its default, daemon/realtime.py).
        gc.collect()
        gc.freeze()
        gc.disable()
        for name, (rig, ticks) in rigs.items():
            warm = [t for t in ticks if t.scenario_t_s < 0.0]
            run = [t for t in ticks if t.scenario_t_s >= 0.0][:limit]
            for k, item in enumerate(warm):  # uninstrumented: to ACTIVE, the interpreter warm
                rig.tick(item)
                if k % flush == flush - 1:
                    rig.flush()
            rig.flush()
            ctrl = rig.controller
            ctrl.step = _split_step(marker, name, ctrl.step)
            marker.instrument(True)
            try:
                _harness(marker, name)
                for k, item in enumerate(run):
                    entry = {"kind": "before", "scenario": name, "tick": k}
                    marker.open(entry)
                    rig.tick(item)
                    marker.close()
                    if marker.segments[-1] is entry:  # no step: the tick is one segment
                        entry["kind"] = "whole"
                    row = rig.last_row()
                    entry.update(
                        t_s=item.scenario_t_s,
                        frames=item.frames,
                        mode=rig.daemon.supervisor.mode.name,
                        iterations=int(row["iterations"]),
                        sent=bool(row["sent"]),
                    )
                    if k % flush == flush - 1:
                        rig.flush()
            finally:
                marker.instrument(False)
                del ctrl.step  # the method again


def _child(job_file: Path) -> int:
    job = json.loads(job_file.read_text())
    marker = Marker(Path(job["library"]))
    if not marker.on_valgrind:
        print("instructions_daemon.py --child runs under valgrind only", file=sys.stderr)
        return 2
    _child_daemon(marker, job)
    Path(job["manifest"]).write_text(json.dumps(marker.segments))
    return 0


# --- the parent -----------------------------------------------------------------------------


@dataclass(frozen=True)
class DaemonTicks:
    """Instructions per daemon tick of one scenario, harness subtracted.

    Attributes
    ----------
    name : str
        Scenario.
    tick, daemon, controller : ndarray (n,)
        Per tick: the full tick; the daemon's own share (the tick minus the step); the
        controller's step (0 for a tick without one).
    stepped : ndarray of bool (n,)
        The tick called ``Controller.step``.
    modes : list of str
        The supervisor's mode after each tick.
    frames : ndarray (n,)
        Frames received in the tick.
    harness : dict
        The median subtracted from each part, instructions.
    """

    name: str
    tick: NDArray[np.float64]
    daemon: NDArray[np.float64]
    controller: NDArray[np.float64]
    stepped: NDArray[np.bool_]
    modes: list[str]
    frames: NDArray[np.int64]
    harness: dict[str, float]

    def figures(self, which: str = "tick") -> dict[str, float | int | None]:
        """``ticks``, ``mean``, ``p50``, ``p99``, ``max`` of one of :data:`FIGURES` (the
        controller's over the ticks with a step)."""
        values: NDArray[np.float64] = getattr(self, which)
        if which == "controller":
            values = values[self.stepped]
        if values.size == 0:
            return {"ticks": 0, "mean": None, "p50": None, "p99": None, "max": None}
        return {
            "ticks": int(values.size),
            "mean": float(values.mean()),
            "p50": float(np.percentile(values, 50)),
            "p99": float(np.percentile(values, 99)),
            "max": float(values.max()),
        }


def _harness_medians(run: Run, scenario: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for part in PARTS:
        raw = [
            int(run.instructions[s["id"]])
            for s in run.segments
            if s["scenario"] == scenario and s["kind"] == f"harness-{part}"
        ]
        if not raw:
            raise MeasurementError(f"{scenario}: no harness segment for the {part!r} part")
        out[part] = float(np.median(raw))
    return out


def _ticks(run: Run, scenario: str) -> DaemonTicks:
    """Group a scenario's segments by tick, checking that they come in order: ticks 0, 1, 2, …,
    each either ``whole`` or ``before``, ``step``, ``after`` in a row."""
    harness = _harness_medians(run, scenario)
    sequence = [s for s in run.segments if s["scenario"] == scenario and s["kind"] in PARTS]
    ticks: list[dict[str, float]] = []
    heads: list[dict[str, Any]] = []
    i = 0
    while i < len(sequence):
        head = sequence[i]
        shape = ("whole",) if head["kind"] == "whole" else ("before", "step", "after")
        parts = sequence[i : i + len(shape)]
        got = tuple(p["kind"] for p in parts)
        if got != shape or any(p["tick"] != len(ticks) for p in parts):
            where = [(p["tick"], p["kind"]) for p in parts]
            raise MeasurementError(f"{scenario}: tick {len(ticks)} expected {shape}, got {where}")
        ticks.append(
            {p["kind"]: float(run.instructions[p["id"]]) - harness[p["kind"]] for p in parts}
        )
        heads.append(head)
        i += len(shape)
    tick = np.array([sum(t.values()) for t in ticks])
    controller = np.array([t.get("step", 0.0) for t in ticks])
    return DaemonTicks(
        scenario,
        tick,
        tick - controller,
        controller,
        np.array(["step" in t for t in ticks], dtype=bool),
        [str(h.get("mode")) for h in heads],
        np.array([int(h.get("frames", 0)) for h in heads], dtype=np.int64),
        harness,
    )


def measure_daemon(
    config: Path | None = None,
    scenarios: Sequence[str] = SCENARIOS,
    ticks: int = 0,
    *,
    recordings: dict[str, Path] | None = None,
    progress: bool = False,
) -> tuple[Run, dict[str, DaemonTicks]]:
    """Record (unless ``recordings`` are given) and count the daemon's ticks under callgrind.

    Parameters
    ----------
    config
        Vehicle and daemon file; None: the shipped one.
    scenarios
        Among :data:`SCENARIOS`.
    ticks
        The first ``ticks`` scenario ticks of each; 0: all of them.
    recordings
        Scenario → an ``ihmpc fly --lockstep`` log folder to replay instead of flying anew.
    """
    unknown = sorted(set(scenarios) - set(SCENARIOS))
    if unknown or not scenarios:
        raise ValueError(f"scenarios: expected some of {', '.join(SCENARIOS)}, got {unknown}")
    if ticks < 0:
        raise ValueError(f"ticks: must be ≥ 0, got {ticks}")
    path = instructions._config_path(config)
    with contextlib.ExitStack() as stack:
        folders: dict[str, str] = {}
        for name in scenarios:
            given = (recordings or {}).get(name)
            if given is None:
                if progress:
                    print(f"recording {name} (ihmpc fly --lockstep) …", file=sys.stderr)
                given = stack.enter_context(daemon_ticks.recorded(name, path))
            folders[name] = str(Path(given).resolve())
        job = {"kind": "daemon", "config": str(path), "recordings": folders, "ticks": ticks}
        run = instructions._run_child(job, progress=progress, script=Path(__file__))
    return run, {name: _ticks(run, name) for name in scenarios}


def _report(run: Run, results: dict[str, DaemonTicks], header: str, command: str) -> list[str]:
    count = instructions._count
    lines = [
        header,
        f"{'scenario':<16}{'figure':<12}{'ticks':>7}{'mean':>12}{'p50':>12}{'p99':>12}{'max':>12}",
    ]
    for name, result in results.items():
        for which in FIGURES:
            f = result.figures(which)
            lines.append(
                f"{name if which == 'tick' else '':<16}{which:<12}{f['ticks']:>7}"
                + "".join(f"{count(f[k]):>12}" for k in ("mean", "p50", "p99", "max"))
            )
        modes = {m: result.modes.count(m) for m in sorted(set(result.modes))}
        h = ", ".join(f"{p} {v:,.0f}" for p, v in result.harness.items())
        lines.append(f"{'':<16}modes {modes}; frames/tick {result.frames.mean():.2f}")
        lines.append(f"{'':<16}harness subtracted per part: {h}")
    return lines + instructions.run_footer(run, command)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    args, scenarios, command = instructions.command_line(
        __doc__,
        argv,
        config_help="vehicle and daemon TOML",
        ticks_default=0,
        ticks_help="first N scenario ticks; 0: all",
    )
    if args.child is not None:
        return _child(args.child)
    try:
        run, results = measure_daemon(args.config, scenarios, args.ticks, progress=True)
    except (MeasurementError, ValueError) as exc:  # ConfigError is a ValueError
        print(f"instructions_daemon: {exc}", file=sys.stderr)
        return 2
    path = instructions._config_path(args.config)
    header = f"instructions per daemon tick — {path.name}; callgrind Ir, harness subtracted"
    print("\n".join(_report(run, results, header, command)))
    if args.json is not None:
        out = {
            "config": str(path),
            "ticks_limit": args.ticks,
            **instructions.run_metadata(run, command),
            "scenarios": {
                name: {
                    "figures": {w: r.figures(w) for w in FIGURES},
                    "harness": r.harness,
                    "modes": r.modes,
                    "tick": [round(float(v)) for v in r.tick],
                    "controller": [round(float(v)) for v in r.controller],
                    "frames": r.frames.tolist(),
                }
                for name, r in results.items()
            },
        }
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
