"""sitl.ulog_flight: PX4 ULog → a validated state timeline, on a cut of a real log and variants."""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pyulog import ULog

from sitl.modes import FlightMode
from sitl.ulog_flight import (
    EstimatorReset,
    Flight,
    ModeSample,
    UlogError,
    load_flight,
    px4_custom_mode,
)

FIXTURES = Path(__file__).resolve().parents[1] / "data" / "ulog"
REFERENCE = FIXTURES / "cubeorange-v1.11.2-cut.ulg"
RATES_IN_ATTITUDE = FIXTURES / "rates-in-attitude.ulg"
ODOMETRY = FIXTURES / "odometry-v1.14-body-velocity.ulg"
NO_ATTITUDE = FIXTURES / "no-attitude.ulg"
REAL_LOG = Path("/work/shared/data/px4-ulog/cubeorange-v1.11.2.ulg")

# The fixtures' writer, whose helpers build the in-test variants.
_spec = importlib.util.spec_from_file_location("ulog_fixtures", FIXTURES / "make_fixtures.py")
assert _spec is not None and _spec.loader is not None
make = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make)

F32 = 1e-6  # float32 rounding of values of order 1


def _raw(path: Path, name: str) -> dict[str, np.ndarray]:
    return next(d.data for d in ULog(str(path)).data_list if d.name == name and d.multi_id == 0)


def _edited(tmp_path: Path, edit: Callable[[Any], None], source: Path = REFERENCE) -> Path:
    """``source`` read by pyulog, edited in place (writable arrays), written back."""
    ulog = ULog(str(source))
    for data in ulog.data_list:
        data.data = {k: np.array(v) for k, v in data.data.items()}
    edit(ulog)
    path = tmp_path / f"edited-{len(list(tmp_path.iterdir()))}.ulg"
    ulog.write_ulog(str(path))
    return path


def _drop_window(ulog: Any, start_us: int, end_us: int, names: tuple[str, ...] | None) -> None:
    for data in ulog.data_list:
        if names is None or data.name in names:
            t = data.data["timestamp"].astype(np.int64)
            kept = (t <= start_us) | (t >= end_us)
            data.data = {k: v[kept] for k, v in data.data.items()}


def _one_line_error(path: Path) -> str:
    with pytest.raises(UlogError) as caught:
        load_flight(path)
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"{path}: ")
    return message


@pytest.fixture(scope="module")
def reference() -> Flight:
    return load_flight(REFERENCE)


# --- the reference: a cut of the real v1.11.2 log ---------------------------------------------


def test_reference_states_are_the_logged_samples(reference: Flight) -> None:
    local = _raw(REFERENCE, "vehicle_local_position")
    attitude = _raw(REFERENCE, "vehicle_attitude")
    angular = _raw(REFERENCE, "vehicle_angular_velocity")
    # One state per position sample from the first attitude and rates sample on: the first
    # position sample (20.3218 s) precedes both and is dropped.
    t_local = local["timestamp"].astype(np.int64)
    first = max(attitude["timestamp"][0], angular["timestamp"][0])
    assert t_local[0] < first
    np.testing.assert_array_equal(reference.time_us, t_local[t_local >= first])
    assert reference.time_us.dtype == np.int64 and np.all(np.diff(reference.time_us) > 0)
    rows = np.searchsorted(t_local, reference.time_us)
    np.testing.assert_array_equal(
        reference.position_ned_m, np.column_stack([local[k][rows] for k in "xyz"])
    )
    np.testing.assert_array_equal(
        reference.velocity_ned_m_s, np.column_stack([local[k][rows] for k in ("vx", "vy", "vz")])
    )
    # Attitude and rates: the latest sample at or before each state, q normalised.
    i_att = np.searchsorted(attitude["timestamp"], reference.time_us, side="right") - 1
    q = np.column_stack([attitude[f"q[{i}]"][i_att] for i in range(4)]).astype(np.float64)
    np.testing.assert_allclose(reference.q_wxyz, q / np.linalg.norm(q, axis=1, keepdims=True))
    np.testing.assert_allclose(np.linalg.norm(reference.q_wxyz, axis=1), 1.0, atol=1e-12)
    i_rates = np.searchsorted(angular["timestamp"], reference.time_us, side="right") - 1
    np.testing.assert_array_equal(
        reference.rates_frd_rad_s,
        np.column_stack([angular[f"xyz[{i}]"][i_rates] for i in range(3)]),
    )
    # This flight had no horizontal aiding: xy_valid and v_xy_valid are 0 throughout.
    assert not reference.position_valid.any() and not reference.velocity_valid.any()
    assert reference.hold_age_max_us["vehicle_attitude"] > 150_000  # the logger's start-up pause


