"""The log player in-process: what it streams for each period of a real flight's cut."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from pyulog import ULog  # type: ignore[import-untyped]

from configs.files import sitl_config_path
from sitl.__main__ import main as sitl_main
from sitl.config import SitlConfig
from sitl.ulog_flight import px4_custom_mode
from sitl.ulog_player import LogPlayer, Resampled, load_for_replay

FIXTURES = Path(__file__).resolve().parents[1] / "data" / "ulog"
CUT = FIXTURES / "cubeorange-v1.11.2-cut.ulg"

_spec = importlib.util.spec_from_file_location("ulog_fixtures", FIXTURES / "make_fixtures.py")
assert _spec is not None and _spec.loader is not None
make = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make)


def _edited(tmp_path: Path, windows: list[tuple[int, int, tuple[str, ...] | None]]) -> Path:
    """The cut without any sample of ``names`` (None: every topic) inside each window."""
    ulog = ULog(str(CUT))
    for data in ulog.data_list:
        t = data.data["timestamp"].astype(np.int64)
        kept = np.ones(t.shape, dtype=bool)
        for start, end, names in windows:
            if names is None or data.name in names:
                kept &= (t <= start) | (t >= end)
        data.data = {k: np.array(v)[kept] for k, v in data.data.items()}
    path = tmp_path / "edited.ulg"
    ulog.write_ulog(str(path))
    return path


def _config() -> SitlConfig:
    import dataclasses

    cfg = SitlConfig.from_toml(sitl_config_path())
    period = cfg.physics.control_period_s
    return dataclasses.replace(cfg, physics=dataclasses.replace(cfg.physics, rate_hz=1 / period))


def _periods(player: LogPlayer, n: int) -> list[list[Any]]:
    """The messages of the first ``n`` periods, in order (each period's as one list)."""
    parser = mavlink2.MAVLink(None)
    out = []
    for k in range(n):
        if k:
            player.step_physics()
        data, _ = player.pop_tx(player.time_s)
        out.append([m for m in parser.parse_buffer(data) or []])
    return out


def test_the_grid_interpolates_between_states_and_holds_before_a_reset() -> None:
    flight = load_for_replay(CUT)
    g = Resampled(flight, period_s=0.01, gap_threshold_s=0.05, origin_shift_ned_m=np.zeros(3))
    t = flight.time_us
    assert g.time_us[0] == t[0] and np.all(np.diff(g.time_us) == 10_000)
    assert g.covered.all() and not g.silent.any()  # the cut has no gap
    np.testing.assert_array_equal(g.position_ned_m[0], flight.position_ned_m[0])
    # Between two states, on the line between them (position) and unit (attitude).
    k = 57
    j = np.searchsorted(t, g.time_us[k], side="right") - 1
    w = (g.time_us[k] - t[j]) / (t[j + 1] - t[j])
    expected = (1 - w) * flight.position_ned_m[j] + w * flight.position_ned_m[j + 1]
    np.testing.assert_allclose(g.position_ned_m[k], expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(g.q_wxyz, axis=1), 1.0, atol=1e-12)


def test_a_reset_is_held_until_its_own_time_and_a_gap_is_not_covered(tmp_path: Path) -> None:
    window = (21_000_000, 21_200_000, ("vehicle_local_position",))
    flight = load_for_replay(_edited(tmp_path, [window]))
    assert [gap.kind for gap in flight.gaps] == ["state"]
    gap = flight.gaps[0]
    g = Resampled(flight, period_s=0.01, gap_threshold_s=0.05, origin_shift_ned_m=np.zeros(3))
    inside = (g.time_us > gap.start_us) & (g.time_us < gap.end_us)
    assert inside.sum() >= 19 and not g.covered[inside].any() and g.covered[~inside].all()
    # A reset: the counter changes at state 100; the grid holds state 99 up to it.
    counter = flight.reset_counter.copy()
    counter[100:] += 1
    object.__setattr__(flight, "reset_counter", counter)
    g = Resampled(flight, period_s=0.01, gap_threshold_s=0.05, origin_shift_ned_m=np.zeros(3))
    before = (g.time_us > flight.time_us[99]) & (g.time_us < flight.time_us[100])
    assert before.any()
    np.testing.assert_array_equal(
        g.position_ned_m[before], np.repeat(flight.position_ned_m[[99]], before.sum(), axis=0)
    )
    assert (g.reset_counter[g.time_us >= flight.time_us[100]] == counter[100]).all()


def test_each_period_streams_the_setpoint_then_the_state(tmp_path: Path) -> None:
    flight = load_for_replay(CUT)
    player = LogPlayer(flight, config=_config(), lockstep=True, origin_shift_ned_m=(1.0, 2.0, 0.0))
    periods = _periods(player, 120)
    odometry = [m for p in periods for m in p if m.get_type() == "ODOMETRY"]
    assert len(odometry) == 120
    assert [m.time_usec for m in odometry] == list(player.grid.time_us[:120])
    first = odometry[0]
    assert first.x == pytest.approx(float(flight.position_ned_m[0, 0]) + 1.0, abs=1e-6)
    assert first.frame_id == mavlink2.MAV_FRAME_LOCAL_NED
    assert first.child_frame_id == mavlink2.MAV_FRAME_LOCAL_NED
    for p in periods[::10]:  # a set-point every 0.1 s, ahead of the state it goes with
        kinds = [m.get_type() for m in p]
        assert kinds.index("SET_POSITION_TARGET_LOCAL_NED") < kinds.index("ODOMETRY")
        sp = p[kinds.index("SET_POSITION_TARGET_LOCAL_NED")]
        assert (sp.get_srcSystem(), sp.get_srcComponent()) == (255, 190)
    beats = [(k, m) for k, p in enumerate(periods) for m in p if m.get_type() == "HEARTBEAT"]
    assert [k for k, _ in beats] == [0, 100]
    nav = int(flight.modes[0].nav_state)
    assert all(m.custom_mode == px4_custom_mode(nav) for _, m in beats)
    armed = bool(player.grid.armed[0])
    assert all(bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED) == armed for _, m in beats)


