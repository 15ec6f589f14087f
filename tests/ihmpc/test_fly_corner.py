"""End to end (issue 9): a lockstep flight from a scenario file to a corner of the accepted box —
(5, 2, -1) m, 5.4 m from hover, then the corner (5, 5, -5) m, 5 m away with a 4 m climb. Before
the reference governor the daemon accepted such set-points and the vehicle flipped."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from daemon.supervisor import Mode
from daemon.ticklog import read_tick_log
from ihmpc.cli import main

pytestmark = pytest.mark.slow

CORNER = Path(__file__).parents[2] / "configs" / "scenarios" / "corner.toml"


def test_corner_flight_is_flown_on_certified_plans(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logs, summary = tmp_path / "logs", tmp_path / "s.json"
    # 6 s more than the file's 20: a lockstep flight is not bit-repeatable on a loaded machine
    # (docs/flights.md), and one CI run was still 15 cm off at 20 s; the file's own 20 s are
    # measured with `ihmpc fly` (1.4–2.8 cm in three runs).
    rc = main(
        ["fly", "--scenario", str(CORNER), "--lockstep", "--duration", "26",
         "--log-dir", str(logs), "--json", str(summary)]
    )  # fmt: skip
    out = capsys.readouterr()
    assert rc == 0, out.err[-3000:]
    s = json.loads(summary.read_text())
    assert s["final_position_error_m"] < 0.05
    # The corner is reached and held (the 5.4 m leg before it may still be a few cm off when
    # the corner is requested at 9 s: its time to reach is a figure, not asserted).
    assert s["setpoints"][-1]["time_to_reach_s"] is not None
    assert s["input_bound_violation"] == 0.0
    # Every flown tick a new certified plan: no shifted plan, no tick without one.
    statuses = s["statuses"]
    assert statuses.get("certified", 0) >= 1990
    assert not {"fallback", "no_plan", "uncertified", "infeasible"} & set(statuses)
    # The supervisor never escalated for the controller or the state, and never reached
    # FAILSAFE. (A lockstep SITL judged on the wall clock can make a state look stale on a busy
    # machine: such a HOLD is not the controller's, docs/daemon.md.)
    log_text = (logs / "ihmpcd.log").read_text()
    assert "no certified plan" not in log_text and "implausible" not in log_text
    records = read_tick_log(next(logs.glob("*.ihtl"))).records
    assert not np.any(records["mode"] == Mode.FAILSAFE)
    # The effective reference moved monotonically toward each requested one, and reached the
    # last (an earlier leg's may still be a few mm short when the next request arrives: with
    # β = 1 it converges as the vehicle follows).
    active = records[np.isfinite(records["effective_reference"][:, 0])]
    last = active["reference"][-1, :3]
    for target in np.unique(active["reference"][:, :3], axis=0):
        leg = active[np.all(active["reference"][:, :3] == target, axis=1)]
        gap = np.linalg.norm(leg["effective_reference"][:, :3] - target, axis=1)
        assert np.all(np.diff(gap) <= 1e-9)
        if np.array_equal(target, last):
            assert gap[-1] == 0.0
