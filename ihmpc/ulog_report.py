"""The report of a replayed PX4 flight log: what ``ihmpcd`` made of a real flight's states.

``ihmpc fly --ulog FLIGHT.ulg`` (and ``ihmpc replay FLIGHT.ulg``) leave a log folder with the
daemon's tick log and events file and the SITL's ``ulog_events.csv``; :func:`report` reads them
with the flight itself (:func:`sitl.ulog_player.load_for_replay`, the same reading the player
made) into a :class:`UlogReport`:

* the flight: PX4 version, topics used, states, the log's gaps, estimator resets and the
  logger's dropouts;
* the ticks: how many in each supervisor mode, the solution statuses, the certified fraction
  (of the ticks that solved, and of all), solve/compute/latency p50/p99/max;
* every supervisor transition on the log's clock, with the daemon's reason and its cause in
  the log: a transition inside a state gap (or at most :data:`CAUSE_WINDOW_S` after one) is the
  gap's (``state gap 161 ms`` / ``log silent`` / ``logger dropout``), one at most 1 s after an
  estimator reset is the reset's; others are the controller's own (``daemon: <reason>``);
* the set-points (sent, accepted, refused) and the inputs the daemon would have commanded
  (after the final clamp: the Flying Platform's thrust vectors, a multirotor's rotor thrusts;
  min, mean, max per component over the ticks that sent one) with a SHA-256 of them, so two
  replays of one log can be compared at a glance.

The log's clock: in lockstep the daemon's clock is the replay's (``daemon.scheduler.SimClock``)
and its first tick is the first state's, so a tick at ``t_s`` is at log time
``t_0 + (t_s − t_s[0])``; in real time this holds to within the link's latency.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ihmpc.flightlog import find_one
from ihmpc.metrics import Percentiles

CAUSE_WINDOW_S = 0.5
"""A transition this long after a gap ends is still the gap's (the plan's recovery), s."""
RESET_WINDOW_S = 1.0
"""A transition this long after an estimator reset is the reset's, s."""
_MODES = ("WAIT_LINK", "WAIT_STATE", "ACTIVE", "HOLD", "FAILSAFE")
_INPUT_NAMES = tuple(f"T{i}{axis}_n" for i in (1, 2, 3) for axis in ("x", "y", "z"))


class UlogReportError(RuntimeError):
    """The folder is not a replay's (no tick log, no flight.json with a ULog)."""


@dataclass(frozen=True)
class ReplayTransition:
    """One supervisor transition of the replay.

    Attributes
    ----------
    log_time_s : float
        On the log's clock, s.
    old, new : str
        Supervisor modes.
    reason : str
        The daemon's reason.
    cause : str
        What in the log caused it (module docstring).
    """

    log_time_s: float
    old: str
    new: str
    reason: str
    cause: str
    cause_kind: str = "daemon"
    """``state gap``, ``log silent``, ``logger dropout``, ``estimator reset``, ``end of states``
    or ``daemon``."""


@dataclass(frozen=True)
class UlogReport:
    """A replay's figures (see the module docstring)."""

    log: str
    px4_version: str
    sources: dict[str, str]
    states: int
    state_span_s: tuple[float, float]
    log_span_s: tuple[float, float]
    gaps: list[dict[str, Any]]
    resets: list[dict[str, Any]]
    dropouts: list[dict[str, Any]]
    lockstep: bool
    wall_s: float
    ticks: int
    ticks_by_mode: dict[str, int]
    statuses: dict[str, int]
    certified_of_solved: float
    certified_of_all: float
    solve_ms: Percentiles
    compute_ms: Percentiles
    latency_ms: Percentiles
    transitions: list[ReplayTransition]
    setpoints: dict[str, int]
    inputs: dict[str, dict[str, float | None]]
    inputs_sha256: str
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict (NaN as None)."""

        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v)

        return {
            "log": self.log,
            "px4_version": self.px4_version,
            "sources": self.sources,
            "states": self.states,
            "state_span_s": list(self.state_span_s),
            "log_span_s": list(self.log_span_s),
            "gaps": self.gaps,
            "resets": self.resets,
            "dropouts": self.dropouts,
            "lockstep": self.lockstep,
            "wall_s": num(self.wall_s),
            "ticks": self.ticks,
            "ticks_by_mode": self.ticks_by_mode,
            "statuses": self.statuses,
            "certified_of_solved": num(self.certified_of_solved),
            "certified_of_all": num(self.certified_of_all),
            "solve_ms": self.solve_ms.to_json(),
            "compute_ms": self.compute_ms.to_json(),
            "latency_ms": self.latency_ms.to_json(),
            "transitions": [t.__dict__ for t in self.transitions],
            "setpoints": self.setpoints,
            "inputs": self.inputs,
            "inputs_sha256": self.inputs_sha256,
            "notes": self.notes,
        }


def _events(path: Path | None) -> list[dict[str, Any]]:
    """The daemon's events file (JSON lines; a bad line is skipped)."""
    if path is None or not path.exists():
        return []
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            item = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(item, dict) and isinstance(item.get("t_s"), (int, float)):
            out.append(item)
    return out