def test_reference_metadata_modes_messages_and_sources(reference: Flight) -> None:
    assert reference.px4_version == "v1.11.2"  # ver_sw_release 0x010B0200
    assert reference.sources == {
        "position": "vehicle_local_position",
        "velocity": "vehicle_local_position",
        "attitude": "vehicle_attitude",
        "rates": "vehicle_angular_velocity",
        "setpoint": "position 2.0 s earlier",
        "modes": "vehicle_status",
    }
    # vehicle_status says MANUAL and armed (arming_state 2) in the whole cut: one change-point.
    assert reference.modes == (ModeSample(20_220_673, 0, True),)
    assert reference.messages == ((22_683_736, 6, "[commander] Takeoff detected"),)
    assert reference.dropouts == ((20_309_082, 30),)
    assert reference.dropout_times_us == (20_309_082,)
    assert reference.start_us == 20_220_673  # vehicle_status, written at the start of logging
    assert reference.end_us == int(_raw(REFERENCE, "vehicle_angular_velocity")["timestamp"][-1])
    # Counters xy 1, z 0, vxy 1, vz 0, heading 2 and quat 2 all along: no reset, sum 6.
    assert reference.resets == () and set(reference.reset_counter.tolist()) == {6}
    assert reference.gaps == ()
    assert 2.70 < reference.duration_s() < 2.72


@pytest.mark.parametrize(
    ("info", "expected"),
    [
        ({"ver_sw_release": 0x010E00FF}, "v1.14.0"),  # release
        ({"ver_sw_release": 0x010D03C0}, "v1.13.3 (RC)"),
        ({"ver_sw_release": 0x010C0140}, "v1.12.1 (alpha)"),
        ({"ver_sw_release": None, "ver_sw_branch": "main"}, "main"),
        ({"ver_sw_release": None, "ver_sw_branch": None}, "unknown"),
    ],
)
def test_px4_version(tmp_path: Path, info: dict[str, Any], expected: str) -> None:
    def set_info(ulog: Any) -> None:
        for key, value in info.items():
            if value is None:
                ulog._msg_info_dict.pop(key, None)
            else:
                ulog._msg_info_dict[key] = value

    assert load_flight(_edited(tmp_path, set_info)).px4_version == expected


def test_flight_arrays_are_read_only_and_checked(reference: Flight) -> None:
    with pytest.raises(ValueError, match="read-only"):
        reference.position_ned_m[0, 0] = 1.0
    fields = dict(reference.__dict__)
    fields["time_us"] = reference.time_us[::-1].copy()
    with pytest.raises(ValueError, match="strictly increasing"):
        Flight(**fields)
    fields = dict(reference.__dict__)
    fields["q_wxyz"] = reference.q_wxyz * 2.0
    with pytest.raises(ValueError, match="not unit"):
        Flight(**fields)
    fields = dict(reference.__dict__)
    fields["rates_frd_rad_s"] = reference.rates_frd_rad_s[:, :2].copy()
    with pytest.raises(ValueError, match="rates_frd_rad_s"):
        Flight(**fields)


