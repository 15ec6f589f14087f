"""A campaign's results: the table, its summary, its plots, and two campaigns compared.

The table is one row per flight (:func:`ihmpc.campaign.columns`), written as Parquet with
pyarrow (the ``campaign`` extra) or as CSV without it (:func:`write_table`, read back by
:func:`read_table`). The summary (:func:`summarize`) gives, for each figure of
:data:`FIGURES`, how many flights have it and its p50, p90, p99 and worst value with the worst
flight; the flights that failed; and the worst flights by RMS position error with their seeds
and the command that re-flies each alone.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import shlex
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .campaign import PATH_COLUMNS, TIMING_COLUMNS

logger = logging.getLogger(__name__)

__all__ = [
    "FIGURES",
    "FigureStats",
    "compare_rows",
    "format_summary",
    "plot_distributions",
    "read_table",
    "summarize",
    "write_table",
]

TABLE_STEM = "flights"
WORST_COUNT = 5


@dataclass(frozen=True)
class Figure:
    """A column summarized: its label, and whether larger values are worse."""

    column: str
    label: str
    larger_is_worse: bool = True


FIGURES = (
    Figure("rms_position_error_m", "rms position error, m"),
    Figure("max_position_error_m", "max position error, m"),
    Figure("final_position_error_m", "final position error, m"),
    Figure("recovery_time_s", "recovery time, s"),
    Figure("input_bound_violation", "input bound violation, N"),
    Figure("plant_thrust_excess_n", "plant thrust excess, N"),
    Figure("certified_fraction", "certified fraction", larger_is_worse=False),
    Figure("ticks_without_plan", "ticks without a plan"),
    Figure("supervisor_transitions", "supervisor transitions"),
    Figure("hold_ticks", "ticks in HOLD"),
    Figure("failsafe_ticks", "ticks in FAILSAFE"),
)


# ------------------------------------------------------------------------------ the table
def write_table(rows: Sequence[dict[str, Any]], out: Path) -> Path:
    """``out/flights.parquet`` (pyarrow) or ``out/flights.csv`` (without it); the file."""
    if not rows:
        rows = []
    names = list(rows[0]) if rows else ["index"]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        path = out / f"{TABLE_STEM}.csv"
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=names)
            writer.writeheader()
            for row in rows:
                writer.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v)
                                 for k, v in row.items()})  # fmt: skip
        (out / f"{TABLE_STEM}.parquet").unlink(missing_ok=True)
        return path
    path = out / f"{TABLE_STEM}.parquet"
    table = pa.Table.from_pylist(list(rows)) if rows else pa.table({"index": pa.array([], "int64")})
    pq.write_table(table, path)
    (out / f"{TABLE_STEM}.csv").unlink(missing_ok=True)
    return path


def _csv_value(text: str) -> Any:
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def read_table(out: Path) -> list[dict[str, Any]]:
    """The rows of a campaign's table (its folder, or the table file itself)."""
    path = out
    if out.is_dir():
        parquet, csv_path = out / f"{TABLE_STEM}.parquet", out / f"{TABLE_STEM}.csv"
        path = parquet if parquet.exists() else csv_path
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        rows: list[dict[str, Any]] = pq.read_table(path).to_pylist()
        return rows
    with path.open(newline="") as f:
        return [{k: _csv_value(v) for k, v in row.items()} for row in csv.DictReader(f)]


def compare_rows(a: Sequence[dict[str, Any]], b: Sequence[dict[str, Any]]) -> list[str]:
    """How two campaigns' rows differ, flight by flight, in everything but the machine's
    timings and the folders' names (:data:`~ihmpc.campaign.TIMING_COLUMNS`,
    :data:`~ihmpc.campaign.PATH_COLUMNS`); empty if they are the same."""
    skip = {*TIMING_COLUMNS, *PATH_COLUMNS}
    by_a = {int(r["index"]): r for r in a}
    by_b = {int(r["index"]): r for r in b}
    out = []
    if set(by_a) != set(by_b):
        only_a, only_b = sorted(set(by_a) - set(by_b)), sorted(set(by_b) - set(by_a))
        out.append(f"flights only in the first: {only_a[:10]}, only in the second: {only_b[:10]}")
    for i in sorted(set(by_a) & set(by_b)):
        ra, rb = by_a[i], by_b[i]
        for key in sorted((set(ra) | set(rb)) - skip):
            va, vb = ra.get(key), rb.get(key)
            if not _same(va, vb):
                out.append(f"flight {i}: {key}: {va!r} != {vb!r}")
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


# ------------------------------------------------------------------------------ summary
@dataclass(frozen=True)
class FigureStats:
    """One figure over the flights that have it (None: no flight has it).

    ``missing`` counts the flown flights without a value (e.g. a recovery never reached);
    ``worst_index`` is the flight with the worst value.
    """

    label: str
    count: int
    missing: int
    p50: float | None
    p90: float | None
    p99: float | None
    worst: float | None
    worst_index: int | None

    def to_json(self) -> dict[str, Any]:
        """The statistics as a JSON object."""
        return dict(self.__dict__)


def _stats(rows: Sequence[dict[str, Any]], fig: Figure) -> FigureStats:
    pairs = [
        (int(r["index"]), float(r[fig.column]))
        for r in rows
        if r.get(fig.column) is not None and math.isfinite(float(r[fig.column]))
    ]
    missing = len(rows) - len(pairs)
    if not pairs:
        return FigureStats(fig.label, 0, missing, None, None, None, None, None)
    values = np.array([v for _, v in pairs])
    p50, p90, p99 = (float(x) for x in np.percentile(values, [50.0, 90.0, 99.0]))
    k = int(np.argmax(values) if fig.larger_is_worse else np.argmin(values))
    return FigureStats(fig.label, len(pairs), missing, p50, p90, p99, float(values[k]), pairs[k][0])


