"""configs.vehicle: ``[vehicle] kind`` dispatch, the multirotor tables and their one-line
errors, the shipped x500 and hexa X files (complete daemon configs), the bench on them."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from configs.files import vehicle_config_path
from configs.schema import ConfigError, describe
from configs.vehicle import (
    VEHICLE_KINDS,
    build_controller,
    build_model,
    load_controller,
    load_model,
    load_vehicle,
    load_vehicle_params,
    parse_vehicle,
    vehicle_kind,
)
from mpc import ControllerConfig
from mpc.models.flying_platform import FlyingPlatform, FlyingPlatformParams
from mpc.models.multirotor import CostScales, Multirotor, MultirotorParams, RotorParams

ROOT = Path(__file__).resolve().parents[2]
X500_TOML = ROOT / "configs" / "x500.toml"
HEXA_TOML = ROOT / "configs" / "hexa_x.toml"
FP_TOML = vehicle_config_path()


def write_variant(tmp_path: Path, old: str, new: str, source: Path = X500_TOML) -> Path:
    text = source.read_text()
    assert old in text, old
    path = tmp_path / "variant.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def error_of(path: Path) -> str:
    with pytest.raises(ConfigError) as info:
        load_vehicle_params(path)
    text = str(info.value)
    assert "\n" not in text  # one line
    assert text.startswith(f"{path}: ")
    return text


# ----------------------------------------------------------------------------- dispatch
def test_kind_absent_is_the_flying_platform() -> None:
    document = tomllib.loads(FP_TOML.read_text())
    assert "kind" not in document["vehicle"]
    assert vehicle_kind(document) == "flying_platform"
    params = load_vehicle_params()
    assert isinstance(params, FlyingPlatformParams) and params == FlyingPlatformParams()
    assert isinstance(load_model(), FlyingPlatform)
    assert isinstance(load_controller().model, FlyingPlatform)
    assert VEHICLE_KINDS == ("flying_platform", "multirotor")


def test_explicit_flying_platform_kind(tmp_path: Path) -> None:
    path = write_variant(tmp_path, "[vehicle]\n", '[vehicle]\nkind = "flying_platform"\n', FP_TOML)
    assert load_vehicle(path) == (FlyingPlatformParams(), ControllerConfig())


def test_multirotor_kind_dispatches_to_the_multirotor() -> None:
    for path, n in ((X500_TOML, 4), (HEXA_TOML, 6)):
        assert vehicle_kind(tomllib.loads(path.read_text())) == "multirotor"
        params, config = load_vehicle(path)
        assert isinstance(params, MultirotorParams) and len(params.rotors) == n
        model = build_model(params)
        assert isinstance(model, Multirotor) and model.n_inputs == n
        controller = build_controller(params, config)
        assert isinstance(controller.model, Multirotor)
        assert controller.problem.n_inputs == n
        np.testing.assert_allclose(controller.trim_input, model.trim_input())


def test_parse_vehicle_from_tables_as_the_daemon_does() -> None:
    document = tomllib.loads(X500_TOML.read_text())
    params, config = parse_vehicle(
        {"vehicle": document["vehicle"], "controller": document["controller"]}, source="x.toml"
    )
    assert params == MultirotorParams() and config == ControllerConfig()


def test_unknown_kind_is_one_line_listing_the_kinds(tmp_path: Path) -> None:
    path = write_variant(tmp_path, 'kind = "multirotor"', 'kind = "helicopter"')
    text = error_of(path)
    assert text == (
        f"{path}: vehicle.kind: unknown vehicle kind 'helicopter' "
        "(known: flying_platform, multirotor)"
    )
    with pytest.raises(ConfigError, match=r"^x\.toml: vehicle\.kind: unknown vehicle kind 3"):
        vehicle_kind({"vehicle": {"kind": 3}}, source="x.toml")


def test_build_model_refuses_other_objects() -> None:
    with pytest.raises(TypeError, match="not a vehicle's parameters"):
        build_model(ControllerConfig())  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- shipped files
def test_x500_file_equals_the_defaults() -> None:
    params = load_vehicle_params(X500_TOML)
    assert params == MultirotorParams()
    document = tomllib.loads(X500_TOML.read_text())
    vehicle = document["vehicle"]
    for key, default, _ in describe(MultirotorParams):  # the file lists every key
        assert key in vehicle, key
        if key not in ("rotors", "cost"):
            assert getattr(params, key) == default
    for rotor in vehicle["rotors"]:
        assert {k for k, _, _ in describe(RotorParams)} == set(rotor)
    assert {k for k, _, _ in describe(CostScales)} == set(vehicle["cost"])


def test_x500_file_has_the_gazebo_values() -> None:
    params = load_vehicle_params(X500_TOML)
    assert isinstance(params, MultirotorParams)
    assert params.mass_kg == 2.0 and params.inertia_kg_m2 == (0.02167, 0.02167, 0.04)
    for rotor in params.rotors:
        assert abs(rotor.position_frd_m[0]) == abs(rotor.position_frd_m[1]) == 0.174
        assert rotor.max_thrust_n == pytest.approx(8.54858e-6 * 1000.0**2)
        assert abs(rotor.km_m) == 0.016
        assert (rotor.time_constant_up_s, rotor.time_constant_down_s) == (0.0125, 0.025)
    # PX4's quad X: CA_ROTOR0 front right ccw, 1 rear left ccw, 2 front left cw, 3 rear right cw.
    signs = [(np.sign(r.position_frd_m[0]), np.sign(r.position_frd_m[1])) for r in params.rotors]
    assert signs == [(1, 1), (-1, -1), (1, -1), (-1, 1)]
    assert [r.spin for r in params.rotors] == ["ccw", "ccw", "cw", "cw"]


@pytest.mark.parametrize("path", [X500_TOML, HEXA_TOML], ids=["x500", "hexa_x"])
def test_shipped_multirotor_files_pass_the_daemon_check(path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "daemon", "--check-config", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"{path}: OK"


def test_shipped_files_have_the_same_daemon_tables() -> None:
    """The daemon's tables are the Flying Platform's, copied (the vehicle-specific ones may
    differ in values, not in keys)."""
    reference = tomllib.loads(FP_TOML.read_text())
    for path in (X500_TOML, HEXA_TOML):
        document = tomllib.loads(path.read_text())
        assert set(document) == set(reference)
        for name, table in reference.items():
            if name != "vehicle":
                assert set(document[name]) == set(table), (path.name, name)


# ----------------------------------------------------------------------------- one-line errors
@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        (
            "position_frd_m = [0.174, -0.174, -0.06]",
            "position_frd_m = [0.174, -0.174]",
            r"vehicle\.rotors\[2\]\.position_frd_m: expected a list of 3 numbers",
        ),
        ('spin = "cw"', 'spin = "clockwise"', r"vehicle\.rotors\[2\]\.spin: expected one of"),
        (
            "km_m = -0.016                       # < 0: cw",
            "km_m = 0.016",
            r"vehicle\.rotors\[2\]\.km_m: must be <= 0 for a cw rotor \(PX4's CA_ROTORi_KM",
        ),
        (
            "max_thrust_n = 8.54858              # 8.54858e-6 * 1000^2",
            "max_thrust_n = -1.0",
            r"vehicle\.rotors\[0\]\.max_thrust_n: must be > 0, got -1\.0",
        ),
        (
            "axis_frd = [0.0, 0.0, -1.0]         # thrust up",
            "axis_frd = [0.0, 0.5, -1.0]",
            r"vehicle\.rotors\[0\]\.axis_frd: must be a unit vector",
        ),
        (
            "time_constant_up_s = 0.0125\n",
            "time_constant_up_s = 0.0125\nthrust_coefficient = 1.0\n",
            r"vehicle\.rotors\[0\]\.thrust_coefficient: unknown key \(known: axis_frd, ",
        ),
        (
            'name = "rear_left"\n',
            "",
            None,  # an optional key: accepted
        ),
        (
            "position_frd_m = [-0.174, -0.174, -0.06]\n",
            "",
            r"vehicle\.rotors\[1\]\.position_frd_m: missing \(required\)",
        ),
        ("drag_n_s_m = [0.244, 0.244, 0.0]", "", r"vehicle\.drag_n_s_m: missing \(required\)"),
        ("mass_kg = 2.0 ", "mass_kg = 0.0 ", r"vehicle\.mass_kg: must be > 0"),
        (
            "max_tilt_rad = 0.35",
            "max_tilt_rad = 2.0",
            r"vehicle\.max_tilt_rad: must be < 1\.5708, got 2\.0",
        ),
        ("max_tilt_rad = 0.35", "", r"vehicle\.max_tilt_rad: missing \(required\)"),
        (
            "mass_kg = 2.0 ",
            "mass_kg = 4.0 ",
            r"vehicle\.rotors\[0\]\.max_thrust_n: cannot hover: .* asks 9\.81 N of rotors\[0\]",
        ),
        (
            "thrust_scale = 1.0 ",
            "thrust_scale = 0.0 ",
            r"vehicle\.cost\.thrust_scale: must be > 0",
        ),
        (
            "thrust_scale = 1.0 ",
            "thrust_weight = 1.0 ",
            r"vehicle\.cost\.thrust_weight: unknown key \(known: attitude_scale_rad, ",
        ),
        (
            'kind = "multirotor"',
            'kind = "multirotor"\nrotor_count = 4',
            r"vehicle\.rotor_count: unknown key",
        ),
    ],
)
def test_toml_errors_are_one_line_with_the_key(
    tmp_path: Path, old: str, new: str, expected: str | None
) -> None:
    path = write_variant(tmp_path, old, new)
    if expected is None:
        assert isinstance(load_vehicle_params(path), MultirotorParams)
        return
    text = error_of(path)
    assert re.match(rf"{re.escape(str(path))}: {expected}", text), text


def test_rotor_table_errors(tmp_path: Path) -> None:
    text = X500_TOML.read_text()
    start = text.index("[[vehicle.rotors]]")
    end = text.index("[controller]")
    path = tmp_path / "no_rotors.toml"
    path.write_text(text[:start] + text[end:])
    assert error_of(path) == f"{path}: vehicle.rotors: missing (required)"
    path = tmp_path / "flat_rotors.toml"
    path.write_text(text[:start] + "[vehicle.rotors]\nx = 1\n\n" + text[end:])
    assert error_of(path).startswith(f"{path}: vehicle.rotors: expected [[vehicle.rotors]] tables")


def test_rotor_out_quad_file_is_refused_in_one_line(tmp_path: Path) -> None:
    text = X500_TOML.read_text()
    start = text.index("[[vehicle.rotors]]                  # Motor 4")
    end = text.index("[controller]")
    path = tmp_path / "rotor_out.toml"
    path.write_text(text[:start] + text[end:])
    message = error_of(path)
    assert message.startswith(f"{path}: vehicle.rotors: not fully actuated")
    assert "rank 3 of 4" in message and "3 rotors: at least 4 are needed" in message


def test_cost_table_is_optional(tmp_path: Path) -> None:
    text = X500_TOML.read_text()
    start = text.index("[vehicle.cost]")
    end = text.index("# One table per rotor")
    path = tmp_path / "no_cost.toml"
    path.write_text(text[:start] + text[end:])
    params = load_vehicle_params(path)
    assert isinstance(params, MultirotorParams) and params.cost == CostScales()
    path = write_variant(
        tmp_path, "position_scale_m = [0.15, 0.15, 0.3]", "position_scale_m = [1, 1, 1]"
    )
    params = load_vehicle_params(path)
    assert isinstance(params, MultirotorParams)
    assert params.cost.position_scale_m == (1.0, 1.0, 1.0)
    Q, _ = Multirotor(params).cost_matrices()
    np.testing.assert_allclose(np.diag(Q)[:3], 1.0)


# ----------------------------------------------------------------------------- the bench
def test_bench_takes_the_vehicle_and_the_box_from_the_file() -> None:
    from ihmpc.bench import BOX_MAX_M, BOX_MIN_M, bench_vehicle, run_mpc_bench

    model, (lower, upper) = bench_vehicle(X500_TOML)
    assert isinstance(model, Multirotor) and model.n_inputs == 4
    np.testing.assert_allclose(lower, BOX_MIN_M)
    np.testing.assert_allclose(upper, BOX_MAX_M)
    fp, _ = bench_vehicle(None)
    assert isinstance(fp, FlyingPlatform)
    backend, results = run_mpc_bench(
        vehicle=HEXA_TOML, hover_ticks=100, shift_ticks=150, repeats=1, goto_hold_ticks=150
    )
    assert backend == "daqp"
    for name, result in results.items():
        assert result.certified.all(), name
        assert result.max_bound_violation == 0.0, name