def _player_setpoints(folder: Path) -> int:
    path = folder / "sitl.log"
    if not path.exists():
        return -1
    for line in reversed(path.read_text(encoding="utf-8", errors="replace").splitlines()):
        if " setpoints " in line and "replayed" in line:
            return int(line.split(" setpoints ", 1)[1].split()[0])
    return -1


def _cause(t_log_us: int, flight: Any, reason: str) -> tuple[str, str]:
    """What in the log explains a transition at ``t_log_us`` (module docstring), as (kind,
    text): a gap it lies in, else a reset just before it, else a gap that ended just before it,
    else the daemon."""

    def gap_cause(gap: Any) -> tuple[str, str]:
        ms = (gap.end_us - gap.start_us) * 1e-3
        what = {"state": "state gap", "silent": "log silent", "dropout": "logger dropout"}
        kind = what.get(gap.kind, gap.kind)
        return kind, f"{kind} {ms:.0f} ms at {gap.start_us * 1e-6:.3f} s"

    for gap in flight.gaps:
        if gap.start_us < t_log_us <= gap.end_us:
            return gap_cause(gap)
    for reset in flight.resets:
        if 0 <= t_log_us - reset.time_us <= round(RESET_WINDOW_S * 1e6):
            kinds = ", ".join(reset.kinds)
            return "estimator reset", f"estimator reset ({kinds}) at {reset.time_us * 1e-6:.3f} s"
    for gap in flight.gaps:
        if gap.end_us < t_log_us <= gap.end_us + round(CAUSE_WINDOW_S * 1e6):
            return gap_cause(gap)
    if t_log_us > int(flight.time_us[-1]):
        return "end of states", "end of the log's states"
    return "daemon", f"daemon: {reason}"


def _anchor(flight: Any, records: Any) -> tuple[int, float]:
    """A tick time and its log time: the first tick with a state, at the grid time whose
    streamed velocity and rates it holds (these are not shifted by ``--ulog-origin``).

    In lockstep that is the first grid time; in real time, whichever state the daemon saw
    first (it may have started after the stream).
    """
    from sitl.ulog_player import Resampled

    have = np.flatnonzero(np.isfinite(records["state"]).all(axis=1))
    if have.shape[0] == 0:
        return int(flight.time_us[0]), float(records["t_s"][0]) if len(records) else 0.0
    i = int(have[0])
    grid = Resampled(
        flight,
        period_s=0.01,
        gap_threshold_s=flight.gap_threshold_s,
        origin_shift_ned_m=np.zeros(3),
    )
    streamed = np.hstack((grid.velocity_ned_m_s, grid.rates_frd_rad_s)).astype(np.float32)
    seen = np.hstack((records["state"][i, 3:6], records["state"][i, 9:12])).astype(np.float32)
    k = int(np.argmin(np.abs(streamed - seen).sum(axis=1)))
    return int(grid.time_us[k]), float(records["t_s"][i])