def test_summary_reports_topics_states_and_choices(reference: Flight) -> None:
    summary = reference.summary()
    assert summary.splitlines()[0] == "cubeorange-v1.11.2-cut.ulg: PX4 v1.11.2"
    for expected in (
        "attitude vehicle_attitude",
        "rates vehicle_angular_velocity",
        "states: 272 over 2.71 s (102.3 Hz median)",
        "gaps > 50 ms: 0 (0 state, 0 silent, 0 dropout)",
        "resets: 0; dropouts: 1 (30 ms)",
        "valid: position 0.0 %, velocity 0.0 %",
        "set-points: 272 from position 2.0 s earlier",
        "1 position samples before the first attitude or rates sample dropped",
        "development build (ver_sw_branch v1.11.2_w_rc_sysid)",
    ):
        assert expected in summary, expected


def test_fixtures_are_what_the_writer_makes(tmp_path: Path) -> None:
    if not REAL_LOG.exists():
        pytest.skip(f"{REAL_LOG} is absent")
    for written in make.write_all(REAL_LOG, tmp_path):
        assert written.read_bytes() == (FIXTURES / written.name).read_bytes(), written.name
        assert written.stat().st_size < 300_000


# --- the other topic generations ----------------------------------------------------------


def test_rates_inside_vehicle_attitude(reference: Flight) -> None:
    flight = load_flight(RATES_IN_ATTITUDE)
    assert flight.sources["attitude"] == flight.sources["rates"] == "vehicle_attitude"
    attitude = _raw(RATES_IN_ATTITUDE, "vehicle_attitude")
    i_att = np.searchsorted(attitude["timestamp"], flight.time_us, side="right") - 1
    np.testing.assert_array_equal(
        flight.rates_frd_rad_s,
        np.column_stack([attitude[k][i_att] for k in ("rollspeed", "pitchspeed", "yawspeed")]),
    )
    # Its first attitude sample (before the first gyro sample) is gone: one state fewer.
    common = np.isin(reference.time_us, flight.time_us)
    assert common.sum() == flight.n_states == reference.n_states - 1
    np.testing.assert_array_equal(flight.time_us, reference.time_us[common])
    for name in (
        "position_ned_m",
        "velocity_ned_m_s",
        "q_wxyz",
        "rates_frd_rad_s",
        "reset_counter",
    ):
        np.testing.assert_array_equal(getattr(flight, name), getattr(reference, name)[common], name)


def test_odometry_v1_14_with_body_velocity_matches_the_reference(reference: Flight) -> None:
    flight = load_flight(ODOMETRY)
    assert {flight.sources[r] for r in ("position", "velocity", "attitude", "rates")} == {
        "vehicle_odometry"
    }
    raw = _raw(ODOMETRY, "vehicle_odometry")
    body = np.column_stack([raw[f"velocity[{i}]"] for i in range(3)]).astype(np.float64)
    assert np.abs(body - reference.velocity_ned_m_s).max() > 1e-3  # the rotation matters here
    np.testing.assert_array_equal(flight.time_us, reference.time_us)
    np.testing.assert_array_equal(flight.position_ned_m, reference.position_ned_m)
    np.testing.assert_allclose(flight.velocity_ned_m_s, reference.velocity_ned_m_s, atol=F32)
    np.testing.assert_array_equal(flight.q_wxyz, reference.q_wxyz)
    np.testing.assert_array_equal(flight.rates_frd_rad_s, reference.rates_frd_rad_s)
    np.testing.assert_array_equal(flight.reset_counter, reference.reset_counter)
    np.testing.assert_allclose(
        flight.setpoint_position_ned_m, reference.setpoint_position_ned_m, atol=F32
    )
    # Odometry has no validity flags: every finite value is valid.
    assert flight.position_valid.all() and flight.velocity_valid.all()
    assert any("rotated from body FRD to NED" in note for note in flight.notes)


def _odometry_variant(tmp_path: Path, edit: Callable[[dict[str, np.ndarray]], None]) -> Path:
    def change(ulog: Any) -> None:
        edit(make.topic(ulog, "vehicle_odometry").data)

    return _edited(tmp_path, change, ODOMETRY)


