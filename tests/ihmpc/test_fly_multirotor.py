"""PX4's reference quadrotor (x500) and a hexa X flown end to end: ``ihmpc fly`` in lockstep.

Real processes on a real pty (counts and figures asserted, never wall time): the x500 hovers and
takes a set-point step with MAVLink and with DroneCAN output, the hexa hovers, and a daemon whose
rotor geometry disagrees with the autopilot's refuses to fly, naming the rotor and the field.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from configs.files import read_toml
from ihmpc.flightlog import load_flight
from ihmpc.fly import FlightError, FlightSpec, fly, write_toml
from ihmpc.metrics import summarize

ROOT = Path(__file__).resolve().parents[2]
X500 = ROOT / "configs" / "x500.toml"
HEXA = ROOT / "configs" / "hexa_x.toml"


def _fly(tmp_path: Path, config: Path, scenario: str, duration_s: float, output: str = "mavlink"):
    spec = FlightSpec(scenario, lockstep=True, duration_s=duration_s, config=config, output=output)
    fly(spec, tmp_path)
    return summarize(load_flight(tmp_path))


@pytest.mark.parametrize("output", ["mavlink", "can"])
def test_x500_hovers_and_steps(tmp_path: Path, output: str) -> None:
    hover = _fly(tmp_path / "hover", X500, "hover", 5.0, output)
    assert hover.rms_position_error_m <= 0.02 and hover.input_bound_violation == 0.0
    # Every solved tick certified. A lockstep CAN flight still ages its state on the wall
    # clock (tests/daemon/test_can_e2e.py), so a stall of this shared machine can make a tick
    # HOLD (the last plan's prediction) or leave the window's first tick without a state
    # ("none"): 1 of 502 under a 2-core load, none on the idle machine.
    assert set(hover.statuses) <= {"certified", "hold", "none"}
    stalled = hover.statuses.get("hold", 0) + hover.statuses.get("none", 0)
    assert stalled <= (5 if output == "can" else 0)
    shift = _fly(tmp_path / "shift", X500, "setpoint_shift", 6.0, output)
    assert shift.input_bound_violation == 0.0
    assert shift.recovery_time_s is not None and shift.recovery_time_s <= 2.0


def test_hexa_x_hovers(tmp_path: Path) -> None:
    hover = _fly(tmp_path, HEXA, "hover", 4.0)
    assert hover.rms_position_error_m <= 0.02 and hover.input_bound_violation == 0.0


def test_a_daemon_whose_rotor_geometry_disagrees_refuses_to_fly(tmp_path: Path) -> None:
    document = read_toml(X500)
    document["vehicle"]["rotors"][2]["position_frd_m"][1] -= 0.03  # rotor 2 3 cm off in y
    wrong = write_toml(document, tmp_path / "x500-wrong.toml")
    # The SITL (the autopilot) keeps the real x500; the daemon has the wrong file.
    spec = FlightSpec(
        "hover",
        lockstep=True,
        duration_s=1.0,
        config=wrong,
        engage_timeout_s=3.0,
        sitl_args=("--config", str(X500)),
    )
    with pytest.raises(FlightError, match="OFFBOARD was not engaged"):
        fly(spec, tmp_path / "logs")
    log = (tmp_path / "logs" / "ihmpcd.log").read_text()
    assert "CA_ROTOR2_PY" in log and "refusing to fly" in log
    assert "supervisor WAIT_STATE -> ACTIVE" not in log