def report(folder: Path) -> UlogReport:
    """The report of the replay in ``folder`` (an ``ihmpc fly --ulog`` log folder).

    Raises
    ------
    UlogReportError
        No tick log, or no ``flight.json`` naming a ULog.
    """
    from daemon.ticklog import EVENTS_SUFFIX, TickStatus, read_tick_log
    from sitl.ulog_player import load_for_replay

    meta_path = folder / "flight.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    if not meta.get("ulog"):
        raise UlogReportError(f"{folder}: not a replay of a ULog (no 'ulog' in flight.json)")
    tick_path = find_one(folder, "*.ihtl")
    if tick_path is None:
        raise UlogReportError(f"{folder}: no tick log (*.ihtl)")
    flight = load_for_replay(meta["ulog"])
    records = read_tick_log(tick_path).records
    events = _events(tick_path.with_suffix(EVENTS_SUFFIX))
    n = len(records)
    t0_us = int(flight.time_us[0])
    anchor_us, anchor_s = _anchor(flight, records)

    def log_us(t_s: float) -> int:
        return anchor_us + round((t_s - anchor_s) * 1e6)

    modes = records["mode"]
    by_mode = {name: int(np.sum(modes == i)) for i, name in enumerate(_MODES)}
    codes, counts = np.unique(records["status"], return_counts=True)
    statuses = {TickStatus(int(c)).name.lower(): int(k) for c, k in zip(codes, counts, strict=True)}
    solved = np.isin(records["status"], [int(s) for s in TickStatus if s.solved])
    certified = records["certified"] == 1
    sent = records["sent"] == 1
    u = np.ascontiguousarray(records["u"][sent], dtype="<f8")
    # The Flying Platform's 9 thrust vector components, or a multirotor's N rotor thrusts
    # (the tick log's other columns NaN).
    n_u = int(np.isfinite(u).all(axis=0).sum()) if len(u) else 9
    u = u[:, :n_u]
    names = _INPUT_NAMES if n_u == 9 else tuple(f"T{i + 1}_n" for i in range(n_u))
    inputs = {
        name: {
            "min": float(u[:, i].min()) if len(u) else None,
            "mean": float(u[:, i].mean()) if len(u) else None,
            "max": float(u[:, i].max()) if len(u) else None,
        }
        for i, name in enumerate(names)
    }
    transitions = []
    for e in events:
        if e.get("kind") != "transition":
            continue
        t_us, reason = log_us(float(e["t_s"])), str(e.get("reason", ""))
        kind, cause = _cause(t_us, flight, reason)
        transitions.append(
            ReplayTransition(t_us * 1e-6, str(e.get("old")), str(e.get("new")), reason, cause, kind)
        )
    kinds = [e.get("kind") for e in events]
    notes = list(flight.notes)
    if flight.end_us > int(flight.time_us[-1]) + 1_000_000:
        notes.append(
            f"the log's last timestamp ({flight.end_us * 1e-6:.1f} s) is"
            f" {(flight.end_us - int(flight.time_us[-1])) * 1e-6:.1f} s after its last state:"
            " nothing after the last state is replayed"
        )
    return UlogReport(
        log=str(meta["ulog"]),
        px4_version=flight.px4_version,
        sources=dict(flight.sources),
        states=flight.n_states,
        state_span_s=(t0_us * 1e-6, int(flight.time_us[-1]) * 1e-6),
        log_span_s=(flight.start_us * 1e-6, flight.end_us * 1e-6),
        gaps=[
            {
                "start_s": g.start_us * 1e-6,
                "duration_ms": (g.end_us - g.start_us) * 1e-3,
                "kind": g.kind,
            }
            for g in flight.gaps
        ],
        resets=[{"t_s": r.time_us * 1e-6, "kinds": list(r.kinds)} for r in flight.resets],
        dropouts=[
            {"t_s": t * 1e-6, "duration_ms": d}
            for t, (_, d) in zip(flight.dropout_times_us, flight.dropouts, strict=False)
        ],
        lockstep=bool(meta.get("lockstep", True)),
        wall_s=float(meta.get("wall_s", math.nan)),
        ticks=n,
        ticks_by_mode=by_mode,
        statuses=statuses,
        certified_of_solved=float(certified[solved].mean()) if solved.any() else math.nan,
        certified_of_all=float(certified.mean()) if n else math.nan,
        solve_ms=Percentiles.of(np.where(solved, records["solve_time_s"], np.nan), 1e3),
        compute_ms=Percentiles.of(np.where(sent, records["compute_s"], np.nan), 1e3),
        latency_ms=Percentiles.of(records["latency_s"], 1e3),
        transitions=transitions,
        setpoints={
            "sent": _player_setpoints(folder),
            "accepted_changes": kinds.count("setpoint"),
            "refused": kinds.count("setpoint_refused"),
        },
        inputs=inputs,
        inputs_sha256=hashlib.sha256(u.tobytes()).hexdigest(),
        notes=notes,
    )