def test_odometry_ned_velocity_and_unknown_frames(tmp_path: Path, reference: Flight) -> None:
    def ned_with_unknown(data: dict[str, np.ndarray]) -> None:
        for i in range(3):
            data[f"velocity[{i}]"] = reference.velocity_ned_m_s[:, i].astype(np.float32)
        data["velocity_frame"][:] = 1  # NED
        data["velocity_frame"][10:20] = 0  # UNKNOWN
        data["pose_frame"][30:35] = 0

    flight = load_flight(_odometry_variant(tmp_path, ned_with_unknown))
    known = np.ones(flight.n_states, dtype=bool)
    known[10:20] = False
    np.testing.assert_array_equal(flight.velocity_valid, known)
    assert np.isnan(flight.velocity_ned_m_s[10:20]).all()
    np.testing.assert_allclose(flight.velocity_ned_m_s[known], reference.velocity_ned_m_s[known])
    assert not flight.position_valid[30:35].any() and flight.position_valid[35:].all()
    assert np.isfinite(flight.setpoint_position_ned_m).all()


@pytest.mark.parametrize(
    ("field", "code", "expected"),
    [
        ("pose_frame", 2, "pose_frame 2 (FRD (world, arbitrary heading)) is not read; only 1 NED"),
        ("velocity_frame", 2, "velocity_frame 2 (FRD (world, arbitrary heading)) is not read"),
        ("velocity_frame", 7, "velocity_frame 7 (not a known frame) is not read"),
    ],
)
def test_odometry_frames_not_read_are_refused(
    tmp_path: Path, field: str, code: int, expected: str
) -> None:
    def set_frame(data: dict[str, np.ndarray]) -> None:
        data[field][5] = code

    message = _one_line_error(_odometry_variant(tmp_path, set_frame))
    assert "vehicle_odometry (PX4 ≥ 1.14)" in message and expected in message


def test_odometry_of_2022_main_with_local_frame(tmp_path: Path, reference: Flight) -> None:
    # Between 1.13 and 1.14, position[3] came with the old field name local_frame (1 = NED).
    def rename(ulog: Any) -> None:
        odometry = make.topic(ulog, "vehicle_odometry")
        odometry.data["local_frame"] = odometry.data.pop("pose_frame")
        for field in odometry.field_data:
            field.field_name = (
                "local_frame" if field.field_name == "pose_frame" else field.field_name
            )
        message_format = ulog.message_formats["vehicle_odometry"]
        message_format.fields = [
            (kind, size, "local_frame" if name == "pose_frame" else name)
            for kind, size, name in message_format.fields
        ]

    flight = load_flight(_edited(tmp_path, rename, ODOMETRY))
    assert any("2022 main" in note for note in flight.notes)
    np.testing.assert_allclose(flight.velocity_ned_m_s, reference.velocity_ned_m_s, atol=F32)


def _old_odometry(tmp_path: Path, reference: Flight, local_frame: int, velocity_frame: int) -> Path:
    """The PX4 1.11–1.13 layout (x, y, z; local_frame 0 = NED), without a reset_counter."""

    def rebuild(ulog: Any) -> None:
        new = make.topic(ulog, "vehicle_odometry").data
        fields = make.flat_fields(
            "uint64_t timestamp; uint64_t timestamp_sample; float x; float y; float z; "
            "float[4] q; float vx; float vy; float vz; float rollspeed; float pitchspeed; "
            "float yawspeed; uint8_t local_frame; uint8_t velocity_frame"
        )
        columns = {"timestamp": new["timestamp"], "timestamp_sample": new["timestamp"]}
        for i, (axis, rate) in enumerate(
            zip("xyz", ("rollspeed", "pitchspeed", "yawspeed"), strict=True)
        ):
            columns[axis] = new[f"position[{i}]"]
            columns[f"v{axis}"] = reference.velocity_ned_m_s[:, i]
            columns[rate] = new[f"angular_velocity[{i}]"]
        columns |= {f"q[{i}]": new[f"q[{i}]"] for i in range(4)}
        columns["local_frame"] = np.full(len(new["timestamp"]), local_frame)
        columns["velocity_frame"] = np.full(len(new["timestamp"]), velocity_frame)
        data = make.make_data("vehicle_odometry", 40, fields, columns)
        make.replace_topics(
            ulog, ["vehicle_odometry"], [(data, make.make_format("vehicle_odometry", fields))]
        )

    return _edited(tmp_path, rebuild, ODOMETRY)


