"""The daemon's control core: one pure tick, the reference, the supervisor.

:meth:`ControlCore.tick` takes what the I/O shell observed — the time, the freshest state and
its age, whether the autopilot link is up — and returns what to do: the supervisor's transition,
the physical command to send (ACTIVE and HOLD) or whether FAILSAFE owns the output, and the tick
record filled in place. It has no I/O and no clock of its own, so the daemon, ``ihmpc replay``
and the unit tests drive the same code tick by tick.

Per tick:

1. with a fresh state, its deviation from the requested set-point (yaw-fixed frame) and the
   plausibility check (:class:`daemon.supervisor.Plausibility`);
2. the supervisor steps (link, state age, plausibility, controller health, and whether the last
   solve gave a new certified plan);
3. on every valid (fresh, plausible) state in every mode but WAIT_LINK, the controller solves
   (docs/algorithm.md §6–7) with the state in NED/unwrapped-yaw coordinates, the requested
   reference and the yaw-fixed rotation; in HOLD without a valid state the last plan's
   predicted input;
4. in ACTIVE and HOLD, the input → :class:`daemon.actuators.ActuatorMap` (final clamp) →
   :class:`daemon.actuators.ActuatorCommand`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from daemon.actuators import ActuatorCommand, ActuatorMap
from daemon.config import ReferenceConfig
from daemon.state import MAV_FRAME_LOCAL_NED, wrap_pi, yaw_fixed_frame
from daemon.supervisor import Mode, Plausibility, Supervisor, Transition
from daemon.ticklog import TickStatus

# Enum members as globals for the tick (daemon.supervisor: an attribute lookup is dear).
_WAIT_LINK, _ACTIVE, _HOLD, _FAILSAFE = Mode.WAIT_LINK, Mode.ACTIVE, Mode.HOLD, Mode.FAILSAFE
_NO_SOLVE, _HOLD_STATUS = TickStatus.NONE, TickStatus.HOLD
_F8 = np.dtype(np.float64)

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

__all__ = ["ControlCore", "Setpoint", "TickResult"]

POSITION_TARGET_POSITION_IGNORE = 0b111
"""SET_POSITION_TARGET_LOCAL_NED ``type_mask`` bits: x, y, z ignored."""
POSITION_TARGET_YAW_IGNORE = 1 << 10
"""SET_POSITION_TARGET_LOCAL_NED ``type_mask`` bit: yaw ignored."""

_TICK_STATUS: dict[object, TickStatus] = {}
"""``TickStatus.of`` by solution status, filled as they come (the tick's lookup)."""


def _tick_status(status: object) -> TickStatus:
    """``TickStatus.of(status)``, remembered (a dict lookup per tick, not a ``str()``)."""
    try:
        return _TICK_STATUS[status]
    except KeyError:
        code = TickStatus.of(status)
        if len(_TICK_STATUS) < 64:  # an enum's members; not every object a double makes
            _TICK_STATUS[status] = code
        return code
    except TypeError:  # an unhashable status (a test double's)
        return TickStatus.of(status)


@dataclass(frozen=True, slots=True)
class Setpoint:
    """The reference the controller tracks.

    Attributes
    ----------
    position_ned_m : tuple of 3 floats
        Set-point position, NED, m.
    yaw_rad : float
        Reference yaw, rad, in [−π, π].
    """

    position_ned_m: tuple[float, float, float]
    yaw_rad: float


class TickResult(NamedTuple):
    """What one tick decided.

    Immutable, a ``NamedTuple`` rather than a frozen dataclass: one is built every tick, and a
    frozen dataclass's ``__init__`` costs four times as much (issue 15).

    Attributes
    ----------
    mode : Mode
        The supervisor's mode after this tick's step.
    transition : Transition or None
        The transition it made, if any.
    command : ActuatorCommand or None
        The command to send now (ACTIVE and HOLD), None if nothing is to be sent by the core.
    failsafe : bool
        FAILSAFE: the output's own FAILSAFE behaviour decides what, if anything, goes out.
    """

    mode: Mode
    transition: Transition | None
    command: ActuatorCommand | None
    failsafe: bool


class ControlCore:
    """The reference, the supervisor and the controller, stepped by :meth:`tick`.

    Parameters
    ----------
    controller : object
        ``mpc.Controller`` (``step(x, reference, frame=)``, ``predicted_input``, ``reset``).
    actuators : ActuatorMap
        Thrust vectors → clamped physical command.
    supervisor : Supervisor
        The state machine.
    plausibility : Plausibility
        The box of plausible states.
    reference : ReferenceConfig
        The start set-point and the box of accepted set-points.
    """

    def __init__(
        self,
        *,
        controller: Any,
        actuators: ActuatorMap,
        supervisor: Supervisor,
        plausibility: Plausibility,
        reference: ReferenceConfig,
    ) -> None:
        self.ctrl = controller
        self.actuators = actuators
        self.supervisor = supervisor
        self.plausibility = plausibility
        self.inhibited: str | None = None
        """Why the daemon must not fly (``Supervisor.update``'s ``inhibited``); None: it may."""
        self.reference_config = reference
        self.setpoint = Setpoint(tuple(reference.position_ned_m), float(reference.yaw_rad))  # type: ignore[arg-type]
        self.reference_vector = np.zeros(12)
        """Requested reference: NED position, zero velocity/roll/pitch/rates, unwrapped yaw."""
        self.reference_vector[0:3] = self.setpoint.position_ned_m
        self.reference_vector[8] = self.setpoint.yaw_rad
        self._reference_yaw_rad = float(self.reference_vector[8])  # unwrapped, as a float
        # The last accepted request's arguments, its config and the set-point it made: a
        # client streams the same set-point (1 Hz from ihmpc fly, up to the link's rate from a
        # ground station), which is then one tuple comparison, not the checks again.
        self._last_request: tuple[tuple[Any, ...], ReferenceConfig, Setpoint] | None = None
        self._x = np.zeros(12)
        self._x_ref = np.zeros(12)
        self._x_error = np.zeros(12)
        self._frame = np.eye(12)
        self._u9 = np.full(9, math.nan)  # a multirotor's N < 9 inputs, then NaN (the record's u)
        self._n_inputs = int(actuators.n_inputs)  # what command() returns as u_applied
        self._last_step_s = -math.inf
        self._controller_ok = True
        self._plan_certified = False
        self.controller_errors = 0

    # ------------------------------------------------------------------ reference
    def request_setpoint(
        self,
        position_ned_m: tuple[float, float, float],
        yaw_rad: float | None,
        *,
        frame: int,
        type_mask: int,
    ) -> str | None:
        """A set-point from a peer (SET_POSITION_TARGET_LOCAL_NED's fields).

        Returns None when it is accepted (or equal to the current one), else why it is
        refused. With YAW_IGNORE in ``type_mask`` (or ``yaw_rad`` None) the current yaw is kept.
        """
        cfg = self.reference_config
        request = (position_ned_m, yaw_rad, frame, type_mask)
        last = self._last_request
        if last is not None and last[2] is self.setpoint and last[1] is cfg and last[0] == request:
            return None  # the same request, the same config, the set-point it made stands
        if not cfg.accept_setpoints:
            return "setpoints disabled"
        if frame != MAV_FRAME_LOCAL_NED:
            return f"frame {frame} not LOCAL_NED"
        if type_mask & POSITION_TARGET_POSITION_IGNORE:
            return "no position"
        if yaw_rad is None or type_mask & POSITION_TARGET_YAW_IGNORE:
            yaw = self.setpoint.yaw_rad
        else:
            yaw = float(yaw_rad)
        if not all(math.isfinite(v) for v in (*position_ned_m, yaw)):
            return "not finite"
        lo, hi = cfg.box_min_ned_m, cfg.box_max_ned_m
        if not all(lo[i] <= position_ned_m[i] <= hi[i] for i in range(3)):
            return "outside the box"
        self.set_setpoint(Setpoint(position_ned_m, math.remainder(yaw, 2 * math.pi)))
        self._last_request = (request, cfg, self.setpoint)
        return None

    def set_setpoint(self, setpoint: Setpoint) -> bool:
        """Make ``setpoint`` the requested reference (no checks); whether it changed."""
        if setpoint == self.setpoint:
            return False
        self.setpoint = setpoint
        yaw_prev = float(self.reference_vector[8])
        self.reference_vector = np.zeros(12)
        self.reference_vector[0:3] = setpoint.position_ned_m
        # Unwrapped: a set-point yaw from 3.1 to −3.1 rad is a small turn for the governor.
        self.reference_vector[8] = yaw_prev + wrap_pi(setpoint.yaw_rad - yaw_prev)
        self._reference_yaw_rad = float(self.reference_vector[8])
        return True

    # ------------------------------------------------------------------ the tick
    def tick(
        self,
        now_s: float,
        *,
        state: FloatArray | None,
        state_age_s: float | None,
        link_up: bool,
        row: Any,
    ) -> TickResult:
        """One tick.

        Parameters
        ----------
        now_s : float
            Tick time (monotonic), s.
        state : ndarray (12,) or None
            The freshest absolute state (:func:`daemon.state.state_vector` layout), None if none.
        state_age_s : float or None
            Its age, s.
        link_up : bool
            The autopilot's HEARTBEAT is recent.
        row : structured scalar of ``daemon.ticklog.TICK_DTYPE``, or ``daemon.ticklog.TickRow``
            Filled with everything but ``sent``, ``latency_s``, timing and output status (a
            ``TickRow`` is given this tick's arrays, not copies: pack it within the tick).
        """
        sup = self.supervisor
        # Supervisor.is_fresh, written out (the tick's).
        fresh = (
            state is not None
            and state_age_s is not None
            and (0.0 <= state_age_s <= sup.state_stale_s)
        )
        implausible = None
        x = self._x
        if fresh:
            assert state is not None
            yaw_fixed_frame(state, self._reference_yaw_rad, self._x_ref, self._frame)
            # The deviation from the requested set-point, yaw-fixed frame (logged, checked).
            np.subtract(self._x_ref, self.reference_vector, out=self._x_error)
            self._frame.dot(self._x_error, out=x)
            implausible = self.plausibility.check(x.tolist())
        transition = sup.update(
            now_s,
            link_up=link_up,
            state_age_s=state_age_s,
            controller_ok=self._controller_ok,
            plan_certified=self._plan_certified,
            implausible=implausible,
            inhibited=self.inhibited,
        )
        mode = sup.mode
        if transition is not None and transition.new is _FAILSAFE:
            self._last_step_s = -math.inf  # never resume an old prediction
            self.ctrl.reset()
        status = _NO_SOLVE
        cost = solve_s = math.nan
        iterations = 0
        certified = False
        u = None
        effective = None
        self._plan_certified = False
        if fresh and implausible is None and self.inhibited is None and mode is not _WAIT_LINK:
            try:
                u, sol = self.ctrl.step(self._x_ref, self.reference_vector, frame=self._frame)
            except Exception:
                self.controller_errors += 1
                self._controller_ok = False
                u = None
                if self.controller_errors <= 10 or self.controller_errors % 1000 == 0:
                    logger.exception("controller step raised (%d)", self.controller_errors)
            else:
                self._controller_ok = True
                self._last_step_s = now_s
                try:
                    status = _TICK_STATUS[sol.status]
                except (KeyError, TypeError):
                    status = _tick_status(sol.status)
                # Converted only when not already so (a builtin call costs more than a test).
                cost, solve_s = sol.cost, sol.solve_time_s
                iterations, certified = sol.iterations, sol.certified
                if cost.__class__ is not float:
                    cost = float(cost)
                if solve_s.__class__ is not float:
                    solve_s = float(solve_s)
                if iterations.__class__ is not int:
                    iterations = int(iterations)
                if certified.__class__ is not bool:
                    certified = bool(certified)
                self._plan_certified = certified
                effective = sol.effective_reference
        command = None
        if mode is _ACTIVE or mode is _HOLD:  # Supervisor.outputs_enabled
            if u is None and math.isfinite(self._last_step_s):
                try:
                    u = self.ctrl.predicted_input(now_s - self._last_step_s)
                    status = _HOLD_STATUS
                except Exception:
                    self.controller_errors += 1
                    logger.exception("predicted_input raised")
            if u is not None:
                if u.__class__ is not np.ndarray or u.dtype is not _F8:
                    u = np.asarray(u, dtype=np.float64)
                u_applied, command = self.actuators.command(u)
                n = self._n_inputs  # 9 wide: a multirotor's N ≤ 8 inputs first, then NaN
                if n == 9:
                    row["u"] = u_applied
                else:
                    self._u9[:n] = u_applied
                    self._u9[n:] = math.nan
                    row["u"] = self._u9
                row["actuators"] = self.actuators.controls_list(command)
        if command is None:
            row["u"] = math.nan
            row["actuators"] = math.nan
        row["t_s"] = now_s
        row["mode"] = mode  # IntEnums: the record's integers
        row["status"] = status
        row["certified"] = certified
        row["iterations"] = iterations
        row["solve_time_s"] = solve_s
        row["state_age_s"] = math.nan if state_age_s is None else state_age_s
        row["cost"] = cost
        if state is not None:
            row["state"] = state
            row["x"] = x  # the last fresh state's deviation
        else:
            row["state"] = math.nan
            row["x"] = math.nan
        row["reference"] = self.reference_vector
        row["effective_reference"] = math.nan if effective is None else effective
        return TickResult(mode, transition, command, mode is _FAILSAFE)
