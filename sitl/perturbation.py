"""Plant perturbations: the simulated vehicle made different from the controller's model.

A Monte-Carlo campaign (docs/campaign.md) flies the controller against plants whose mass,
inertia, centre of mass, actuators and sensors are off from the vehicle file it was designed
with. :class:`Perturbation` says by how much; it is the ``[perturbation]`` table of a
perturbation file (``ihmpc-sitl --perturbation FILE.toml``, ``ihmpc fly --perturbation
FILE.toml``; without one the plant is the model), validated like every other table
(:mod:`configs.schema`: unknown keys refused, ``file: perturbation.key: what is wrong``).
It is a file of its own rather than a table of ``configs/sitl.toml``: the same file is what a
campaign draws, what the SITL writes back, and what re-flies a flight.

Only the SITL's plant and sensors change: the controller, the daemon and the emulated PX4's own
hold controller keep the vehicle file's model, as a real autopilot would not know either.

* ``mass_scale``, ``inertia_scale``, ``com_offset_m`` — the rigid body
  (:class:`PerturbedRigidBody`): the model's forces and moments, taken about the moved centre
  of mass, drive the scaled mass and inertia;
* ``motor_thrust_gain`` — the thrust each motor makes for a given actuator position (its thrust
  constant; the maximum scales with it); ``motor_lag_scale``, ``servo_lag_scale`` — the first-order
  time constants of the motors (up and down) and the servos; ``servo_offset_rad`` — a mounting
  offset of each servo (a Flying Platform's flap: the jet is turned by the angle plus the
  offset; a multirotor has no servos and refuses a non-zero offset);
* ``sensor_noise_scale`` — every noise σ of the estimate (and the gyro bias σ);
  ``sensor_extra_delay_s`` — added to the pose, velocity and gyro delays (rounded to physics
  steps, as the delays are).

Identity — every key at its default, or no perturbation at all — leaves the simulation exactly
as it was: nothing is wrapped, so the truth log is the same byte for byte (a test checks it).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from configs import files
from configs.schema import Check, FieldError, field, from_tables, number, vector
from sitl.geometry import rotation_ned_from_frd

if TYPE_CHECKING:
    from sitl.config import SensorConfig
    from sitl.vehicle import SimVehicle

logger = logging.getLogger(__name__)

__all__ = [
    "PERTURBATION_FILE_NAME",
    "PER_ACTUATOR_KEYS",
    "TABLE",
    "Perturbation",
    "PerturbationError",
    "PerturbedRigidBody",
    "actuator_count",
    "load_perturbation",
    "parse_perturbation",
]

FloatArray = NDArray[np.float64]

TABLE = "perturbation"
"""The table's name in a perturbation file."""
PERTURBATION_FILE_NAME = "perturbation.toml"
"""What the SITL writes to its log folder: the perturbation applied, every key in full."""
MAX_ACTUATORS = 16  # PX4's two groups of eight pass-through controls


class PerturbationError(ValueError):
    """A perturbation file or table is invalid, or does not fit the vehicle."""


def per_actuator(lo: float, hi: float | None = None, *, open_lo: bool = False) -> Check:
    """One number for every actuator, or a list of one per actuator (up to 16), each in
    ``[lo, hi]`` (``(lo, hi]`` with ``open_lo``), as a tuple of floats."""
    element = number(lo, hi, open_lo=open_lo)

    def check(v: Any) -> tuple[float, ...]:
        if isinstance(v, list | tuple):
            if len(v) > MAX_ACTUATORS:
                raise ValueError(f"expected at most {MAX_ACTUATORS} values, got {len(v)}")
            try:
                return tuple(element(x) for x in v)
            except ValueError as exc:
                raise ValueError(f"each value: {exc}") from None
        return (element(v),)

    return check


_SCALE = number(0.0, open_lo=True)

PER_ACTUATOR_KEYS: dict[str, float] = {
    "motor_thrust_gain": 1.0,
    "motor_lag_scale": 1.0,
    "servo_lag_scale": 1.0,
    "servo_offset_rad": 0.0,
}


