"""sitl.perturbation: the plant made different from the controller's model — the table's checks,
the physics of each key, identity changing nothing (bit for bit, also through ``ihmpc fly``),
and the applied perturbation reported."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from configs.schema import FieldError
from configs.vehicle import build_model, load_vehicle_params
from daemon.ticklog import read_tick_log
from ihmpc.cli import main
from mpc.models.flying_platform import FlyingPlatform
from sitl.config import ActuatorConfig, SensorConfig
from sitl.perturbation import (
    Perturbation,
    PerturbationError,
    PerturbedRigidBody,
    parse_perturbation,
)
from sitl.plant import Plant
from sitl.sensors import SensorModel
from sitl.vehicle import sim_vehicle

REPO = Path(__file__).resolve().parents[2]
X500 = REPO / "configs" / "x500.toml"
X_HOVER = np.array([0.0, 0.0, -1.5] + [0.0] * 9)
G = 9.81
#: Tick-log fields that time the machine (wall clock), not the flight.
TIMING_FIELDS = {"t_s", "compute_s", "solve_time_s", "latency_s", "crc"}
TIMING_FIGURES = {"solve_ms", "latency_ms", "compute_ms"}


@pytest.fixture(scope="module")
def model() -> FlyingPlatform:
    return FlyingPlatform(load_vehicle_params())


def _perturbation(text: str) -> Perturbation:
    import tomllib

    return parse_perturbation(tomllib.loads(text), source="p.toml")


def _plant(model: object, p: Perturbation | None) -> Plant:
    return Plant(model, ActuatorConfig(), ground_z_ned_m=0.0, state=X_HOVER, perturbation=p)


# ------------------------------------------------------------------------------ the table
def test_identity() -> None:
    assert Perturbation().is_identity and Perturbation().describe() == "none"
    assert _perturbation("[perturbation]\n") == Perturbation() == _perturbation("")
    explicit = Perturbation(motor_lag_scale=(1.0, 1.0, 1.0), servo_offset_rad=(0.0,) * 6)
    assert explicit.is_identity


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[perturbation]\nmass_scale = 0", "p.toml: perturbation.mass_scale: must be > 0, got 0"),
        ("[perturbation]\nmass_scale = -0.5", "perturbation.mass_scale: must be > 0"),
        ("[perturbation]\nmass_scale = nan", "perturbation.mass_scale: expected a finite number"),
        ("[perturbation]\nmass_scal = 1.0", "perturbation.mass_scal: unknown key (known: com_"),
        ("[perturbation]\ninertia_scale = [1, 1]", "inertia_scale: expected a list of 3 numbers"),
        ("[perturbation]\nservo_offset_rad = 0.5", "servo_offset_rad: must be <= 0.2, got 0.5"),
        ("[perturbation]\nmotor_lag_scale = [1, 0]", "motor_lag_scale: each value: must be > 0"),
        ("[perturbation]\nsensor_noise_scale = -1", "sensor_noise_scale: must be >= 0"),
        ("[perturbation]\nsensor_extra_delay_s = 2", "sensor_extra_delay_s: must be <= 1"),
        ("[perturb]\nmass_scale = 1.0", "p.toml: perturb: unknown table (known: perturbation)"),
    ],
)
def test_bad_values_are_refused_naming_the_key(text: str, message: str) -> None:
    with pytest.raises(PerturbationError) as info:
        _perturbation(text)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_per_actuator_keys_fit_the_vehicle(model: FlyingPlatform) -> None:
    vehicle = sim_vehicle(model, ActuatorConfig())
    p = Perturbation(motor_thrust_gain=(1.1,), servo_offset_rad=(0.01,)).for_vehicle(vehicle)
    assert p.motor_thrust_gain == (1.1,) * 3 and p.servo_offset_rad == (0.01,) * 6
    with pytest.raises(FieldError, match=r"expected one value or 3 \(one per motor of the Flying"):
        Perturbation(motor_lag_scale=(1.0, 2.0)).for_vehicle(vehicle)
    x500 = sim_vehicle(build_model(load_vehicle_params(X500)), ActuatorConfig())
    assert Perturbation(motor_lag_scale=(1, 2, 1, 2)).for_vehicle(x500).servo_offset_rad == ()
    with pytest.raises(FieldError, match="a multirotor has no servos"):
        Perturbation(servo_offset_rad=(0.01,)).for_vehicle(x500)
    with pytest.raises(FieldError, match=r"sensors\.pose_delay_s would be 1\.005 s"):
        Perturbation(sensor_extra_delay_s=0.995).sensors(SensorConfig())


def test_the_applied_file_reads_back_to_the_same_perturbation(model: FlyingPlatform) -> None:
    p = Perturbation(
        mass_scale=1.0 / 3.0, inertia_scale=(0.7, 1.3, 1.1), com_offset_m=(0.01, -0.002, 0.0)
    ).for_vehicle(sim_vehicle(model, ActuatorConfig()))
    assert _perturbation(p.to_toml()) == p
    text = p.describe()
    assert "mass_scale=0.333333" in text and "com_offset_m=[0.01, -0.002, 0]" in text


# ------------------------------------------------------------------------------ identity
@pytest.mark.parametrize("vehicle", ["flying_platform", "x500"])
def test_identity_integrates_bit_for_bit_as_no_perturbation(vehicle: str) -> None:
    m = build_model(load_vehicle_params(None if vehicle == "flying_platform" else X500))
    plants = [_plant(m, None), _plant(m, Perturbation(mass_scale=1.0, motor_lag_scale=(1.0,)))]
    rng = np.random.default_rng(1)
    for _ in range(200):
        noise = rng.normal(0.0, 0.5, plants[0].n_actuators)
        for plant in plants:
            motors, servos = plant.vehicle.split(plant.vehicle.from_input(m.trim_input()) + noise)
            plant.command(motors, servos)
            plant.step(0.002)
    assert plants[1].perturbation is None
    assert np.array_equal(plants[0].state, plants[1].state)
    assert np.array_equal(plants[0].actuators, plants[1].actuators)


# ------------------------------------------------------------------------------ physics
def _rate(plant: Plant, x: np.ndarray, torque: np.ndarray | None = None) -> np.ndarray:
    """ẋ at the hover trim, actuators at steady state."""
    from sitl.plant import Disturbance

    u = plant.thrust_vectors(plant.actuators)
    return plant.rigid_body_derivative(x, u, Disturbance(torque_frd_nm=torque))


def test_mass_and_inertia_scale_the_accelerations(model: FlyingPlatform) -> None:
    plant = _plant(model, Perturbation(mass_scale=1.25, inertia_scale=(2.0, 1.0, 0.5)))
    xdot = _rate(plant, X_HOVER)
    assert xdot[5] == pytest.approx(G * (1.0 - 1.0 / 1.25), rel=1e-12)  # the trim lifts 8 kg
    torque = np.array([1.0, 1.0, 1.0])
    nominal = _rate(_plant(model, None), X_HOVER, torque)[9:12]
    np.testing.assert_allclose(_rate(plant, X_HOVER, torque)[9:12], nominal / (2.0, 1.0, 0.5))
    # Spinning: Euler's equations with the scaled inertia, J ω̇ = M − ω × J ω.
    x = X_HOVER.copy()
    x[9:12] = (0.3, -0.2, 0.5)
    j0 = np.diag(model.params.inertia_kg_m2)
    w = x[9:12]
    moment = j0 @ _rate(_plant(model, None), x)[9:12] + np.cross(w, j0 @ w)
    j = j0 * np.diag((2.0, 1.0, 0.5))
    np.testing.assert_allclose(
        _rate(plant, x)[9:12], np.linalg.solve(j, moment - np.cross(w, j @ w)), rtol=1e-12
    )


def test_a_moved_centre_of_mass_turns_the_thrust_into_a_moment(model: FlyingPlatform) -> None:
    plant = _plant(model, Perturbation(com_offset_m=(0.01, 0.0, 0.0)))
    xdot = _rate(plant, X_HOVER)
    weight = model.params.mass_kg * G
    # M = −δ × F with F = (0, 0, −m g) FRD: the nose-heavy vehicle pitches down.
    assert xdot[10] == pytest.approx(-0.01 * weight / model.params.inertia_kg_m2[1], rel=1e-9)
    assert xdot[9] == pytest.approx(0.0, abs=1e-12) and xdot[5] == pytest.approx(0.0, abs=1e-12)


def test_the_rigid_body_of_a_multirotor_too() -> None:
    m = build_model(load_vehicle_params(X500))
    body = PerturbedRigidBody(m, Perturbation(mass_scale=0.8, com_offset_m=(0.0, 0.02, 0.0)))
    xdot = body.dynamics(X_HOVER, m.trim_input())
    assert xdot[5] == pytest.approx(G * (1.0 - 1.0 / 0.8), rel=1e-12)  # lighter: climbs
    # δ = +y (right): M = −δ × (0, 0, −m g) = (0.02 m g, 0, 0): rolls right.
    assert xdot[9] == pytest.approx(0.02 * 2.0 * G / 0.02167, rel=1e-9)


def test_thrust_gain_servo_offset_and_lags(model: FlyingPlatform) -> None:
    p = Perturbation(
        motor_thrust_gain=(1.1, 1.0, 1.0),
        servo_offset_rad=(0.01, 0.0, 0.0, 0.0, 0.0, -0.02),
        motor_lag_scale=(2.0,),
        servo_lag_scale=(0.5,),
    )
    plant = _plant(model, p)
    nominal = _plant(model, None)
    a = nominal.actuators
    u = plant.thrust_vectors(a)
    u0 = nominal.thrust_vectors(a)
    c1, c2 = model.params.flap_ratio_c1, model.params.flap_ratio_c2
    assert np.linalg.norm(u[0:3]) == pytest.approx(1.1 * np.linalg.norm(u0[0:3]), rel=1e-12)
    assert u[0] / u[2] == pytest.approx(math.tan(0.01 / c1), rel=1e-9)  # fan 1 flap a
    assert u[7] / u[8] == pytest.approx(math.tan(-0.02 / c2), rel=1e-9)  # fan 3 flap b
    np.testing.assert_allclose(plant.vehicle.inv_tau_up[:3], nominal.vehicle.inv_tau_up[:3] / 2)
    np.testing.assert_allclose(plant.vehicle.inv_tau_up[3:], nominal.vehicle.inv_tau_up[3:] * 2)


def test_sensor_noise_scale_and_extra_delay() -> None:
    cfg = Perturbation(sensor_noise_scale=0.0, sensor_extra_delay_s=0.01).sensors(SensorConfig())
    assert cfg.position_noise_m == 0.0 and cfg.gyro_bias_rad_s == 0.0
    assert cfg.pose_delay_s == pytest.approx(0.02) and cfg.gyro_delay_s == pytest.approx(0.012)
    sensors = SensorModel(cfg, 0.002, np.random.default_rng(0))
    for k in range(20):
        x = np.zeros(12)
        x[0] = k * 0.002
        est = sensors.sample(k * 0.002, x)
    assert est.position_ned_m[0] == pytest.approx(19 * 0.002 - 0.02)  # 10 steps late, no noise


# ------------------------------------------------------------------------------ flights
def _fly(tmp: Path, name: str, *extra: str) -> tuple[int, Path, dict[str, object]]:
    logs, summary = tmp / name, tmp / f"{name}.json"
    rc = main(
        ["fly", "--lockstep", "--duration", "2", "--log-dir", str(logs), "--json", str(summary),
         *extra]
    )  # fmt: skip
    return rc, logs, json.loads(summary.read_text()) if summary.exists() else {}


@pytest.mark.slow
def test_zero_perturbation_flies_bit_for_bit_as_plain_fly(tmp_path: Path) -> None:
    zero = tmp_path / "zero.toml"
    zero.write_text("[perturbation]\nmass_scale = 1.0\nmotor_lag_scale = [1.0, 1.0, 1.0]\n")
    rc_a, a, ja = _fly(tmp_path, "plain", "--scenario", "gust")
    rc_b, b, jb = _fly(tmp_path, "zero", "--scenario", "gust", "--perturbation", str(zero))
    assert rc_a == 0 and rc_b == 0
    # Two lockstep flights: the same truth and events, byte for byte ...
    for name in ("truth.csv", "events.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    # ... the same tick log but for the wall-clock timings ...
    ra = read_tick_log(next(a.glob("*.ihtl"))).records
    rb = read_tick_log(next(b.glob("*.ihtl"))).records
    assert len(ra) == len(rb)
    for field in set(ra.dtype.names or ()) - TIMING_FIELDS:
        assert np.array_equal(ra[field], rb[field], equal_nan=True), field
    # ... and the same figures; the perturbation is reported (identity) or absent.
    assert {k: v for k, v in ja.items() if k not in TIMING_FIGURES | {"perturbation"}} == {
        k: v for k, v in jb.items() if k not in TIMING_FIGURES | {"perturbation"}
    }
    assert ja["perturbation"] is None
    assert jb["perturbation"] == Perturbation().for_actuators(3, 6).to_table()


@pytest.mark.slow
def test_a_perturbed_flight_reports_what_was_applied(tmp_path: Path) -> None:
    heavy = tmp_path / "heavy.toml"
    heavy.write_text("[perturbation]\nmass_scale = 1.1\nservo_offset_rad = 0.005\n")
    rc, logs, summary = _fly(tmp_path, "heavy", "--scenario", "hover", "--perturbation", str(heavy))
    assert rc == 0
    applied = summary["perturbation"]
    assert isinstance(applied, dict)
    assert applied["mass_scale"] == 1.1 and applied["servo_offset_rad"] == [0.005] * 6
    assert "perturbation: mass_scale=1.1 servo_offset_rad=[0.005" in (logs / "sitl.log").read_text()
    assert (logs / "perturbation.toml").exists()
    # The controller flew the vehicle file's model: its configuration is a plain flight's.
    from configs.files import vehicle_config_path
    from ihmpc.fly import derive_daemon_config

    plain = derive_daemon_config(vehicle_config_path(), tmp_path / "plain.toml")
    assert (logs / "ihmpcd.toml").read_text() == plain.read_text()
    # The controller's model is 10 % light: without integral action it settles below the
    # set-point (about 0.25 m here), which the nominal plant does not.
    error = summary["final_position_error_m"]
    assert isinstance(error, float) and error > 0.1


@pytest.mark.slow
def test_a_multirotor_flies_perturbed_and_refuses_a_flap_offset(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "p.toml"
    p.write_text("[perturbation]\nmass_scale = 1.05\nmotor_thrust_gain = [1.0, 0.97, 1.0, 1.02]\n")
    rc, _, summary = _fly(
        tmp_path, "x500", "--config", str(X500), "--scenario", "hover", "--perturbation", str(p)
    )
    assert rc == 0
    assert summary["perturbation"]["motor_thrust_gain"] == [1.0, 0.97, 1.0, 1.02]  # type: ignore[index]
    assert summary["perturbation"]["servo_offset_rad"] == []  # type: ignore[index]
    p.write_text("[perturbation]\nservo_offset_rad = 0.01\n")
    capsys.readouterr()
    assert main(["fly", "--config", str(X500), "--lockstep", "--perturbation", str(p)]) == 2
    err = capsys.readouterr().err
    assert f"{p}: perturbation.servo_offset_rad: a multirotor has no servos" in err
    assert len(err.strip().splitlines()) == 1