def test_odometry_v1_11_layout(tmp_path: Path, reference: Flight) -> None:
    # ekf2 1.11–1.13 labels its NED velocity LOCAL_FRAME_FRD (1): read as NED, and said so.
    flight = load_flight(_old_odometry(tmp_path, reference, local_frame=0, velocity_frame=1))
    np.testing.assert_array_equal(flight.position_ned_m, reference.position_ned_m)
    np.testing.assert_allclose(flight.velocity_ned_m_s, reference.velocity_ned_m_s, atol=F32)
    np.testing.assert_array_equal(flight.rates_frd_rad_s, reference.rates_frd_rad_s)
    assert any("LOCAL_FRAME_FRD) read as NED" in note for note in flight.notes)
    assert any("no reset_counter" in note for note in flight.notes)
    assert flight.resets == () and not flight.reset_counter.any()
    message = _one_line_error(_old_odometry(tmp_path, reference, local_frame=2, velocity_frame=0))
    assert "local_frame 2 (LOCAL_FRAME_OTHER) is not read; only 0 LOCAL_FRAME_NED" in message


# --- what a log lacks -----------------------------------------------------------------------


def test_no_attitude_is_one_line_naming_it() -> None:
    assert _one_line_error(NO_ATTITUDE) == (
        f"{NO_ATTITUDE}: no vehicle attitude (needs vehicle_attitude or vehicle_odometry; "
        "found: vehicle_local_position (+1 other topic))"
    )


def test_no_position_and_no_rates_are_one_line_naming_them(tmp_path: Path) -> None:
    def no_position(ulog: Any) -> None:
        make.replace_topics(ulog, ["vehicle_local_position"], [])

    message = _one_line_error(_edited(tmp_path, no_position))
    assert message.endswith(
        ": no vehicle position (needs vehicle_local_position or vehicle_odometry; found: "
        "vehicle_attitude, vehicle_angular_velocity (+1 other topic))"
    )

    def no_rates(ulog: Any) -> None:
        make.replace_topics(ulog, ["vehicle_angular_velocity"], [])

    message = _one_line_error(_edited(tmp_path, no_rates))
    assert (
        ": no body rates (needs vehicle_angular_velocity, rollspeed/pitchspeed/yawspeed" in message
    )


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"", "not a readable ULog file (ULogException: Invalid file format (Header too short))"),
        (b"not a ULog file\n" * 10, "not a readable ULog file (ULogException: Invalid file format"),
        # A valid header and nothing else: read, but there is no flight in it.
        (b"ULog\x01\x12\x35\x01" + bytes(8), "no vehicle position (needs vehicle_local_position"),
    ],
)
def test_unreadable_files_are_one_line(tmp_path: Path, content: bytes, expected: str) -> None:
    path = tmp_path / "bad.ulg"
    path.write_bytes(content)
    assert expected in _one_line_error(path)


def test_missing_file_is_one_line(tmp_path: Path) -> None:
    assert "not a readable ULog file (FileNotFoundError" in _one_line_error(tmp_path / "none.ulg")


def test_a_truncated_log_reads_what_it_has(tmp_path: Path) -> None:
    # The logger's file cut mid-message (power loss): the samples before the cut are kept.
    path = tmp_path / "truncated.ulg"
    path.write_bytes(REFERENCE.read_bytes()[:60_000])
    flight = load_flight(path)
    assert 0 < flight.n_states < 272


def test_without_vehicle_status_one_unarmed_manual_mode(tmp_path: Path) -> None:
    def no_status(ulog: Any) -> None:
        make.replace_topics(ulog, ["vehicle_status"], [])

    flight = load_flight(_edited(tmp_path, no_status))
    assert flight.modes == (ModeSample(int(flight.time_us[0]), 0, False),)
    assert flight.sources["modes"].startswith("none")


