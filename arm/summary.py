"""arm/check.sh's summary lines: what each step's log or JSON says, in one line.

Run on the host (python3, standard library only), never inside the emulated root::

    python3 arm/summary.py KIND LOG DIR    # one step's detail (DIR: the step's JSON files)
    python3 arm/summary.py line ARCH ROW   # a steps.tsv row as the summary line
    python3 arm/summary.py table ARCH TSV TOTAL_S

KIND is ``text`` (the log's last line), ``wheels``, ``venv``, ``pytest``, ``bench``, ``fly`` or
``callgrind``. tests/arm/test_summary.py checks the parsing on recorded output.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

_PYTEST_COUNTS = re.compile(
    r"(\d+) (passed|failed|skipped|errors?|xfailed|xpassed|deselected|warnings?)"
)
_PYTEST_TIME = re.compile(r" in ([\d.]+)s")


def last_line(text: str) -> str:
    """The last non-empty line."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else "(no output)"


def pytest_counts(text: str) -> dict[str, Any]:
    """pytest's closing line as counts: ``{"passed": 426, "skipped": 1, "seconds": 512.3}``."""
    for line in reversed(text.splitlines()):
        if _PYTEST_TIME.search(line) and _PYTEST_COUNTS.search(line):
            out: dict[str, Any] = {}
            for n, what in _PYTEST_COUNTS.findall(line):
                key = {"error": "errors", "warning": "warnings"}.get(what, what)
                out[key] = int(n)
            match = _PYTEST_TIME.search(line)
            assert match is not None
            out["seconds"] = float(match.group(1))
            return out
    return {}


def pytest_detail(text: str) -> str:
    counts = pytest_counts(text)
    if not counts:
        return "no pytest summary: " + last_line(text)
    parts = [f"{counts[k]} {k}" for k in ("passed", "failed", "errors", "skipped") if k in counts]
    failed = [
        line.split(" ", 1)[1].split(" - ")[0]
        for line in text.splitlines()
        if line.startswith(("FAILED ", "ERROR "))
    ]
    detail = ", ".join(parts) + f" in {counts['seconds']:.0f} s"
    if failed:
        detail += "; failed: " + " ".join(failed[:6]) + (" …" if len(failed) > 6 else "")
    return detail


def wheels_detail(text: str) -> str:
    """The wheels pip built (``Created wheel for x: filename=x.whl``) and those it took from
    the folder (``Processing /folder/x.whl``, ``File was already downloaded``)."""
    built = re.findall(r"Created wheel for \S+: filename=(\S+\.whl)", text)
    reused = re.findall(r"(?:Processing|already downloaded) \S*?([^/\s]+\.whl)", text)
    reused = [name for name in dict.fromkeys(reused) if name not in built]
    parts = []
    if built:
        parts.append("built " + ", ".join(dict.fromkeys(built)))
    if reused:
        parts.append("cached " + ", ".join(reused))
    return "; ".join(parts) if parts else last_line(text)


def venv_detail(text: str) -> str:
    """arm/versions.py's two last lines: the versions and the kernels."""
    lines = text.splitlines()
    kernels = [i for i, line in enumerate(lines) if line.startswith("kernels:")]
    if not kernels:
        return last_line(text)
    i = kernels[-1]
    return (lines[i - 1] + "; " if i > 0 and lines[i - 1].startswith("python ") else "") + lines[i]


def _ms(figures: dict[str, Any]) -> str:
    return f"p50 {figures['p50']:.3f} ms p99 {figures['p99']:.3f} ms max {figures['max']:.2f} ms"


def bench_detail(data: dict[str, Any]) -> str:
    parts = []
    for name in ("hover", "setpoint_shift", "goto"):
        s = data.get(name)
        if not s:
            continue
        parts.append(
            f"{name} {s['ticks']} ticks solve {_ms(s['solve_ms'])}, iterations"
            f" {s['iterations']['mean']:.2f}/{s['iterations']['max']},"
            f" certified {100 * s['certified_fraction']:.1f} %"
        )
    return f"{data.get('backend', '?')}: " + "; ".join(parts)


def fly_detail(data: dict[str, Any]) -> str:
    rms_mm = 1000 * data["rms_position_error_m"]
    max_mm = 1000 * data["max_position_error_m"]
    return (
        f"{data['scenario']} {data['ticks']} ticks (missed {data['missed_ticks']}),"
        f" certified {100 * data['certified_fraction']:.1f} %, rms position error"
        f" {rms_mm:.1f} mm, max {max_mm:.1f} mm, bound violation"
        f" {data['input_bound_violation']:g} N, solve {_ms(data['solve_ms'])}"
    )


def _count(value: float | None) -> str:
    if value is None:
        return "—"
    if value >= 1e6:
        return f"{value / 1e6:.2f} M"
    return f"{value / 1e3:.1f} k"


def callgrind_detail(data: dict[str, Any]) -> str:
    parts = []
    for name, s in data["scenarios"].items():
        f = s["paths"]["all"]
        parts.append(
            f"{name} {f['ticks']} ticks mean {_count(f['mean'])} p50 {_count(f['p50'])}"
            f" p99 {_count(f['p99'])} max {_count(f['max'])}"
        )
    h = data["harness"]["median"]
    return "instructions per Controller.step: " + "; ".join(parts) + f" (harness {h:,.0f})"


def detail(kind: str, log: Path, directory: Path) -> str:
    """One step's detail from its log (and, for bench, fly, callgrind, its JSON)."""
    text = log.read_text(errors="replace") if log.exists() else ""
    if kind in ("bench", "fly", "callgrind"):
        path = directory / f"{kind}.json"
        if not path.exists():
            return "no JSON: " + last_line(text)
        data = json.loads(path.read_text())
        return {"bench": bench_detail, "fly": fly_detail, "callgrind": callgrind_detail}[kind](data)
    parser = {"pytest": pytest_detail, "wheels": wheels_detail, "venv": venv_detail}.get(
        kind, last_line
    )
    return parser(text)


def line(arch: str, row: str) -> str:
    """``arm-check ARCH STEP ok 12.3 s (load 0.8): detail``."""
    name, status, seconds, load, what = row.rstrip("\n").split("\t", 4)
    return f"arm-check {arch} {name:<13}{status:<5}{float(seconds):>8.1f} s (load {load}): {what}"


def table(arch: str, rows: list[str], total_s: float) -> list[str]:
    lines = [f"arm-check {arch}: summary"]
    lines += [line(arch, row) for row in rows if row.strip()]
    failed = [row.split("\t")[0] for row in rows if row.strip() and row.split("\t")[1] != "ok"]
    verdict = "FAILED: " + ", ".join(failed) if failed else "all steps passed"
    lines.append(f"arm-check {arch}: {verdict}; {total_s:.0f} s in all")
    return lines


def main(argv: list[str]) -> int:
    if len(argv) == 4 and argv[0] == "table":
        rows = Path(argv[2]).read_text().splitlines() if Path(argv[2]).exists() else []
        print("\n".join(table(argv[1], rows, float(argv[3]))))
        return 0
    if len(argv) == 3 and argv[0] == "line":
        print(line(argv[1], argv[2]))
        return 0
    if len(argv) == 3:
        try:
            print(detail(argv[0], Path(argv[1]), Path(argv[2])))
        except (KeyError, ValueError, TypeError) as exc:  # a summary never fails the step
            print(f"({argv[0]}: could not read the figures: {exc!r})")
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