def summarize(
    rows: Sequence[dict[str, Any]], *, spec_path: str = "SPEC", out: Path | None = None
) -> dict[str, Any]:
    """The campaign's summary (``summary.json``): figures, failures, the worst flights (each
    with the command that re-flies it against this campaign's ``out`` folder)."""
    flown = [r for r in rows if not r.get("error")]
    where = "" if out is None else f" --out {shlex.quote(str(out))}"
    figures = {f.column: _stats(flown, f).to_json() for f in FIGURES}

    def rms(r: dict[str, Any]) -> float:
        v = r.get("rms_position_error_m")
        return -math.inf if v is None else float(v)

    ranked = sorted(flown, key=rms, reverse=True)
    worst = [
        {
            "index": r["index"],
            "scenario": r["scenario"],
            "noise_seed": r["noise_seed"],
            "rms_position_error_m": r.get("rms_position_error_m"),
            "recovery_time_s": r.get("recovery_time_s"),
            "reflight": f"ihmpc campaign {shlex.quote(spec_path)}{where} --reflight {r['index']}",
            "command": r.get("command"),
        }
        for r in ranked[:WORST_COUNT]
    ]
    scenarios = sorted({str(r["scenario"]) for r in rows})
    by_scenario = {
        s: _stats([r for r in flown if r["scenario"] == s], FIGURES[0]).to_json() for s in scenarios
    }
    return {
        "flights": len(rows),
        "flown": len(flown),
        "failed": [{"index": r["index"], "error": r["error"]} for r in rows if r.get("error")],
        "figures": figures,
        "rms_by_scenario": by_scenario,
        "worst_by_rms": worst,
    }


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as a text table."""

    def f(v: Any) -> str:
        return "—" if v is None else f"{v:.4g}"

    lines = [
        f"{summary['flown']} of {summary['flights']} flights flown,"
        f" {len(summary['failed'])} failed",
        "",
        f"{'figure':<26}{'flights':>8}{'no value':>9}{'p50':>10}{'p90':>10}{'p99':>10}"
        f"{'worst':>10}  worst flight",
    ]
    for s in summary["figures"].values():
        worst = "—" if s["worst_index"] is None else f"#{s['worst_index']}"
        lines.append(
            f"{s['label']:<26}{s['count']:>8}{s['missing']:>9}{f(s['p50']):>10}{f(s['p90']):>10}"
            f"{f(s['p99']):>10}{f(s['worst']):>10}  {worst}"
        )
    lines.append("")
    for name, s in summary["rms_by_scenario"].items():
        lines.append(
            f"rms position error, {name}: p50 {f(s['p50'])} m, worst {f(s['worst'])} m"
            + ("" if s["worst_index"] is None else f" (#{s['worst_index']})")
        )
    if summary["worst_by_rms"]:
        lines += ["", "worst flights by rms position error (re-fly one alone with the command):"]
        for w in summary["worst_by_rms"]:
            lines.append(
                f"  #{w['index']} {w['scenario']}, noise seed {w['noise_seed']}: rms"
                f" {f(w['rms_position_error_m'])} m, recovery {f(w['recovery_time_s'])} s:"
                f" {w['reflight']}"
            )
    for failed in summary["failed"][:10]:
        lines.append(f"failed: #{failed['index']}: {failed['error']}")
    return "\n".join(lines)


def write_summary(rows: Sequence[dict[str, Any]], out: Path, *, spec_path: str) -> str:
    """``summary.json`` and ``summary.txt`` in ``out``; the text."""
    summary = summarize(rows, spec_path=spec_path, out=out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    text = format_summary(summary)
    (out / "summary.txt").write_text(text + "\n")
    return text


# ------------------------------------------------------------------------------ plots
def plot_distributions(rows: Sequence[dict[str, Any]], path: Path) -> Path | None:
    """Histograms of the main figures, and RMS error against the mass scale, in one PNG;
    None without matplotlib (the ``plot`` extra)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    flown = [r for r in rows if not r.get("error")]
    panels = [FIGURES[0], FIGURES[1], FIGURES[3], FIGURES[2], FIGURES[6]]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5))
    scenarios = sorted({str(r["scenario"]) for r in flown})
    for ax, figure in zip(axes.flat, panels, strict=False):
        data = [
            [float(r[figure.column]) for r in flown
             if r["scenario"] == s and r.get(figure.column) is not None]
            for s in scenarios
        ]  # fmt: skip
        if any(data):
            ax.hist(data, bins=20, stacked=True, label=scenarios)
        missing = sum(1 for r in flown if r.get(figure.column) is None)
        ax.set_title(figure.label + (f" ({missing} without)" if missing else ""), fontsize=10)
        ax.set_ylabel("flights")
    ax = axes.flat[5]
    for s in scenarios:
        pts = [(r.get("p_mass_scale"), r.get("rms_position_error_m")) for r in flown
               if r["scenario"] == s and r.get("rms_position_error_m") is not None]  # fmt: skip
        if pts:
            ax.scatter(*zip(*pts, strict=True), s=10, label=s)
    ax.set_xlabel("mass scale (plant / model)")
    ax.set_ylabel("rms position error, m")
    ax.set_title("rms position error against the mass", fontsize=10)
    if axes.flat[0].get_legend_handles_labels()[0]:
        axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"{len(flown)} flights", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
