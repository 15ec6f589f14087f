"""The Flying Platform: a first-principles rigid-body model of the paper's test vehicle.

Section V-A of the paper: about 8 kg, three electric ducted fans of 40 N on a frame of about
1 m, the thrust of each fan vectored by two flaps under it, all fans spinning the same way, an
open-loop unstable pole near 5 rad/s attributed to the fans redirecting crosswind. This module
is the one place that model lives: the controller linearises it (:meth:`FlyingPlatform.linearize`),
the simulator integrates it (:meth:`FlyingPlatform.dynamics`), the daemon maps its inputs to the
actuators (:meth:`FlyingPlatform.thrust_to_actuators`).

Frames, units and the state and input order follow ``docs/conventions.md``:

* state ``x = (position_ned_m (3), velocity_ned_m_s (3), (roll, pitch, yaw)_rad, rates_frd_rad_s)``,
  ZYX Euler angles, body rates ``(p, q, r)`` in FRD;
* input ``u = (T_1, T_2, T_3)``, ``T_i = (T_i1, T_i2, T_i3)`` the thrust vector of fan ``i`` in
  the body frame: the force fan ``i`` exerts on the body is ``(T_i1, T_i2, -T_i3)`` in FRD.

Every parameter, its value and its reasoning are in ``docs/model.md``; the values are in
``configs/flying_platform.toml``, which :mod:`configs.vehicle` reads (this module reads no file;
:class:`FlyingPlatformParams` declares its checks in field metadata, :mod:`configs.schema`).

Length: the parameters with their checks, the nonlinear model, its analytic linearisation,
the cost and limits and the actuator map are one vehicle (docs/model.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from configs.schema import FieldError, check_fields, field, number, vector

__all__ = ["FlyingPlatform", "FlyingPlatformParams"]

FloatArray = NDArray[np.float64]

_POSITIVE = number(0.0, open_lo=True)
_FINITE = number()


@dataclass(frozen=True)
class FlyingPlatformParams:
    """Physical parameters of the Flying Platform, SI units (the names say which).

    The defaults equal ``configs/flying_platform.toml`` (a test checks it); ``docs/model.md``
    gives the reasoning behind every value. Positions are in the body frame FRD with the origin
    at the centre of mass, so a positive ``..._z_m`` is *below* the centre of mass.

    Attributes
    ----------
    mass_kg
        Total mass, kg (paper: "roughly 8 kg").
    gravity_m_s2
        Gravitational acceleration, m/s².
    inertia_kg_m2
        Principal moments of inertia about body x, y, z, kg·m² (from a mass budget).
    fan_circle_radius_m
        Radius of the circle through the three duct axes, m.
    fan_azimuth_rad
        Azimuth of each duct axis, rad, measured in the body x–y plane from body x towards
        body y (fan 1 forward, fans 2 and 3 at ±120°).
    thrust_point_z_m
        Height of the point where the (vectored) thrust acts: the flap hinges below the
        nozzle exit, FRD z, m (positive: below the centre of mass).
    duct_lip_z_m
        Height of the duct inlet lips, where the inflow is turned into the duct axis and the
        momentum drag acts, FRD z, m (negative: above the centre of mass).
    max_fan_thrust_n
        Maximum thrust of one fan, N (paper: 40 N).
    flap_limit_rad
        Maximum flap deflection ψ_max, rad (paper: 12°).
    flap_ratio_c1
        c_1 of eq. (22): flap-1 angle / thrust angle in the body x–z plane, dimensionless.
    flap_ratio_c2
        c_2 of eq. (23): flap-2 angle / thrust angle in the body y–z plane, dimensionless.
    duct_mass_flow_hover_kg_s
        Air mass flow through one duct at hover thrust, kg/s; the momentum drag of a duct is
        this times the crosswind at its lip, N per m/s. Scales with sqrt(thrust).
    crosswind_moment_hover_n_m_per_m_s
        Lumped crosswind moment of one duct at hover thrust, N·m per m/s of crosswind at its
        lip; it tilts the vehicle towards the crosswind's direction of travel and sets the
        unstable pole. Scales with sqrt(thrust).
    rotor_angular_momentum_hover_n_m_s
        Angular momentum of one fan rotor at hover speed, N·m·s, along body +z (all rotors
        spin clockwise seen from above). Scales with sqrt(thrust).
    reaction_torque_m
        Residual reaction torque of one fan per newton of thrust away from hover, N·m/N = m;
        the stator vanes cancel the rotor's torque at hover thrust exactly.
    """

    mass_kg: float = field(8.0, _POSITIVE, "total mass, kg")
    gravity_m_s2: float = field(9.81, _POSITIVE, "gravitational acceleration, m/s²")
    inertia_kg_m2: tuple[float, float, float] = field(
        (0.34, 0.34, 0.65), vector(3, 0.0, open_lo=True), "principal inertia about x, y, z, kg·m²"
    )
    fan_circle_radius_m: float = field(0.35, _POSITIVE, "radius of the duct-axis circle, m")
    fan_azimuth_rad: tuple[float, float, float] = field(
        (0.0, 2.0943951023931953, 4.1887902047863905), vector(3), "azimuth of each duct axis, rad"
    )
    thrust_point_z_m: float = field(0.14, _FINITE, "thrust point (flap hinges), FRD z, m")
    duct_lip_z_m: float = field(-0.08, _FINITE, "duct inlet lips, FRD z, m")
    max_fan_thrust_n: float = field(40.0, _POSITIVE, "maximum thrust of one fan, N")
    flap_limit_rad: float = field(
        0.20943951023931956,
        number(0.0, math.pi / 2, open_lo=True, open_hi=True),
        "maximum flap deflection ψ_max, rad",
    )
    flap_ratio_c1: float = field(2.1213203435596424, _POSITIVE, "c_1: flap-1 / thrust angle")
    flap_ratio_c2: float = field(1.5, _POSITIVE, "c_2: flap-2 / thrust angle")
    duct_mass_flow_hover_kg_s: float = field(
        0.55, number(0.0), "air mass flow through one duct at hover, kg/s"
    )
    crosswind_moment_hover_n_m_per_m_s: float = field(
        1.3, _FINITE, "crosswind moment of one duct at hover, N·m per m/s"
    )
    rotor_angular_momentum_hover_n_m_s: float = field(
        0.15, _FINITE, "angular momentum of one rotor at hover, N·m·s"
    )
    reaction_torque_m: float = field(0.002, _FINITE, "residual reaction torque per N, m")

    def __post_init__(self) -> None:
        check_fields(self)
        self.cross_check()

    def cross_check(self) -> None:
        """The rules between parameters: the fans can lift the vehicle.

        Raises
        ------
        configs.schema.FieldError
            A :class:`ValueError` naming the parameter (``key``).
        """
        hover_n = self.mass_kg * self.gravity_m_s2 / 3.0
        if not hover_n < self.max_fan_thrust_n:
            raise FieldError(
                "max_fan_thrust_n", f"must exceed the hover thrust m g / 3 = {hover_n:.3f} N"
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


class FlyingPlatform:
    """Nonlinear dynamics, hover linearisation, cost and limits of the Flying Platform.

    Forces and moments acting on the rigid body (details and reasoning in ``docs/model.md``):

    * fan thrust: fan ``i`` exerts ``(T_i1, T_i2, -T_i3)`` (FRD) at its thrust point
      ``(R cos α_i, R sin α_i, thrust_point_z_m)``;
    * gravity ``m g`` along NED +z at the centre of mass;
    * ducted-fan momentum drag: each duct turns the crosswind at its inlet lip into its axis,
      a force ``-ṁ_i (v_c,x, v_c,y, 0)`` (FRD) at the lip ``(R cos α_i, R sin α_i,
      duct_lip_z_m)``, where ``v_c`` is the lip's velocity relative to the air, in FRD,
      rotation included, and ``ṁ_i = duct_mass_flow_hover_kg_s · sqrt(T_i3 / T_z)``;
    * crosswind moment of each duct: ``k_i (v_c,y, -v_c,x, 0)`` (FRD), with
      ``k_i = crosswind_moment_hover_n_m_per_m_s · sqrt(T_i3 / T_z)``: it tilts the thrust
      towards the crosswind's direction of travel, so it feeds horizontal speed back into
      horizontal acceleration; it is what makes the hover unstable with a real pole near
      5 rad/s;
    * fan reaction torque: cancelled at hover thrust by the stator vanes; a residual
      ``-reaction_torque_m · (T_i3 - T_z)`` about body z per fan;
    * rotor gyroscopic moment ``-ω × H``, ``H = (0, 0, Σ h_i)``,
      ``h_i = rotor_angular_momentum_hover_n_m_s · sqrt(T_i3 / T_z)``;
    * optional disturbances: wind, an external force (NED) and torque (FRD).

    Yaw: all fans spin the same way, so differential thrust gives no yaw authority; yaw is
    controlled by vectoring the thrust tangentially (``T_i1``, ``T_i2`` at the fan's lever arm).

    Parameters
    ----------
    params
        The physical parameters; ``None``: the defaults, ``FlyingPlatformParams()``, which
        equal the shipped ``configs/flying_platform.toml``.
    """

    n_states: int = 12
    n_inputs: int = 9

    def __init__(self, params: FlyingPlatformParams | None = None) -> None:
        self.params: FlyingPlatformParams = params if params is not None else FlyingPlatformParams()
        p = self.params
        self.hover_thrust_n: float = p.mass_kg * p.gravity_m_s2 / 3.0
        """Hover thrust T_z = m g / 3 of each fan, N."""
        azimuth = np.asarray(p.fan_azimuth_rad, dtype=np.float64)
        radius = p.fan_circle_radius_m
        self._fan_x_m: FloatArray = radius * np.cos(azimuth)
        self._fan_y_m: FloatArray = radius * np.sin(azimuth)
        self._thrust_points_frd_m: FloatArray = np.column_stack(
            (self._fan_x_m, self._fan_y_m, np.full(3, p.thrust_point_z_m))
        )
        self._lip_points_frd_m: FloatArray = np.column_stack(
            (self._fan_x_m, self._fan_y_m, np.full(3, p.duct_lip_z_m))
        )
        self._fan_xy: tuple[tuple[float, float], ...] = tuple(
            (float(fx), float(fy)) for fx, fy in zip(self._fan_x_m, self._fan_y_m, strict=True)
        )
        self._inertia: FloatArray = np.asarray(p.inertia_kg_m2, dtype=np.float64)
        self._inv_hover_n: float = 1.0 / self.hover_thrust_n

    # ------------------------------------------------------------------ geometry
    @property
    def thrust_points_frd_m(self) -> FloatArray:
        """(3, 3) points where each fan's thrust acts, rows = fans, FRD about the CoM, m."""
        return self._thrust_points_frd_m.copy()

    @property
    def lip_points_frd_m(self) -> FloatArray:
        """(3, 3) duct inlet-lip points (momentum drag), rows = fans, FRD about the CoM, m."""
        return self._lip_points_frd_m.copy()

    def trim_input(self) -> FloatArray:
        """Hover input: absolute thrust vectors ``(0, 0, T_z)`` for each fan, N, shape (9,)."""
        return np.tile(np.array([0.0, 0.0, self.hover_thrust_n]), 3)

    # ------------------------------------------------------------------ dynamics
    def dynamics(
        self,
        x: FloatArray,
        u: FloatArray,
        wind_ned_m_s: FloatArray | None = None,
        force_ned_n: FloatArray | None = None,
        torque_frd_nm: FloatArray | None = None,
    ) -> FloatArray:
        """Nonlinear equations of motion ``ẋ = f(x, u)``, valid for any yaw.

        Parameters
        ----------
        x
            Absolute state (12,): NED position (m), NED velocity (m/s), roll, pitch, yaw (rad,
            ZYX), body rates p, q, r (rad/s, FRD).
        u
            Absolute thrust vectors (9,) ``(T_11, T_12, T_13, T_21, ..., T_33)``, N, body frame
            (``T_i3 > 0`` lifts). Actuator limits are not applied here (the simulator does).
        wind_ned_m_s
            Wind velocity (3,), NED, m/s; ``None`` for still air.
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
        # Plain-float arithmetic: this runs thousands of times per simulated second, and
        # numpy's per-call overhead on 3-vectors would dominate.
        p = self.params
        (_, _, _, vn, ve, vd, roll, pitch, yaw, rate_p, rate_q, rate_r) = np.asarray(
            x, dtype=np.float64
        ).tolist()
        thrust = np.asarray(u, dtype=np.float64).tolist()
        s_r, c_r = math.sin(roll), math.cos(roll)
        s_p, c_p = math.sin(pitch), math.cos(pitch)
        s_y, c_y = math.sin(yaw), math.cos(yaw)
        # Body FRD -> NED, R = Rz(yaw) Ry(pitch) Rx(roll).
        r11, r12, r13 = c_y * c_p, c_y * s_p * s_r - s_y * c_r, c_y * s_p * c_r + s_y * s_r
        r21, r22, r23 = s_y * c_p, s_y * s_p * s_r + c_y * c_r, s_y * s_p * c_r - c_y * s_r
        r31, r32, r33 = -s_p, c_p * s_r, c_p * c_r
        an, ae, ad = vn, ve, vd
        if wind_ned_m_s is not None:
            an, ae, ad = an - wind_ned_m_s[0], ae - wind_ned_m_s[1], ad - wind_ned_m_s[2]
        # Air-relative velocity in FRD: Rᵀ v_air (only the horizontal part enters).
        air_x = r11 * an + r21 * ae + r31 * ad
        air_y = r12 * an + r22 * ae + r32 * ad

        lz = p.duct_lip_z_m
        tz = p.thrust_point_z_m
        mdot_hover = p.duct_mass_flow_hover_kg_s
        k_hover = p.crosswind_moment_hover_n_m_per_m_s
        t_hover = self.hover_thrust_n
        fx = fy = fz = 0.0
        mx = my = mz = 0.0
        scale_sum = 0.0
        for i in range(3):
            t1, t2, t3 = thrust[3 * i], thrust[3 * i + 1], thrust[3 * i + 2]
            px, py = self._fan_xy[i]
            scale = math.sqrt(t3 * self._inv_hover_n) if t3 > 0.0 else 0.0
            scale_sum += scale
            # Crosswind at the lip: horizontal FRD part of v_air + ω × r_lip.
            cross_x = air_x + rate_q * lz - rate_r * py
            cross_y = air_y + rate_r * px - rate_p * lz
            drag_x = -mdot_hover * scale * cross_x
            drag_y = -mdot_hover * scale * cross_y
            k_cw = k_hover * scale
            fx += t1 + drag_x
            fy += t2 + drag_y
            fz -= t3
            # r_T × (t1, t2, -t3) + r_lip × (drag_x, drag_y, 0) + crosswind moment.
            mx += -py * t3 - tz * t2 - lz * drag_y + k_cw * cross_y
            my += tz * t1 + px * t3 + lz * drag_x - k_cw * cross_x
            mz += px * (t2 + drag_y) - py * (t1 + drag_x) - p.reaction_torque_m * (t3 - t_hover)
        # Gyroscopic moment of the rotors, -ω × H with H = (0, 0, h).
        h_rotor = p.rotor_angular_momentum_hover_n_m_s * scale_sum
        mx -= rate_q * h_rotor
        my += rate_p * h_rotor
        if torque_frd_nm is not None:
            mx += float(torque_frd_nm[0])
            my += float(torque_frd_nm[1])
            mz += float(torque_frd_nm[2])
        an_ = r11 * fx + r12 * fy + r13 * fz
        ae_ = r21 * fx + r22 * fy + r23 * fz
        ad_ = r31 * fx + r32 * fy + r33 * fz
        if force_ned_n is not None:
            an_ += float(force_ned_n[0])
            ae_ += float(force_ned_n[1])
            ad_ += float(force_ned_n[2])
        inv_m = 1.0 / p.mass_kg
        jx, jy, jz = p.inertia_kg_m2
        # ZYX Euler kinematics.
        lateral = s_r * rate_q + c_r * rate_r
        return np.array(
            [
                vn,
                ve,
                vd,
                an_ * inv_m,
                ae_ * inv_m,
                ad_ * inv_m + p.gravity_m_s2,
                rate_p + lateral * s_p / c_p,
                c_r * rate_q - s_r * rate_r,
                lateral / c_p,
                # Euler's equations, J diagonal: J ω̇ = M - ω × J ω.
                (mx - (jz - jy) * rate_q * rate_r) / jx,
                (my - (jx - jz) * rate_r * rate_p) / jy,
                (mz - (jy - jx) * rate_p * rate_q) / jz,
            ]
        )

    # ------------------------------------------------------------------ linearisation
    def linearize(self) -> tuple[FloatArray, FloatArray]:
        """Jacobian of :meth:`dynamics` at hover, in the yaw-fixed (heading) frame.

        Computed analytically. The model has no preferred heading (in still air), so the
        Jacobian at yaw 0 is the linearisation about hover at any heading ψ once position and
        velocity are expressed in the heading frame (rotated by ``R_z(ψ)ᵀ``) and yaw as the
        deviation from ψ (``docs/conventions.md``). States and inputs are deviations from
        ``x = 0`` and :meth:`trim_input`.

        Returns
        -------
        A : numpy.ndarray
            (12, 12), 1/s (rows and columns in the state order).
        B : numpy.ndarray
            (12, 9), state-rate per newton.
        """
        p = self.params
        m, g = p.mass_kg, p.gravity_m_s2
        inv_j = 1.0 / self._inertia
        flat = np.diag([1.0, 1.0, 0.0])  # horizontal projection in FRD
        # Crosswind moment: M = k S v_c with S (v_x, v_y, .) = (v_y, -v_x, 0).
        s_cw = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        mdot = p.duct_mass_flow_hover_kg_s
        k_cw = p.crosswind_moment_hover_n_m_per_m_s

        force_v = np.zeros((3, 3))
        force_w = np.zeros((3, 3))
        moment_v = np.zeros((3, 3))
        moment_w = np.zeros((3, 3))
        for lip in self._lip_points_frd_m:
            skew = _skew(lip)  # v_c = P (v + ω × r) = P (v - [r]× ω)
            drag_v = -mdot * flat
            drag_w = mdot * flat @ skew
            force_v += drag_v
            force_w += drag_w
            moment_v += skew @ drag_v + k_cw * s_cw @ flat
            moment_w += skew @ drag_w - k_cw * s_cw @ flat @ skew
        h_rotor = 3.0 * p.rotor_angular_momentum_hover_n_m_s
        moment_w += _skew(np.array([0.0, 0.0, h_rotor]))  # -ω × H = H × ω

        A = np.zeros((12, 12))
        A[0:3, 3:6] = np.eye(3)
        A[3, 7] = -g  # pitch up tilts the thrust backwards
        A[4, 6] = g  # roll right tilts it to the right
        A[3:6, 3:6] = force_v / m
        A[3:6, 9:12] = force_w / m
        A[6:9, 9:12] = np.eye(3)
        A[9:12, 3:6] = inv_j[:, None] * moment_v
        A[9:12, 9:12] = inv_j[:, None] * moment_w

        B = np.zeros((12, 9))
        for i, point in enumerate(self._thrust_points_frd_m):
            cols = slice(3 * i, 3 * i + 3)
            B[3:6, cols] = np.diag([1.0, 1.0, -1.0]) / m
            # ∂(r × (T1, T2, -T3)) / ∂(T1, T2, T3)
            dmoment = _skew(point) @ np.diag([1.0, 1.0, -1.0])
            dmoment[2, 2] -= p.reaction_torque_m
            B[9:12, cols] = inv_j[:, None] * dmoment
        return A, B

    # ------------------------------------------------------------------ cost
    def cost_matrices(self) -> tuple[FloatArray, FloatArray]:
        """Running-cost weights Q (eq. 24) and R (eqs. 25–26).

        Convention: the paper's cost is ``½ ∫ xᵀQx + uᵀRu dt`` (eq. 1) with Q exactly as
        printed in (24); R is chosen so that ``uᵀRu`` *equals* the sum of (25) and (26) for
        the input deviation ``u`` (so the ½ applies to both, as it does to Q). The sum over
        ``i ≠ j`` in (25) runs over ordered pairs (each unordered pair counted twice); (26) is
        read as ``0.01 Σ_i (2 T_i1² + T_i2²)``.

        Returns
        -------
        Q : numpy.ndarray
            (12, 12) ``diag(50, 50, 10, 10, 10, 10, 40, 40, 10, 10, 10, 5)``, SI units.
        R : numpy.ndarray
            (9, 9), symmetric positive definite, 1/N².
        """
        Q = np.diag([50.0, 50.0, 10.0, 10.0, 10.0, 10.0, 40.0, 40.0, 10.0, 10.0, 10.0, 5.0])
        ones = np.ones((3, 3))
        # 0.1 (Σ d_i / 3)² = dᵀ (0.1/9 · 11ᵀ) d ;
        # 0.1 Σ_{i≠j} ((d_i - d_j)/2)² = 0.05 Σ_{i<j} (d_i - d_j)² = 0.05 dᵀ (3I - 11ᵀ) d.
        r_vertical = 0.1 / 9.0 * ones + 0.05 * (3.0 * np.eye(3) - ones)
        R = np.zeros((9, 9))
        vertical = [2, 5, 8]
        R[np.ix_(vertical, vertical)] = r_vertical
        for i in range(3):
            R[3 * i, 3 * i] = 0.02  # 0.01 · 2 T_i1²
            R[3 * i + 1, 3 * i + 1] = 0.01  # 0.01 · T_i2²
        return Q, R

    # ------------------------------------------------------------------ limits
    def input_limits(self) -> tuple[FloatArray, FloatArray]:
        """Limits (21)–(23) on the input deviation about trim, N: ``(lower (9,), upper (9,))``.

        ``T_i1 ∈ ±tan(ψ_max / c_1) T_z``, ``T_i2 ∈ ±tan(ψ_max / c_2) T_z``,
        ``T_i3 ∈ [0, T_max]`` i.e. ``[-T_z, T_max - T_z]`` as a deviation.
        """
        p = self.params
        t_z = self.hover_thrust_n
        side1 = math.tan(p.flap_limit_rad / p.flap_ratio_c1) * t_z
        side2 = math.tan(p.flap_limit_rad / p.flap_ratio_c2) * t_z
        lower = np.tile(np.array([-side1, -side2, -t_z]), 3)
        upper = np.tile(np.array([side1, side2, p.max_fan_thrust_n - t_z]), 3)
        return lower, upper

    def input_constraints(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Constraints ``lower ≤ C (x_dev, u_dev) ≤ upper`` of limits (21)–(23).

        Returns
        -------
        C : numpy.ndarray
            (9, 21) selecting the nine inputs from ``(x (12), u (9))``.
        lower, upper : numpy.ndarray
            (9,) each, N, deviations about trim (see :meth:`input_limits`);
            ``lower ≤ 0 ≤ upper``.
        """
        C = np.zeros((9, self.n_states + self.n_inputs))
        C[:, self.n_states :] = np.eye(self.n_inputs)
        lower, upper = self.input_limits()
        return C, lower, upper

    # ------------------------------------------------------------------ actuators
    def thrust_to_actuators(self, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Absolute thrust vectors -> fan thrusts and flap angles (Section V-A's map).

        Flap 1 of fan ``i`` turns its jet in the body x–z plane and flap 2 in the body y–z
        plane; the thrust angles are the flap angles divided by c_1 and c_2:
        ``T_i1 = T_i3 tan(flap_i1 / c_1)``, ``T_i2 = T_i3 tan(flap_i2 / c_2)``, and the fan
        thrust is ``|T_i|``. A positive flap angle gives a positive ``T_i1`` (``T_i2``). The
        map is one-to-one for ``T_i3 > 0``; ``T_i3 ≤ 0`` (no physical meaning) gives
        ``c·atan2(T_i1, T_i3)``, which the actuator saturation clips.

        Parameters
        ----------
        u
            Absolute thrust vectors, N, shape (..., 9).

        Returns
        -------
        fan_thrust_n : numpy.ndarray
            Thrust magnitude of each fan, N, shape (..., 3).
        flap_rad : numpy.ndarray
            ``(flap_i1, flap_i2)`` of each fan, rad, shape (..., 3, 2).
        """
        p = self.params
        thrust = np.reshape(np.asarray(u, dtype=np.float64), (*np.shape(u)[:-1], 3, 3))
        fan_thrust_n = np.sqrt(np.sum(thrust * thrust, axis=-1))
        flap_rad = np.stack(
            (
                p.flap_ratio_c1 * np.arctan2(thrust[..., 0], thrust[..., 2]),
                p.flap_ratio_c2 * np.arctan2(thrust[..., 1], thrust[..., 2]),
            ),
            axis=-1,
        )
        return fan_thrust_n, flap_rad

    def actuators_to_thrust(self, fan_thrust_n: FloatArray, flap_rad: FloatArray) -> FloatArray:
        """Fan thrusts and flap angles -> absolute thrust vectors; inverse of
        :meth:`thrust_to_actuators`.

        Parameters
        ----------
        fan_thrust_n
            Thrust magnitude of each fan, N, shape (..., 3).
        flap_rad
            ``(flap_i1, flap_i2)`` of each fan, rad, shape (..., 3, 2), with
            ``|flap_i1 / c_1|, |flap_i2 / c_2| < π/2``.

        Returns
        -------
        numpy.ndarray
            Thrust vectors ``(T_11, T_12, T_13, ..., T_33)``, N, shape (..., 9).
        """
        p = self.params
        fan = np.asarray(fan_thrust_n, dtype=np.float64)
        flap = np.asarray(flap_rad, dtype=np.float64)
        tan1 = np.tan(flap[..., 0] / p.flap_ratio_c1)
        tan2 = np.tan(flap[..., 1] / p.flap_ratio_c2)
        t3 = fan / np.sqrt(1.0 + tan1 * tan1 + tan2 * tan2)
        thrust = np.stack((t3 * tan1, t3 * tan2, t3), axis=-1)
        return np.reshape(thrust, (*fan.shape[:-1], 9))