def test_a_silent_log_sends_nothing_but_the_lockstep_beacon(tmp_path: Path) -> None:
    flight = load_for_replay(_edited(tmp_path, [(20_700_000, 22_000_000, None)]))
    assert [gap.kind for gap in flight.gaps] == ["silent"]
    player = LogPlayer(flight, config=_config(), lockstep=True)
    periods = _periods(player, 160)
    silent = [k for k in range(160) if player.grid.silent[k]]
    assert len(silent) > 100
    assert all(periods[k] == [] for k in silent)  # no HEARTBEAT, set-point nor state
    beacon = mavlink2.MAVLink(None).parse_char(player.beacon(player.time_s))
    assert beacon.get_type() == "SYSTEM_TIME"
    assert beacon.time_boot_ms == player.log_time_us() // 1000


def test_commands_that_would_change_the_flight_are_denied() -> None:
    player = LogPlayer(load_for_replay(CUT), config=_config(), lockstep=True)
    player.pop_tx(0.0)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    frames = b"".join(
        m.pack(gcs)
        for m in (
            gcs.command_long_encode(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, *[0] * 6),
            gcs.command_long_encode(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, 6, *[0] * 5),
            gcs.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1),
            gcs.named_value_int_encode(0, b"lockstep", 1),
        )
    )
    player.receive(frames)
    assert player.process(stop_at_complete_setpoint=True)  # the acknowledgement completes it
    data, _ = player.pop_tx(player.time_s)
    replies = mavlink2.MAVLink(None).parse_buffer(data) or []
    acks = [(m.command, m.result) for m in replies if m.get_type() == "COMMAND_ACK"]
    assert acks == [
        (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_RESULT_DENIED),
        (mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_RESULT_DENIED),
    ]
    assert [m.param_id for m in replies if m.get_type() == "PARAM_VALUE"] == ["COM_OF_LOSS_T"]
    assert player.commands_denied == 2 and player.px4.lockstep_acks == 1


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        ([], "no vehicle attitude"),
        (["--can-link", "/tmp/x"], "no CAN bus"),
    ],
)
def test_sitl_refuses_a_bad_replay_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], expected: str
) -> None:
    log = FIXTURES / "no-attitude.ulg" if not extra else CUT
    rc = sitl_main(["--link", str(tmp_path / "px4"), "--ulog", str(log), *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and expected in err, err
    assert not (tmp_path / "px4").exists()


def test_a_state_next_to_an_invalid_one_is_still_sent(tmp_path: Path) -> None:
    """Interpolating towards a NaN position must not lose the valid state it starts from."""
    flight = load_for_replay(CUT)
    position = flight.position_ned_m.copy()
    position[11] = np.nan  # invalid (newer odometry marks an invalid sample NaN)
    valid = flight.position_valid.copy()
    valid[11] = False
    object.__setattr__(flight, "position_ned_m", position)
    object.__setattr__(flight, "position_valid", valid)
    g = Resampled(flight, period_s=0.01, gap_threshold_s=0.05, origin_shift_ned_m=np.zeros(3))
    on_state = np.flatnonzero(g.time_us == flight.time_us[0])
    assert g.covered[0] and on_state.tolist() == [0]
    around = (g.time_us > flight.time_us[10]) & (g.time_us < flight.time_us[12])
    assert not g.covered[around].any()  # between a valid and the invalid state: not sent
    assert np.isfinite(g.position_ned_m[g.covered]).all()
