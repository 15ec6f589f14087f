"""Re-record the golden tick logs under tests/data/golden (docs/flights.md, "Golden logs").

Run from the repository root when a change of the controller (or of its configuration) is
intended to change the inputs it produces::

    .venv/bin/python tests/data/record_golden.py

Each golden is a short lockstep flight (seed 0) flown with ``ihmpc fly``; only its tick log
(renamed ``ticks.ihtl``) and ``flight.json`` are kept, so the replay test uses the project's
current ``configs/flying_platform.toml``. Check the new logs replay (``ihmpc replay DIR``),
look at ``ihmpc plot`` of a fresh flight, and commit them with the change that needed them.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "data" / "golden"
FLIGHTS = {"hover": 1.0, "setpoint_shift": 3.0}  # scenario: duration, s


def main() -> int:
    sys.path.insert(0, str(ROOT))
    from ihmpc.fly import FlightSpec, fly

    for scenario, duration_s in FLIGHTS.items():
        with tempfile.TemporaryDirectory() as tmp:
            fly(FlightSpec(scenario, lockstep=True, duration_s=duration_s), Path(tmp))
            ticks = next(Path(tmp).glob("*.ihtl"))
            meta = json.loads((Path(tmp) / "flight.json").read_text())
            out = GOLDEN / scenario
            shutil.rmtree(out, ignore_errors=True)
            out.mkdir(parents=True)
            shutil.copy(ticks, out / "ticks.ihtl")
            keep = ("scenario", "lockstep", "duration_s", "seed", "started_unix_s")
            (out / "flight.json").write_text(json.dumps({k: meta[k] for k in keep}, indent=2))
            print(f"{out}: {(out / 'ticks.ihtl').stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