def test_repeated_and_unusable_samples(tmp_path: Path, reference: Flight) -> None:
    def damage(ulog: Any) -> None:
        local = make.topic(ulog, "vehicle_local_position").data
        local["timestamp"][51] = local["timestamp"][50]  # a repeated stamp: the later sample wins
        attitude = make.topic(ulog, "vehicle_attitude").data
        moment = reference.time_us[100]
        i = int(np.searchsorted(attitude["timestamp"], moment, side="right")) - 1
        attitude["q[0]"][i] = np.nan  # held by exactly the states up to the next sample

    flight = load_flight(_edited(tmp_path, damage))
    assert np.all(np.diff(flight.time_us) > 0)
    # local[i] is reference state i − 1: state 50's stamp is gone, state 49 has its sample.
    assert reference.time_us[50] not in flight.time_us
    at_49 = int(np.flatnonzero(flight.time_us == reference.time_us[49])[0])
    np.testing.assert_array_equal(flight.position_ned_m[at_49], reference.position_ned_m[50])
    assert reference.time_us[100] not in flight.time_us
    assert np.isfinite(flight.q_wxyz).all()
    assert any("without a finite attitude or rates dropped" in n for n in flight.notes)


# --- resets, gaps, dropouts -------------------------------------------------------------------


def test_resets_are_found_with_their_deltas(tmp_path: Path, reference: Flight) -> None:
    t_xy, t_z, t_quat = (int(reference.time_us[i]) for i in (100, 150, 200))

    def reset(ulog: Any) -> None:
        local = make.topic(ulog, "vehicle_local_position").data
        after_xy = local["timestamp"] >= t_xy
        local["xy_reset_counter"][after_xy] += 1
        local["delta_xy[0]"][after_xy], local["delta_xy[1]"][after_xy] = 0.5, -0.25
        after_z = local["timestamp"] >= t_z
        local["z_reset_counter"][after_z] += 1
        local["delta_z"][after_z] = -0.125
        attitude = make.topic(ulog, "vehicle_attitude").data
        attitude["quat_reset_counter"][attitude["timestamp"] > t_quat - 3_000] += 1

    flight = load_flight(_edited(tmp_path, reset))
    assert flight.resets == (
        EstimatorReset(t_xy, ("xy",), (0.5, -0.25, 0.0)),
        EstimatorReset(t_z, ("z",), (0.0, 0.0, -0.125)),
        # The attitude's counter moved 3 ms earlier: the reset is at the first state holding it.
        EstimatorReset(t_quat, ("quat",), None),
    )
    steps = np.flatnonzero(np.diff(flight.reset_counter.astype(np.int64))) + 1
    np.testing.assert_array_equal(flight.time_us[steps], [t_xy, t_z, t_quat])
    assert flight.reset_counter[0] == 6 and flight.reset_counter[-1] == 9
    assert "resets: 3 (quat, xy, z)" in flight.summary()


def test_gap_kinds(tmp_path: Path) -> None:
    state_window = (20_800_000, 21_000_000)
    silent_window = (21_500_000, 21_700_000)
    dropout_window = (22_000_000, 22_300_000)

    def gaps(ulog: Any) -> None:
        _drop_window(ulog, *state_window, ("vehicle_local_position",))
        _drop_window(ulog, *silent_window, None)
        _drop_window(ulog, *dropout_window, ("vehicle_local_position",))
        dropout = object.__new__(ULog.MessageDropout)
        dropout.timestamp, dropout.duration = 22_150_000, 120
        ulog._dropouts.append(dropout)

    flight = load_flight(_edited(tmp_path, gaps))
    assert [g.kind for g in flight.gaps] == ["state", "silent", "dropout"]
    for gap, (start, end) in zip(
        flight.gaps, (state_window, silent_window, dropout_window), strict=True
    ):
        before = flight.time_us[flight.time_us <= start][-1]
        after = flight.time_us[flight.time_us >= end][0]
        assert (gap.start_us, gap.end_us) == (before, after)
        assert gap.duration_s > 0.19
    assert flight.dropouts[-1][1] == 120
    assert abs(flight.dropout_times_us[-1] - 22_150_000) < 20_000
    assert "gaps > 50 ms: 3 (1 state, 1 silent, 1 dropout)" in flight.summary()
    # A threshold above the pauses sees none of them.
    assert load_flight(_edited(tmp_path, gaps), gap_threshold_s=0.5).gaps == ()