def actuator_count(name: str, n_motors: int, n_servos: int) -> int:
    """How many values the per-actuator key ``name`` holds: one per motor (``motor_*``) or
    one per servo (``servo_*``)."""
    return n_motors if name.startswith("motor_") else n_servos


"""The keys with one value per actuator (motors, or servos), and their identity value."""


@dataclass(frozen=True)
class Perturbation:
    """``[perturbation]``: how the simulated plant differs from the vehicle file (module doc).

    Scales are dimensionless (the plant's value over the model's); per-actuator keys take one
    value for all actuators or one per actuator (motors in PX4's order, then servos in
    group-1 order: fan 1 flap a, fan 1 flap b, …). :meth:`for_vehicle` checks them against a
    vehicle and writes them out in full.
    """

    mass_scale: float = field(1.0, _SCALE, "plant mass / the model's; > 0")
    inertia_scale: tuple[float, float, float] = field(
        (1.0, 1.0, 1.0), vector(3, 0.0, open_lo=True), "plant inertia / the model's, body x, y, z"
    )
    com_offset_m: tuple[float, float, float] = field(
        (0.0, 0.0, 0.0), vector(3, -0.5, 0.5), "centre of mass moved by this, FRD, m"
    )
    motor_thrust_gain: tuple[float, ...] = field(
        (1.0,), per_actuator(0.0, open_lo=True), "thrust made / thrust commanded, each motor"
    )
    motor_lag_scale: tuple[float, ...] = field(
        (1.0,), per_actuator(0.0, open_lo=True), "motor time constants × this, each motor"
    )
    servo_lag_scale: tuple[float, ...] = field(
        (1.0,), per_actuator(0.0, open_lo=True), "servo time constant × this, each servo"
    )
    servo_offset_rad: tuple[float, ...] = field(
        (0.0,), per_actuator(-0.2, 0.2), "servo (flap) mounting offset, each servo, rad"
    )
    sensor_noise_scale: float = field(1.0, number(0.0), "every sensor noise σ × this; >= 0")
    sensor_extra_delay_s: float = field(
        0.0, number(0.0, 1.0), "added to the pose, velocity and gyro delays, s"
    )

    # ------------------------------------------------------------------ queries
    def _changed(self) -> dict[str, Any]:
        """The keys whose values differ from identity, with their values."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            mine = getattr(self, f.name)
            if f.name in PER_ACTUATOR_KEYS:
                if any(v != PER_ACTUATOR_KEYS[f.name] for v in mine):
                    out[f.name] = mine
            elif mine != f.default:
                out[f.name] = mine
        return out

    @property
    def is_identity(self) -> bool:
        """Every key at its identity value (a per-actuator key: every value): the plant is the
        model."""
        return not self._changed()

    @property
    def changes_rigid_body(self) -> bool:
        """Mass, inertia or centre of mass differ from the model's."""
        return (
            self.mass_scale != 1.0
            or self.inertia_scale != (1.0, 1.0, 1.0)
            or any(v != 0.0 for v in self.com_offset_m)
        )

    def for_vehicle(self, vehicle: SimVehicle) -> Perturbation:
        """This perturbation with every per-actuator key written out for ``vehicle``
        (:meth:`for_actuators`)."""
        return self.for_actuators(
            vehicle.layout.n_motors,
            vehicle.layout.n_servos,
            vehicle="the Flying Platform" if vehicle.kind == "flying_platform" else "a multirotor",
        )

    def for_actuators(
        self, n_motors: int, n_servos: int, *, vehicle: str = "the vehicle"
    ) -> Perturbation:
        """This perturbation with every per-actuator key written out for ``n_motors`` motors
        and ``n_servos`` servos (``vehicle`` names them in messages).

        Raises
        ------
        configs.schema.FieldError
            A per-actuator key with neither one value nor one per actuator, or a servo key
            other than identity on a vehicle without servos (a multirotor).
        """
        changes: dict[str, Any] = {}
        for name, neutral in PER_ACTUATOR_KEYS.items():
            count = actuator_count(name, n_motors, n_servos)
            values: tuple[float, ...] = getattr(self, name)
            if count == 0:
                if any(v != neutral for v in values):
                    raise FieldError(
                        name,
                        f"{vehicle} has no servos (only the Flying Platform's flaps can be offset"
                        f" or lagged), got {list(values)}",
                    )
                changes[name] = ()
            elif len(values) == 1:
                changes[name] = values * count
            elif len(values) != count:
                kind = "motor" if name.startswith("motor") else "servo"
                raise FieldError(
                    name,
                    f"expected one value or {count} (one per {kind} of {vehicle}), got"
                    f" {len(values)}",
                )
        return dataclasses.replace(self, **changes)

    def sensors(self, config: SensorConfig) -> SensorConfig:
        """``[sensors]`` as the perturbed sensors have them (noise scaled, delays added).

        Raises
        ------
        configs.schema.FieldError
            A delay that would exceed 1 s.
        """
        k, extra = self.sensor_noise_scale, self.sensor_extra_delay_s
        if k == 1.0 and extra == 0.0:
            return config
        delays = {
            name: getattr(config, name) + extra
            for name in ("pose_delay_s", "velocity_delay_s", "gyro_delay_s")
        }
        for name, value in delays.items():
            if value > 1.0:
                raise FieldError(
                    "sensor_extra_delay_s", f"sensors.{name} would be {value:g} s, more than 1 s"
                )
        noise = {
            name: getattr(config, name) * k
            for name in (
                "position_noise_m",
                "attitude_noise_rad",
                "velocity_noise_m_s",
                "gyro_noise_rad_s",
                "gyro_bias_rad_s",
                "accel_noise_m_s2",
            )
        }
        return dataclasses.replace(config, **noise, **delays)

    def vehicle(self, vehicle: SimVehicle) -> SimVehicle:
        """``vehicle`` with its actuators' time constants scaled (call on :meth:`for_vehicle`'s
        result)."""
        scale = np.concatenate([self.motor_lag_scale, self.servo_lag_scale]).astype(np.float64)
        if np.all(scale == 1.0):
            return vehicle
        assert scale.shape == (vehicle.n_actuators,), "call for_vehicle first"
        return dataclasses.replace(
            vehicle,
            inv_tau_up=vehicle.inv_tau_up / scale,
            inv_tau_down=vehicle.inv_tau_down / scale,
        )

    def to_table(self) -> dict[str, Any]:
        """The keys and values, as a ``[perturbation]`` table holds them."""
        return {
            f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
            for f in dataclasses.fields(self)
        }

    def to_toml(self) -> str:
        """A perturbation file holding this perturbation (floats exact: ``repr``)."""

        def value(v: Any) -> str:
            if isinstance(v, list):
                return "[" + ", ".join(repr(float(x)) for x in v) + "]"
            return repr(float(v))

        lines = [f"[{TABLE}]"] + [f"{k} = {value(v)}" for k, v in self.to_table().items()]
        return "\n".join(lines) + "\n"

    def describe(self) -> str:
        """One line: the keys that differ from identity (``"none"`` if none)."""
        parts = [
            f"{k}=[{', '.join(f'{x:.6g}' for x in v)}]" if isinstance(v, tuple) else f"{k}={v:.6g}"
            for k, v in self._changed().items()
        ]
        return " ".join(parts) or "none"