MAX_PRINTED_TRANSITIONS = 30
"""Above this many, the terminal shows the first 20 and the last 5 (``--json`` has them all)."""


def _by_cause(transitions: list[ReplayTransition]) -> str:
    """`` (by cause: state gap 12, estimator reset 1, daemon 3)``, the kind of each cause."""
    counts: dict[str, int] = {}
    for t in transitions:
        counts[t.cause_kind] = counts.get(t.cause_kind, 0) + 1
    return " (by cause: " + ", ".join(f"{k} {n}" for k, n in counts.items()) + ")" if counts else ""


def _transition_lines(transitions: list[ReplayTransition]) -> list[str]:
    def line(t: ReplayTransition) -> str:
        return f"  {t.log_time_s:9.3f} s  {t.old} -> {t.new}: {t.reason}  [{t.cause}]"

    if len(transitions) <= MAX_PRINTED_TRANSITIONS:
        return [line(t) for t in transitions]
    hidden = len(transitions) - 25
    return [
        *(line(t) for t in transitions[:20]),
        f"  … {hidden} more (all of them in --json)",
        *(line(t) for t in transitions[-5:]),
    ]


def format_report(r: UlogReport) -> str:
    """The report for a terminal."""

    def pct(p: Percentiles) -> str:
        return " / ".join(
            "—" if not math.isfinite(v) else f"{v:.3f}" for v in (p.p50, p.p99, p.max)
        )

    topics = ", ".join(f"{k} {v}" for k, v in r.sources.items())
    gaps = ", ".join(
        f"{g['kind']} {g['duration_ms']:.0f} ms at {g['start_s']:.3f} s" for g in r.gaps
    )
    lines = [
        f"log                     {Path(r.log).name} (PX4 {r.px4_version})",
        f"topics                  {topics}",
        f"states                  {r.states} over {r.state_span_s[0]:.3f}–{r.state_span_s[1]:.3f} s"
        f" (log span {r.log_span_s[0]:.3f}–{r.log_span_s[1]:.3f} s)",
        f"gaps                    {len(r.gaps)}" + (f": {gaps}" if gaps else ""),
        f"estimator resets        {len(r.resets)}"
        + (": " + ", ".join(f"{x['t_s']:.3f} s ({'/'.join(x['kinds'])})" for x in r.resets)
           if r.resets else ""),
        f"logger dropouts         {len(r.dropouts)}"
        + (": " + ", ".join(f"{d['duration_ms']} ms at {d['t_s']:.3f} s" for d in r.dropouts)
           if r.dropouts else ""),
        f"replayed                {'lockstep' if r.lockstep else 'real time'} in {r.wall_s:.1f} s"
        " of wall time",
        f"ticks                   {r.ticks} ("
        + ", ".join(f"{k} {v}" for k, v in r.ticks_by_mode.items() if v) + ")",
        "statuses                " + ", ".join(f"{k} {v}" for k, v in r.statuses.items()),
        f"certified fraction      {r.certified_of_solved:.4f} of the solved ticks"
        f" ({r.certified_of_all:.4f} of all)",
        f"solve ms p50/p99/max    {pct(r.solve_ms)}",
        f"compute ms p50/p99/max  {pct(r.compute_ms)}",
        f"latency ms p50/p99/max  {pct(r.latency_ms)}",
        f"set-points              sent {r.setpoints['sent']}, accepted changes"
        f" {r.setpoints['accepted_changes']}, refused {r.setpoints['refused']}",
        f"transitions             {len(r.transitions)}" + _by_cause(r.transitions),
        *_transition_lines(r.transitions),
        "inputs (N, sent ticks)  min / mean / max",
        *(
            f"  {name:<8} {v['min']:9.3f} {v['mean']:9.3f} {v['max']:9.3f}"
            for name, v in r.inputs.items()
            if v["min"] is not None
        ),
        f"inputs sha256           {r.inputs_sha256[:16]}…",
        *(f"note                    {n}" for n in r.notes),
    ]  # fmt: skip
    return "\n".join(lines)


def read_replay_rows(folder: Path) -> list[dict[str, str]]:
    """The SITL's ``ulog_replay.csv`` rows (for tests and tools)."""
    with (folder / "ulog_replay.csv").open(newline="") as f:
        return list(csv.DictReader(f))