# --- set-points ---------------------------------------------------------------------------


def _expected_fallback(flight: Flight, time_us: np.ndarray, lag_s: float) -> tuple[Any, Any]:
    at = np.maximum(np.searchsorted(flight.time_us, time_us - round(lag_s * 1e6), "right") - 1, 0)
    w, x, y, z = flight.q_wxyz[at].T
    return flight.position_ned_m[at], np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@pytest.mark.parametrize("lag_s", [0.0, 0.5, 2.0])
def test_setpoint_fallback_is_the_flight_lag_earlier(lag_s: float) -> None:
    flight = load_flight(REFERENCE, setpoint_lag_s=lag_s)
    assert flight.sources["setpoint"] == f"position {lag_s} s earlier"
    np.testing.assert_array_equal(flight.setpoint_time_us, flight.time_us)
    position, yaw = _expected_fallback(flight, flight.time_us, lag_s)
    np.testing.assert_array_equal(flight.setpoint_position_ned_m, position)
    np.testing.assert_allclose(flight.setpoint_yaw_rad, yaw, atol=1e-12)
    early = flight.time_us < flight.time_us[0] + lag_s * 1e6
    assert (flight.setpoint_position_ned_m[early] == flight.position_ned_m[0]).all()
    if lag_s == 0.0:
        np.testing.assert_array_equal(flight.setpoint_position_ned_m, flight.position_ned_m)
    else:  # the height estimate moves by decimetres in the cut: the reference trails it
        lagging = flight.setpoint_position_ned_m[~early, 2] - flight.position_ned_m[~early, 2]
        assert np.abs(lagging).max() > 0.1


def _with_setpoint(tmp_path: Path, name: str, declaration: str, columns: dict[str, Any]) -> Path:
    def add(ulog: Any) -> None:
        fields = make.flat_fields(declaration)
        data = make.make_data(name, 41, fields, columns)
        make.replace_topics(ulog, [], [(data, make.make_format(name, fields))])

    return _edited(tmp_path, add)


