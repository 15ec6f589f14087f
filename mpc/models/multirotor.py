"""Any multirotor from its geometry: a rigid body lifted by N fixed rotors, the MPC allocating
their thrusts directly.

A multirotor is described by its mass, inertia and a table of rotors, each with its position,
thrust axis, spin, torque-to-thrust ratio and thrust limits (``configs/x500.toml``,
``configs/hexa_x.toml``; :mod:`configs.vehicle` reads them, this module reads no file). From that
table the model builds the 6×N effectiveness matrix (the wrench per newton of each rotor's
thrust), the hover trim (the least-norm allocation of the weight), the 12-state linearisation
about hover, Bryson-rule cost weights and the thrust bounds: everything
:meth:`mpc.Controller.for_model` needs. The simulator integrates :meth:`Multirotor.dynamics`.

Frames, units and the state order follow ``docs/conventions.md``, as for the Flying Platform:

* state ``x = (position_ned_m (3), velocity_ned_m_s (3), (roll, pitch, yaw)_rad, rates_frd_rad_s)``,
  ZYX Euler angles, body rates ``(p, q, r)`` in FRD;
* input ``u = (T_1, ..., T_N)``: the thrust of each rotor along its axis, N, in the order of the
  rotor table (PX4's motor order: ``rotors[i]`` is PX4's ``CA_ROTORi``, output "Motor i+1").

Rotor ``i`` at ``r_i`` (FRD, from the centre of mass) with thrust axis ``a_i`` (a unit vector,
FRD; ``(0, 0, -1)`` is thrust up) exerts, per newton of thrust ``T_i``, the force ``a_i`` and the
moment ``r_i × a_i − k_m,i a_i``: PX4's ``ActuatorEffectivenessRotors`` (``moment = ct ·
position × axis − ct · km · axis``), with ``k_m,i`` its ``CA_ROTORi_KM``, positive for a rotor
turning counter-clockwise seen from where its thrust points (from above for an upward rotor): the
rotor's reaction torque then turns the body clockwise seen from above, a positive FRD yaw moment.

Every value and its reasoning are in ``docs/model.md`` ("Multirotors").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from configs.schema import FieldError, check_fields, choice, field, number, string, vector

__all__ = [
    "CostScales",
    "Multirotor",
    "MultirotorParams",
    "RotorParams",
    "hover_allocation",
    "rotor_effectiveness",
]

FloatArray = NDArray[np.float64]

_POSITIVE = number(0.0, open_lo=True)
_AXIS_TOLERANCE = 1e-3
"""A rotor axis must be a unit vector to this much (it is then normalised exactly)."""
_RANK_TOLERANCE = 1e-9
"""Singular values of the normalised 4×N effectiveness below this count as zero."""
_AXES = ("thrust", "roll moment", "pitch moment", "yaw moment")


def _unit_vector(v: Any) -> tuple[float, float, float]:
    """A list of 3 finite numbers of norm 1 (to 1e-3)."""
    x = vector(3)(v)
    norm = math.sqrt(sum(c * c for c in x))
    if abs(norm - 1.0) > _AXIS_TOLERANCE:
        raise ValueError(f"must be a unit vector, got {list(v)!r} of norm {norm:.4g}")
    return (x[0], x[1], x[2])


@dataclass(frozen=True)
class RotorParams:
    """One rotor: where it is, where it pushes, which way it turns, how hard it can push.

    The defaults are rotor 1 of the x500 (``configs/x500.toml``, PX4's ``CA_ROTOR0``).

    Attributes
    ----------
    position_frd_m
        Hub position, FRD, from the centre of mass, m (PX4 ``CA_ROTORi_PX/PY/PZ``).
    spin
        ``"ccw"`` or ``"cw"``: the direction of rotation seen from where the thrust points (from
        above for an upward rotor).
    km_m
        Reaction torque / thrust, m, signed as PX4's ``CA_ROTORi_KM``: positive for ``"ccw"``,
        negative for ``"cw"`` (the sign must agree with ``spin``).
    max_thrust_n
        Largest thrust, N.
    min_thrust_n
        Smallest thrust (0, or an armed idle), N.
    axis_frd
        Thrust direction, a unit vector in FRD; ``(0, 0, -1)`` (up) unless the rotor is tilted
        (PX4 ``CA_ROTORi_AX/AY/AZ``).
    time_constant_up_s, time_constant_down_s
        First-order motor time constants for speeding up and slowing down, s (a simulator's
        motor lag; the MPC does not model it).
    name
        A label (``"front_right"``), for messages and logs.
    """

    position_frd_m: tuple[float, float, float] = field(
        (0.174, 0.174, -0.06), vector(3), "hub position about the centre of mass, FRD, m"
    )
    spin: str = field("ccw", choice("ccw", "cw"), "seen from where the thrust points")
    km_m: float = field(0.016, number(-1.0, 1.0), "reaction torque / thrust, m (> 0 for ccw)")
    max_thrust_n: float = field(8.54858, _POSITIVE, "largest thrust, N")
    min_thrust_n: float = field(0.0, number(0.0), "smallest thrust, N")
    axis_frd: tuple[float, float, float] = field(
        (0.0, 0.0, -1.0), _unit_vector, "thrust direction, unit vector, FRD"
    )
    time_constant_up_s: float = field(0.0125, number(0.0), "motor time constant, speeding up, s")
    time_constant_down_s: float = field(0.025, number(0.0), "motor time constant, slowing, s")
    name: str = field("", string, "a label, e.g. front_right")

    def __post_init__(self) -> None:
        check_fields(self)
        self.cross_check()

    def cross_check(self) -> None:
        """The rules between keys: ``min_thrust_n < max_thrust_n``, ``km_m``'s sign is ``spin``'s.

        Raises
        ------
        configs.schema.FieldError
            A :class:`ValueError` naming the key.
        """
        if not self.min_thrust_n < self.max_thrust_n:
            raise FieldError(
                "min_thrust_n",
                f"must be < max_thrust_n = {self.max_thrust_n:g}, got {self.min_thrust_n:g}",
            )
        if (self.spin == "ccw" and self.km_m < 0.0) or (self.spin == "cw" and self.km_m > 0.0):
            sign = ">= 0" if self.spin == "ccw" else "<= 0"
            raise FieldError(
                "km_m",
                f"must be {sign} for a {self.spin} rotor (PX4's CA_ROTORi_KM: positive for ccw, "
                f"negative for cw), got {self.km_m:g}",
            )


@dataclass(frozen=True)
class CostScales:
    """Bryson's rule for the running cost ``½ ∫ xᵀQx + uᵀRu dt``: each weight is 1/scale².

    A state's scale is the deviation that costs as much as any other state's scale; the default
    scales round the paper's Q of eq. (24) (``diag(50, 50, 10, 10, 10, 10, 40, 40, 10, 10, 10, 5)``
    for the Flying Platform, i.e. 0.14 m, 0.32 m, 0.32 m/s, 0.16 rad, 0.32 rad, 0.32 rad/s, 0.45
    rad/s) to 0.15 and 0.3, so that both vehicles weigh their errors alike. Each rotor's scale is
    ``thrust_scale`` times its smaller headroom about the hover trim, ``min(T_trim − T_min,
    T_max − T_trim)``: the largest deviation it can make both ways.

    Attributes
    ----------
    position_scale_m
        North, east, down, m.
    velocity_scale_m_s
        North, east, down, m/s.
    attitude_scale_rad
        Roll, pitch, yaw, rad.
    rates_scale_rad_s
        p, q, r, rad/s.
    thrust_scale
        Fraction of each rotor's smaller headroom about the trim, > 0 (smaller: inputs dearer).
    """

    position_scale_m: tuple[float, float, float] = field(
        (0.15, 0.15, 0.3), vector(3, 0.0, open_lo=True), "north, east, down, m"
    )
    velocity_scale_m_s: tuple[float, float, float] = field(
        (0.3, 0.3, 0.3), vector(3, 0.0, open_lo=True), "north, east, down, m/s"
    )
    attitude_scale_rad: tuple[float, float, float] = field(
        (0.15, 0.15, 0.3), vector(3, 0.0, open_lo=True), "roll, pitch, yaw, rad"
    )
    rates_scale_rad_s: tuple[float, float, float] = field(
        (0.3, 0.3, 0.45), vector(3, 0.0, open_lo=True), "p, q, r, rad/s"
    )
    thrust_scale: float = field(1.0, _POSITIVE, "fraction of each rotor's smaller headroom")

    def __post_init__(self) -> None:
        check_fields(self)


def _rotor_table(v: Any) -> tuple[RotorParams, ...]:
    """A non-empty list of :class:`RotorParams` (``configs.vehicle`` builds them from
    ``[[vehicle.rotors]]``)."""
    if not isinstance(v, list | tuple) or not v or not all(isinstance(r, RotorParams) for r in v):
        raise ValueError(f"expected one or more rotors ([[vehicle.rotors]] tables), got {v!r}")
    return tuple(v)


def _cost_scales(v: Any) -> CostScales:
    if not isinstance(v, CostScales):
        raise ValueError(f"expected the [vehicle.cost] table, got {v!r}")
    return v


_X500_ROTORS = (
    RotorParams((0.174, 0.174, -0.06), "ccw", 0.016, name="front_right"),
    RotorParams((-0.174, -0.174, -0.06), "ccw", 0.016, name="rear_left"),
    RotorParams((0.174, -0.174, -0.06), "cw", -0.016, name="front_left"),
    RotorParams((-0.174, 0.174, -0.06), "cw", -0.016, name="rear_right"),
)


@dataclass(frozen=True)
class MultirotorParams:
    """Physical parameters of a multirotor, SI units (the names say which).

    The defaults are PX4's Gazebo x500 and equal ``configs/x500.toml`` (a test checks it);
    ``docs/model.md`` gives the sources. Positions are FRD from the centre of mass.

    Attributes
    ----------
    mass_kg
        Total mass, kg.
    gravity_m_s2
        Gravitational acceleration, m/s².
    inertia_kg_m2
        Diagonal of the inertia tensor about the centre of mass, J_xx, J_yy, J_zz, FRD, kg·m².
    inertia_products_kg_m2
        Its off-diagonal elements J_xy, J_xz, J_yz (tensor elements, as SDF's ixy, ixz, iyz),
        FRD, kg·m²; zero for a vehicle symmetric about its body planes.
    drag_n_s_m
        Linear drag of the whole vehicle on its air-relative velocity, along body x, y, z,
        N per m/s (the rotors' blade-flapping drag, lumped at the centre of mass).
    max_tilt_rad
        Bound on roll and pitch that the controller keeps for all t (two constraint rows of
        :meth:`Multirotor.input_constraints`), rad; 0 leaves attitude unconstrained. Thrust
        bounds alone let a multirotor plan any tilt (the linear model's horizontal acceleration
        is ``g θ`` whatever θ): a 7 m set-point step then plans 100° of pitch. The default,
        20°, keeps the plans where the hover linearisation holds (cos 20° = 0.94).
    rotors
        The rotors, in PX4's motor order.
    cost
        The Bryson scales of Q and R.

    Raises
    ------
    configs.schema.FieldError
        A :class:`ValueError` naming the key: a value out of range, an inertia that is not
        positive definite, a geometry that is not fully actuated or cannot hover
        (:func:`hover_allocation`).
    """

    mass_kg: float = field(2.0, _POSITIVE, "total mass, kg")
    gravity_m_s2: float = field(9.81, _POSITIVE, "gravitational acceleration, m/s²")
    inertia_kg_m2: tuple[float, float, float] = field(
        (0.02167, 0.02167, 0.04), vector(3, 0.0, open_lo=True), "J_xx, J_yy, J_zz, FRD, kg·m²"
    )
    inertia_products_kg_m2: tuple[float, float, float] = field(
        (0.0, 0.0, 0.0), vector(3), "J_xy, J_xz, J_yz (tensor elements), FRD, kg·m²"
    )
    drag_n_s_m: tuple[float, float, float] = field(
        (0.244, 0.244, 0.0), vector(3, 0.0), "linear drag along body x, y, z, N per m/s"
    )
    max_tilt_rad: float = field(
        0.35,
        number(0.0, math.pi / 2, open_hi=True),
        "the MPC keeps |roll| and |pitch| within this for all t, rad; 0: no such rows",
    )
    rotors: tuple[RotorParams, ...] = field(_X500_ROTORS, _rotor_table, "the rotors, PX4's order")
    cost: CostScales = field(CostScales(), _cost_scales, "Bryson scales of Q and R")

    def __post_init__(self) -> None:
        check_fields(self)
        self.cross_check()

    @property
    def inertia_tensor_kg_m2(self) -> FloatArray:
        """The (3, 3) inertia tensor about the centre of mass, FRD, kg·m²."""
        jxx, jyy, jzz = self.inertia_kg_m2
        jxy, jxz, jyz = self.inertia_products_kg_m2
        return np.array([[jxx, jxy, jxz], [jxy, jyy, jyz], [jxz, jyz, jzz]])

    def cross_check(self) -> None:
        """The rules between keys: a positive definite inertia; a geometry that is fully
        actuated in thrust, roll, pitch and yaw and can hover (:func:`hover_allocation`).

        Raises
        ------
        configs.schema.FieldError
            A :class:`ValueError` naming the key (``rotors``, ``rotors[i].max_thrust_n``, ...).
        """
        if len(self.rotors) > MAX_ROTORS:
            raise FieldError(
                "rotors",
                f"{len(self.rotors)} rotors: at most {MAX_ROTORS} (PX4's pass-through control"
                " group 0 and the tick log's input field hold 8)",
            )
        eigenvalues = np.linalg.eigvalsh(self.inertia_tensor_kg_m2)
        if not eigenvalues.min() > 0.0:
            raise FieldError(
                "inertia_products_kg_m2",
                f"the inertia tensor must be positive definite; its principal moments are "
                f"{', '.join(f'{e:.4g}' for e in eigenvalues)} kg·m²",
            )
        hover_allocation(self)


MAX_ROTORS = 8
"""Rotors a vehicle may have: the motors of one SET_ACTUATOR_CONTROL_TARGET group."""


def rotor_effectiveness(rotors: tuple[RotorParams, ...]) -> FloatArray:
    """The wrench of each rotor per newton of its thrust.

    Column ``i`` is ``(a_i, r_i × a_i − k_m,i a_i)``: the force (FRD, N/N) and the moment about
    the centre of mass (FRD, N·m/N = m) of one newton of rotor ``i``'s thrust; PX4's
    ``ActuatorEffectivenessRotors`` with ``ct = 1`` (PX4 orders the rows moment first).

    Returns
    -------
    numpy.ndarray
        (6, N): rows force x, y, z then moment x, y, z, FRD.
    """
    matrix = np.zeros((6, len(rotors)))
    for i, rotor in enumerate(rotors):
        axis = np.asarray(rotor.axis_frd, dtype=np.float64)
        axis /= np.linalg.norm(axis)
        position = np.asarray(rotor.position_frd_m, dtype=np.float64)
        matrix[:3, i] = axis
        matrix[3:, i] = np.cross(position, axis) - rotor.km_m * axis
    return matrix


def _rotor_label(i: int, rotor: RotorParams) -> str:
    name = f" ({rotor.name})" if rotor.name else ""
    return f"rotors[{i}]{name}"


def _tied_combination(weights: FloatArray) -> str:
    """``"yaw moment = 0.016·thrust"`` for a left null vector ``w`` of the 4×N effectiveness
    (``wᵀ (thrust, roll, pitch, yaw moment) = 0`` for every allocation), solved for its largest
    component."""
    j = int(np.argmax(np.abs(weights)))
    weights = -weights / weights[j]
    terms = []
    for k, (w, axis) in enumerate(zip(weights, _AXES, strict=True)):
        if k != j and abs(w) > 1e-6:
            terms.append(f"{'−' if w < 0 else '+'} {abs(w):.3g}·{axis}")
    if not terms:
        return f"{_AXES[j]} = 0"
    text = " ".join(terms)
    return f"{_AXES[j]} = {text[2:] if text.startswith('+') else '−' + text[2:]}"


def hover_allocation(params: MultirotorParams) -> FloatArray:
    """The hover trim: the least-norm rotor thrusts that hold the vehicle still, N, shape (N,).

    Solves ``E T = (0, 0, −m g, 0, 0, 0)`` (the rotors carry the weight, no net moment and, with
    tilted rotors, no net horizontal force) for the ``T`` of least Euclidean norm, ``E`` the
    6×N :func:`rotor_effectiveness`, and checks it.

    Raises
    ------
    configs.schema.FieldError
        A :class:`ValueError` naming why:

        * ``rotors``: not fully actuated — the 4×N rows of thrust (−F_z) and roll, pitch and yaw
          moment have rank < 4 (fewer than 4 rotors, all spinning the same way, every ``km_m``
          zero, all rotors on one line...): the message gives the combination the geometry
          fixes at 0, and why if it can tell;
        * ``rotors``: the weight cannot be carried without a net horizontal force or moment
          (tilted rotors that cannot cancel);
        * ``rotors[i].max_thrust_n`` / ``rotors[i].min_thrust_n``: the trim of rotor ``i`` lies
          outside its ``[min_thrust_n, max_thrust_n]``.
    """
    rotors = params.rotors
    n = len(rotors)
    matrix = rotor_effectiveness(rotors)
    # Rows thrust (up), roll, pitch, yaw; each row scaled to unit norm so that the rank test
    # does not depend on the arm length in metres.
    rows = np.vstack((-matrix[2], matrix[3:]))
    norms = np.linalg.norm(rows, axis=1)
    scaled = rows / np.where(norms > 0.0, norms, 1.0)[:, None]
    left, singular, _ = np.linalg.svd(scaled)
    rank = int(np.sum(singular > _RANK_TOLERANCE * max(1.0, float(singular.max(initial=0.0)))))
    if rank < 4:
        null = left[:, rank] / np.where(norms > 0.0, norms, 1.0)
        spins = {r.spin for r in rotors}
        if n < 4:
            why = f"{n} rotor{'s' if n != 1 else ''}: at least 4 are needed"
        elif all(r.km_m == 0.0 for r in rotors):
            why = "every km_m is 0: no reaction torque, so no yaw moment"
        elif len(spins) == 1:
            why = (
                f"all rotors spin {rotors[0].spin}: their reaction torques add up, so the yaw "
                "moment is tied to the thrust"
            )
        else:
            why = "check the positions and axes: rotors on one line give no moment about it"
        raise FieldError(
            "rotors",
            f"not fully actuated in thrust, roll, pitch and yaw: the thrust/moment effectiveness "
            f"has rank {rank} of 4, every allocation gives {_tied_combination(null)} ({why})",
        )
    wrench = np.array([0.0, 0.0, -params.mass_kg * params.gravity_m_s2, 0.0, 0.0, 0.0])
    trim, *_ = np.linalg.lstsq(matrix, wrench, rcond=None)
    residual = matrix @ trim - wrench
    if np.abs(residual).max() > 1e-9 * params.mass_kg * params.gravity_m_s2:
        raise FieldError(
            "rotors",
            "cannot hover: no allocation carries the weight without a net horizontal force or "
            f"moment (best residual force {residual[:3].round(4).tolist()} N, moment "
            f"{residual[3:].round(4).tolist()} N·m); check the rotor axes",
        )
    for key, what in (("max_thrust_n", "more than"), ("min_thrust_n", "less than")):
        sign = 1.0 if key == "max_thrust_n" else -1.0
        bad = [i for i, r in enumerate(rotors) if sign * (trim[i] - getattr(r, key)) > 0.0]
        if bad:
            i = bad[0]
            others = ", ".join(f"rotors[{j}]" for j in bad[1:])
            also = f"; also {others}" if others else ""
            raise FieldError(
                f"rotors[{i}].{key}",
                f"cannot hover: the least-norm hover allocation of m g = "
                f"{params.mass_kg * params.gravity_m_s2:.4g} N asks {trim[i]:.4g} N of "
                f"{_rotor_label(i, rotors[i])}, {what} its {key} {getattr(rotors[i], key):.4g} N"
                f"{also}",
            )
    return np.asarray(trim, dtype=np.float64)


def _rotation_frd_to_ned(roll: float, pitch: float, yaw: float) -> FloatArray:
    """R = R_z(yaw) R_y(pitch) R_x(roll), body FRD → NED."""
    s_r, c_r = math.sin(roll), math.cos(roll)
    s_p, c_p = math.sin(pitch), math.cos(pitch)
    s_y, c_y = math.sin(yaw), math.cos(yaw)
    return np.array(
        [
            [c_y * c_p, c_y * s_p * s_r - s_y * c_r, c_y * s_p * c_r + s_y * s_r],
            [s_y * c_p, s_y * s_p * s_r + c_y * c_r, s_y * s_p * c_r - c_y * s_r],
            [-s_p, c_p * s_r, c_p * c_r],
        ]
    )


def _skew(vector: FloatArray) -> FloatArray:
    """The matrix [a]× with [a]× b = a × b."""
    return np.array(
        [
            [0.0, -vector[2], vector[1]],
            [vector[2], 0.0, -vector[0]],
            [-vector[1], vector[0], 0.0],
        ]
    )


class Multirotor:
    """Nonlinear dynamics, hover linearisation, cost and thrust limits of a multirotor.

    Forces and moments on the rigid body (``docs/model.md``, "Multirotors"):

    * rotor thrust: the wrench ``E u`` of :attr:`effectiveness` (force and moment in FRD);
    * gravity ``m g`` along NED +z at the centre of mass;
    * linear drag ``−D Rᵀ (v − w)`` (FRD), ``D = diag(drag_n_s_m)``, ``w`` the wind;
    * optional disturbances: an external force (NED) and torque (FRD).

    Left out: rotor gyroscopic moments and inertia, thrust changes with inflow (climb, ground
    effect), motor lag (:attr:`time_constants_up_s` and :attr:`time_constants_down_s` are for
    the simulator).

    Parameters
    ----------
    params
        The physical parameters; ``None``: ``MultirotorParams()``, the x500 of
        ``configs/x500.toml``. Their validation (``MultirotorParams.__post_init__``) has
        already refused a geometry that is not fully actuated or cannot hover.
    """

    n_states: int = 12

    def __init__(self, params: MultirotorParams | None = None) -> None:
        self.params: MultirotorParams = params if params is not None else MultirotorParams()
        p = self.params
        self.n_inputs: int = len(p.rotors)
        """N, the number of rotors (and of inputs)."""
        self._effectiveness = rotor_effectiveness(p.rotors)
        self._trim = hover_allocation(p)
        self._inertia = p.inertia_tensor_kg_m2
        self._inertia_inv = np.linalg.inv(self._inertia)
        self._drag = np.asarray(p.drag_n_s_m, dtype=np.float64)
        self._min_thrust = np.array([r.min_thrust_n for r in p.rotors])
        self._max_thrust = np.array([r.max_thrust_n for r in p.rotors])

    # ------------------------------------------------------------------ geometry
    @property
    def hover_thrust_n(self) -> FloatArray:
        """Hover thrust of each rotor (the least-norm trim), N, shape (N,)."""
        return self._trim.copy()

    @property
    def effectiveness(self) -> FloatArray:
        """(6, N) wrench per newton of each rotor's thrust: rows force x, y, z (N/N) and moment
        x, y, z (N·m/N) in FRD about the centre of mass (:func:`rotor_effectiveness`)."""
        return self._effectiveness.copy()

    @property
    def rotor_positions_frd_m(self) -> FloatArray:
        """(N, 3) hub positions, FRD about the centre of mass, m; rows in PX4's motor order."""
        return np.array([r.position_frd_m for r in self.params.rotors])

    @property
    def rotor_axes_frd(self) -> FloatArray:
        """(N, 3) unit thrust directions, FRD (``(0, 0, -1)``: up)."""
        return self._effectiveness[:3].T.copy()

    @property
    def rotor_spins(self) -> tuple[str, ...]:
        """``"ccw"`` / ``"cw"`` of each rotor, seen from where its thrust points."""
        return tuple(r.spin for r in self.params.rotors)

    @property
    def moment_ratios_m(self) -> FloatArray:
        """(N,) signed torque/thrust ratio k_m of each rotor, m: PX4's ``CA_ROTORi_KM``."""
        return np.array([r.km_m for r in self.params.rotors])

    @property
    def time_constants_up_s(self) -> FloatArray:
        """(N,) first-order motor time constant when speeding up, s (simulator only)."""
        return np.array([r.time_constant_up_s for r in self.params.rotors])

    @property
    def time_constants_down_s(self) -> FloatArray:
        """(N,) first-order motor time constant when slowing down, s (simulator only)."""
        return np.array([r.time_constant_down_s for r in self.params.rotors])

    def thrust_limits_n(self) -> tuple[FloatArray, FloatArray]:
        """Absolute thrust limits of each rotor, N: ``(min (N,), max (N,))``."""
        return self._min_thrust.copy(), self._max_thrust.copy()

    def trim_input(self) -> FloatArray:
        """Hover input: the absolute rotor thrusts :attr:`hover_thrust_n`, N, shape (N,)."""
        return self._trim.copy()

    def thrust_to_wrench(self, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Rotor thrusts (N,), N → ``(force_frd_n (3,), moment_frd_nm (3,))`` about the CoM."""
        wrench = self._effectiveness @ np.asarray(u, dtype=np.float64)
        return wrench[:3], wrench[3:]

    def px4_geometry_params(self) -> dict[str, int | float]:
        """The geometry as PX4 ≥ 1.14 parameters: ``CA_ROTOR_COUNT`` and, per rotor ``i``,
        ``CA_ROTORi_PX/PY/PZ`` (m), ``CA_ROTORi_KM`` and ``CA_ROTORi_AX/AY/AZ``."""
        out: dict[str, int | float] = {"CA_ROTOR_COUNT": self.n_inputs}
        for i, rotor in enumerate(self.params.rotors):
            for axis, value in zip("XYZ", rotor.position_frd_m, strict=True):
                out[f"CA_ROTOR{i}_P{axis}"] = value
            out[f"CA_ROTOR{i}_KM"] = rotor.km_m
            for axis, value in zip("XYZ", self._effectiveness[:3, i], strict=True):
                out[f"CA_ROTOR{i}_A{axis}"] = float(value)
        return out

    # ------------------------------------------------------------------ dynamics
    def dynamics(
        self,
        x: FloatArray,
        u: FloatArray,
        wind_ned_m_s: FloatArray | None = None,
        force_ned_n: FloatArray | None = None,
        torque_frd_nm: FloatArray | None = None,
    ) -> FloatArray:
        """Nonlinear equations of motion ``ẋ = f(x, u)``, valid for any attitude but ±90° pitch.

        Parameters
        ----------
        x
            Absolute state (12,): NED position (m), NED velocity (m/s), roll, pitch, yaw (rad,
            ZYX), body rates p, q, r (rad/s, FRD).
        u
            Absolute rotor thrusts (N,), N, in the rotor table's order. Limits are not applied
            here (the simulator does).
        wind_ned_m_s
            Wind velocity (3,), NED, m/s; ``None`` for still air (acts through the drag only).
        force_ned_n
            External force on the centre of mass (3,), NED, N.
        torque_frd_nm
            External torque (3,), FRD, N·m.

        Returns
        -------
        numpy.ndarray
            ``ẋ`` (12,): velocity, acceleration (m/s², NED), Euler-angle rates (rad/s), body
            angular acceleration (rad/s², FRD).
        """
        p = self.params
        xs = np.asarray(x, dtype=np.float64)
        roll, pitch, yaw = float(xs[6]), float(xs[7]), float(xs[8])
        rate_p, rate_q, rate_r = float(xs[9]), float(xs[10]), float(xs[11])
        omega = xs[9:12]
        rotation = _rotation_frd_to_ned(roll, pitch, yaw)
        wrench = self._effectiveness @ np.asarray(u, dtype=np.float64)
        force_frd = wrench[:3]
        moment_frd = wrench[3:]
        if self._drag.any():
            air_ned = xs[3:6] if wind_ned_m_s is None else xs[3:6] - wind_ned_m_s
            force_frd = force_frd - self._drag * (rotation.T @ air_ned)
        force_ned = rotation @ force_frd
        if force_ned_n is not None:
            force_ned = force_ned + force_ned_n
        if torque_frd_nm is not None:
            moment_frd = moment_frd + torque_frd_nm
        # Euler's equations: J ω̇ = M − ω × J ω.
        omega_dot = self._inertia_inv @ (moment_frd - np.cross(omega, self._inertia @ omega))
        s_r, c_r = math.sin(roll), math.cos(roll)
        lateral = s_r * rate_q + c_r * rate_r
        c_p = math.cos(pitch)
        xdot = np.empty(12)
        xdot[0:3] = xs[3:6]
        xdot[3:6] = force_ned / p.mass_kg
        xdot[5] += p.gravity_m_s2
        # ZYX Euler kinematics.
        xdot[6] = rate_p + lateral * math.sin(pitch) / c_p
        xdot[7] = c_r * rate_q - s_r * rate_r
        xdot[8] = lateral / c_p
        xdot[9:12] = omega_dot
        return xdot

    # ------------------------------------------------------------------ linearisation
    def linearize(self) -> tuple[FloatArray, FloatArray]:
        """Jacobian of :meth:`dynamics` at hover, in the yaw-fixed (heading) frame.

        Computed analytically. At hover the rotors' force is ``F_0 = (0, 0, −m g)`` (FRD) and
        their moment 0; to first order ``R ≈ I + [(φ, θ, ψ)]×``, so the attitude enters the
        acceleration as ``−[F_0]× / m`` (``v̇_N = −g θ``, ``v̇_E = g φ``); the drag gives
        ``−D / m``; ``ω × J ω`` has no first-order term at ``ω = 0``; the Euler rates are ``ω``.
        Nothing depends on the heading (in still air), so this is the linearisation at any yaw
        ψ once position and velocity are in the heading frame and yaw is the deviation from ψ
        (``docs/conventions.md``). States and inputs are deviations from ``x = 0`` and
        :meth:`trim_input`.

        Returns
        -------
        A : numpy.ndarray
            (12, 12), 1/s.
        B : numpy.ndarray
            (12, N), state-rate per newton: rows 3–5 ``E_force / m``, rows 9–11
            ``J⁻¹ E_moment``.
        """
        p = self.params
        m = p.mass_kg
        hover_force = np.array([0.0, 0.0, -m * p.gravity_m_s2])
        A = np.zeros((12, 12))
        A[0:3, 3:6] = np.eye(3)
        A[3:6, 3:6] = -np.diag(self._drag) / m
        A[3:6, 6:9] = -_skew(hover_force) / m
        A[6:9, 9:12] = np.eye(3)
        B = np.zeros((12, self.n_inputs))
        B[3:6] = self._effectiveness[:3] / m
        B[9:12] = self._inertia_inv @ self._effectiveness[3:]
        return A, B

    # ------------------------------------------------------------------ cost
    def thrust_headroom_n(self) -> FloatArray:
        """(N,) each rotor's smaller headroom about the trim, ``min(T_trim − T_min, T_max −
        T_trim)``, N: the largest deviation it can make both ways."""
        headroom: FloatArray = np.minimum(
            self._trim - self._min_thrust, self._max_thrust - self._trim
        )
        return headroom

    def cost_matrices(self) -> tuple[FloatArray, FloatArray]:
        """Running-cost weights Q and R by Bryson's rule (:class:`CostScales`).

        The cost is ``½ ∫ xᵀQx + uᵀRu dt`` (eq. 1), Q and R diagonal with ``Q_kk = 1/s_k²``
        for the state scales ``s`` of ``params.cost`` and ``R_ii = 1/(thrust_scale · h_i)²``,
        ``h_i`` = :meth:`thrust_headroom_n`: a rotor swinging its whole symmetric range costs
        as much as a state off by its scale.

        Returns
        -------
        Q : numpy.ndarray
            (12, 12), SI units.
        R : numpy.ndarray
            (N, N), 1/N².
        """
        c = self.params.cost
        scales = np.concatenate(
            (c.position_scale_m, c.velocity_scale_m_s, c.attitude_scale_rad, c.rates_scale_rad_s)
        )
        Q = np.diag(1.0 / scales**2)
        R = np.diag(1.0 / (c.thrust_scale * self.thrust_headroom_n()) ** 2)
        return Q, R

    # ------------------------------------------------------------------ limits
    def input_limits(self) -> tuple[FloatArray, FloatArray]:
        """Thrust limits as deviations about the trim, N: ``(T_min − T_trim, T_max − T_trim)``,
        each (N,), ``lower < 0 < upper``."""
        return self._min_thrust - self._trim, self._max_thrust - self._trim

    def input_constraints(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Constraints ``lower ≤ C (x_dev, u_dev) ≤ upper`` (6c): each rotor within its thrust
        limits and, if ``max_tilt_rad > 0``, roll and pitch within ``±max_tilt_rad``.

        Returns
        -------
        C : numpy.ndarray
            (N + 2, 12 + N) (or (N, 12 + N) with ``max_tilt_rad = 0``): rows 0 … N−1 select
            the N inputs from ``(x (12), u (N))``, rows N and N+1 roll and pitch.
        lower, upper : numpy.ndarray
            Each (N + 2,) (or (N,)): the thrust limits as deviations about the trim, N
            (:meth:`input_limits`), then ``∓max_tilt_rad``, rad.
        """
        n, m = self.n_states, self.n_inputs
        tilt = self.params.max_tilt_rad
        rows = m + 2 if tilt > 0.0 else m
        C = np.zeros((rows, n + m))
        C[:m, n:] = np.eye(m)
        lower, upper = self.input_limits()
        if tilt > 0.0:
            C[m, 6] = C[m + 1, 7] = 1.0
            lower = np.concatenate((lower, [-tilt, -tilt]))
            upper = np.concatenate((upper, [tilt, tilt]))
        return C, lower, upper