def parse_perturbation(
    document: Mapping[str, Any], *, source: str | os.PathLike[str] = "<perturbation>"
) -> Perturbation:
    """The ``[perturbation]`` table of a document (identity if it has none).

    Raises
    ------
    PerturbationError
        ``source: perturbation.key: what is wrong``; any other table is refused.
    """
    tables = from_tables(
        document, {TABLE: Perturbation}, source=os.fspath(source), error=PerturbationError
    )
    out: Perturbation = tables.get(TABLE, Perturbation())
    return out


def load_perturbation(path: str | os.PathLike[str]) -> Perturbation:
    """Read a perturbation file (a ``[perturbation]`` table; :func:`parse_perturbation`)."""
    return parse_perturbation(files.read_toml(path, error=PerturbationError), source=path)


class PerturbedRigidBody:
    r"""The vehicle model's rigid body with another mass, inertia and centre of mass.

    The model's :meth:`dynamics` gives the forces and moments of thrust, aerodynamics and
    rotor gyroscopics for the body it describes, about its reference point O (the model's
    centre of mass). The real centre of mass c is at ``com_offset_m`` = δ from O (FRD). Per
    call, with the state being c's motion:

    1. the model is evaluated at O's velocity, :math:`v_O = v_c - R\,(\omega \times \delta)`,
       without external force and torque, and its output is turned back into the body force
       :math:`F` (NED) and the moment :math:`M_O` (FRD):
       :math:`F = m_0 (\dot v - g e_z)`, :math:`M_O = J_0 \dot\omega + \omega \times J_0 \omega`;
    2. about c the moment is :math:`M_c = M_O - \delta \times R^\top F` (gravity acts at c);
    3. :math:`\dot v = (F + F_{ext}) / m + g e_z`,
       :math:`\dot\omega = J^{-1}(M_c + \tau_{ext} - \omega \times J \omega)`, with
       :math:`m = s_m m_0` and :math:`J = S^{1/2} J_0 S^{1/2}`, :math:`S` = diag(``inertia_scale``)
       (principal moments scaled by :math:`s_i`, products by :math:`\sqrt{s_i s_j}`, so
       :math:`J` stays positive definite). Position and Euler rates are the model's.

    The parallel-axis change of the inertia (:math:`m |\delta|^2`, 8e-4 kg·m² for 1 cm on
    the Flying Platform, 0.2 % of :math:`J_{xx}`) is not added: ``inertia_scale`` covers it.
    The sensors see c.

    Parameters
    ----------
    model : FlyingPlatform or Multirotor
        The vehicle model (``dynamics``, ``params``).
    perturbation : Perturbation
        Its ``mass_scale``, ``inertia_scale`` and ``com_offset_m`` are used.
    """

    def __init__(self, model: Any, perturbation: Perturbation) -> None:
        self.model = model
        params = model.params
        self._mass0_kg = float(params.mass_kg)
        self._g = float(params.gravity_m_s2)
        tensor = getattr(params, "inertia_tensor_kg_m2", None)
        j0 = np.diag(params.inertia_kg_m2) if tensor is None else np.asarray(tensor, float)
        self._j0 = np.asarray(j0, dtype=np.float64)
        root = np.sqrt(np.asarray(perturbation.inertia_scale, dtype=np.float64))
        self._j = self._j0 * np.outer(root, root)
        self._j_inv = np.linalg.inv(self._j)
        self._inv_mass_kg = 1.0 / (self._mass0_kg * perturbation.mass_scale)
        self._delta = np.asarray(perturbation.com_offset_m, dtype=np.float64)
        self._moved = bool(np.any(self._delta != 0.0))

    def dynamics(
        self,
        x: FloatArray,
        u: FloatArray,
        wind_ned_m_s: FloatArray | None = None,
        force_ned_n: FloatArray | None = None,
        torque_frd_nm: FloatArray | None = None,
    ) -> FloatArray:
        """``ẋ`` (12,) of the perturbed rigid body; arguments as the model's ``dynamics``."""
        xs = np.asarray(x, dtype=np.float64)
        omega = xs[9:12]
        rot = rotation_ned_from_frd(float(xs[6]), float(xs[7]), float(xs[8]))
        x_o = xs
        if self._moved:
            x_o = xs.copy()
            x_o[3:6] = xs[3:6] - rot @ np.cross(omega, self._delta)
        d = self.model.dynamics(x_o, u, wind_ned_m_s=wind_ned_m_s)
        force_ned = self._mass0_kg * (d[3:6] - np.array([0.0, 0.0, self._g]))
        moment = self._j0 @ d[9:12] + np.cross(omega, self._j0 @ omega)
        if self._moved:
            moment = moment - np.cross(self._delta, rot.T @ force_ned)
        if force_ned_n is not None:
            force_ned = force_ned + force_ned_n
        if torque_frd_nm is not None:
            moment = moment + torque_frd_nm
        out = np.empty(12)
        out[0:3] = xs[3:6]
        out[3:6] = force_ned * self._inv_mass_kg
        out[5] += self._g
        out[6:9] = d[6:9]
        out[9:12] = self._j_inv @ (moment - np.cross(omega, self._j @ omega))
        return out