def test_setpoint_topic_with_nan_axes_filled_from_the_fallback(
    tmp_path: Path, reference: Flight
) -> None:
    t = reference.time_us[::10]
    k = t.shape[0]
    x = np.where(np.arange(k) < k // 2, np.nan, 1.0)  # the first half velocity-controlled in x
    yaw = np.where(np.arange(k) % 3 == 0, np.nan, 0.75)
    columns = {"timestamp": t, "x": x, "y": np.full(k, 2.0), "z": np.full(k, -1.5), "yaw": yaw}
    path = _with_setpoint(
        tmp_path,
        "vehicle_local_position_setpoint",
        "uint64_t timestamp; float x; float y; float z; float yaw",
        columns,
    )
    flight = load_flight(path, setpoint_lag_s=0.5)
    assert flight.sources["setpoint"] == "vehicle_local_position_setpoint"
    np.testing.assert_array_equal(flight.setpoint_time_us, t)
    position, fallback_yaw = _expected_fallback(flight, t, 0.5)
    np.testing.assert_array_equal(
        flight.setpoint_position_ned_m[:, 0], np.where(np.isnan(x), position[:, 0], 1.0)
    )
    assert (flight.setpoint_position_ned_m[:, 1:] == [2.0, -1.5]).all()
    np.testing.assert_allclose(flight.setpoint_yaw_rad, np.where(np.isnan(yaw), fallback_yaw, 0.75))
    assert flight.setpoints_filled == int(np.isnan(x).sum() + np.isnan(yaw).sum())
    assert f"({flight.setpoints_filled} NaN components filled)" in flight.summary()


def test_trajectory_setpoint_v1_14_and_all_nan_topics(tmp_path: Path, reference: Flight) -> None:
    t = reference.time_us[::20]
    k = t.shape[0]
    columns = {"timestamp": t, "yaw": np.full(k, -0.5)}
    columns |= {f"position[{i}]": np.full(k, v) for i, v in enumerate((1.0, 2.0, -3.0))}
    path = _with_setpoint(
        tmp_path, "trajectory_setpoint", "uint64_t timestamp; float[3] position; float yaw", columns
    )
    flight = load_flight(path)
    assert flight.sources["setpoint"] == "trajectory_setpoint"
    assert (flight.setpoint_position_ned_m == [1.0, 2.0, -3.0]).all()
    assert (flight.setpoint_yaw_rad == -0.5).all() and flight.setpoints_filled == 0

    nan = {"timestamp": t} | {axis: np.full(k, np.nan) for axis in ("x", "y", "z", "yaw")}
    path = _with_setpoint(
        tmp_path,
        "vehicle_local_position_setpoint",
        "uint64_t timestamp; float x; float y; float z; float yaw",
        nan,
    )
    flight = load_flight(path)
    assert flight.sources["setpoint"] == "position 2.0 s earlier"
    np.testing.assert_array_equal(flight.setpoint_time_us, flight.time_us)


def test_parameters_are_checked() -> None:
    with pytest.raises(ValueError, match="setpoint_lag_s"):
        load_flight(REFERENCE, setpoint_lag_s=-1.0)
    with pytest.raises(ValueError, match="gap_threshold_s"):
        load_flight(REFERENCE, gap_threshold_s=math.nan)


# --- modes ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("nav_state", "custom_mode"),
    [
        (0, 65_536),  # MANUAL: main 1
        (2, 196_608),  # POSCTL: main 3
        (4, 50_593_792),  # AUTO_LOITER: main 4, sub 3 ("Hold")
        (14, 393_216),  # OFFBOARD: main 6
        (18, 100_925_440),  # AUTO_LAND: main 4, sub 6
        (21, 16_973_824),  # ORBIT: POSCTL, sub 1
        (200, 0),  # unknown: 0, as PX4 sends
    ],
)
def test_px4_custom_mode(nav_state: int, custom_mode: int) -> None:
    assert px4_custom_mode(nav_state) == custom_mode


def test_px4_custom_mode_agrees_with_the_sitl_modes() -> None:
    for nav_state, mode in ((2, FlightMode.POSCTL), (4, FlightMode.AUTO_LOITER),
                            (14, FlightMode.OFFBOARD), (18, FlightMode.AUTO_LAND)):  # fmt: skip
        main_mode, sub_mode = mode.value
        assert px4_custom_mode(nav_state) == main_mode << 16 | sub_mode << 24


# --- the real log -----------------------------------------------------------------------------


def test_the_real_log_loads_with_its_summary() -> None:
    if not REAL_LOG.exists():
        pytest.skip(f"{REAL_LOG} is absent")
    flight = load_flight(REAL_LOG)
    assert flight.px4_version == "v1.11.2" and flight.n_states == 635
    assert flight.sources["rates"] == "vehicle_angular_velocity"
    # pyulog stamps the dropout with its running maximum, 1194 s (the 'mission' topic's stamp);
    # in the file it comes at the start of logging, 20.309 s.
    assert flight.dropouts == ((1_194_367_328, 30),)
    assert flight.dropout_times_us == (20_309_082,)
    assert flight.end_us == 1_194_367_328 and flight.time_us[-1] < 27_000_000
    assert [m.armed for m in flight.modes] == [True, False]  # disarmed by landing at 25.8 s
    assert [text for _, _, text in flight.messages][-1] == "[commander] Disarmed by landing"
    summary = flight.summary()
    assert "states: 635 over 6.33 s" in summary and "dropouts: 1 (30 ms)" in summary
