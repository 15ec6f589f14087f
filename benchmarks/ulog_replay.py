"""How fast a long PX4 flight replays in lockstep: ``ihmpc replay`` of a log of N minutes.

The only real log here (``../shared/data/px4-ulog/cubeorange-v1.11.2.ulg``) holds 6.3 s of
states (its 19.5 min are one far-off timestamp, docs/ulog.md), so a long flight is made from it:
its state topics and ``vehicle_status`` tiled end to end (each copy shifted by the states' span
plus one sample interval) with pyulog's writer, to ``--minutes`` of states. Then the real
``ihmpc replay`` runs on it, and the wall time, the ticks and their rate are printed (and
``--json`` writes them with the replay's own report).

Usage (from the repository root)::

    .venv/bin/python benchmarks/ulog_replay.py [--log FILE.ulg] [--minutes 19.5] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pyulog import ULog  # type: ignore[import-untyped]

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LOG = ROOT.parent / "shared" / "data" / "px4-ulog" / "cubeorange-v1.11.2.ulg"
TOPICS = (
    "vehicle_local_position",
    "vehicle_attitude",
    "vehicle_angular_velocity",
    "vehicle_status",
)


def tiled(log: Path, minutes: float, out: Path) -> Path:
    """``log``'s state topics repeated to ``minutes`` of states, written to ``out``."""
    ulog = ULog(str(log), message_name_filter_list=list(TOPICS))
    local = next(d for d in ulog.data_list if d.name == "vehicle_local_position")
    t = local.data["timestamp"].astype(np.int64)
    start, end = int(t[0]), int(t[-1])
    step = end - start + int(np.median(np.diff(t)))
    copies = int(np.ceil(minutes * 60e6 / step))
    for data in ulog.data_list:
        ts = data.data["timestamp"].astype(np.int64)
        inside = (ts >= start) & (ts <= end)
        cols = {k: v[inside] for k, v in data.data.items()}
        n = int(inside.sum())
        data.data = {k: np.tile(v, copies) for k, v in cols.items()}
        shift = np.repeat(np.arange(copies, dtype=np.int64) * step, n)
        data.data["timestamp"] = (np.tile(ts[inside], copies) + shift).astype(np.uint64)
    ulog._dropouts = []
    ulog._logged_messages = []
    ulog.write_ulog(str(out))
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, default=DEFAULT_LOG)
    parser.add_argument("--minutes", type=float, default=19.5)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from ihmpc.cli import main as ihmpc

    with tempfile.TemporaryDirectory(prefix="ihmpc-ulog-bench-") as tmp:
        log = tiled(args.log, args.minutes, Path(tmp) / "long.ulg")
        out = Path(tmp) / "logs"
        report = Path(tmp) / "report.json"
        t0 = time.perf_counter()
        rc = ihmpc(["replay", str(log), "--log-dir", str(out), "--json", str(report)])
        wall = time.perf_counter() - t0
        if rc != 0:
            print(f"ulog_replay: ihmpc replay exited {rc}", file=sys.stderr)
            return rc
        r = json.loads(report.read_text())
    span = r["state_span_s"][1] - r["state_span_s"][0]
    line = (
        f"replayed {span / 60:.2f} min of states ({r['ticks']} ticks) in {wall:.1f} s of wall"
        f" time: {r['ticks'] / wall:.0f} ticks/s, {span / wall:.1f}x real time"
    )
    print(line)
    if args.json is not None:
        args.json.write_text(
            json.dumps({"wall_s": wall, "span_s": span, "report": r}, indent=2) + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
