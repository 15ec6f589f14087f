"""The supervisor: a pure state machine over link, state validity, plans and controller health.

::

    WAIT_LINK ──link up──▶ WAIT_STATE ──valid state──▶ ACTIVE ◀──────────────────┐
        ▲                     │                         │ invalid state,         │ valid state,
        └──── link down ──────┘                         │ controller failure or  │ controller ok
        ▲                                               │ no certified plan for  │ and a certified
        │                                               │ > plan_timeout_s       │ plan
        │                                               ▼                        │
        └──── link down ──── FAILSAFE ◀── hold_max_s ── HOLD ────────────────────┘
                               │                                                 ▲
                               └──── valid state, controller ok, certified plan ─┘

A state is *valid* when it is fresh (no older than ``state_stale_s``) and plausible (inside
the :class:`Plausibility` box). A stale and an implausible state are handled alike.

* ACTIVE: the controller runs on each tick and its output is sent. Each tick reports whether
  the controller produced a new certified plan; ticks without one for longer than
  ``plan_timeout_s`` (the controller applying the shifted previous prediction) are a HOLD.
* HOLD: the state is invalid, the controller failed or has no certified plan; the last good
  solution's predicted input ũ(t) keeps being applied, for at most ``hold_max_s``.
* FAILSAFE: nothing is sent, so the autopilot's own offboard-loss failsafe (COM_OF_LOSS_T)
  takes over. An old setpoint is never re-sent.

HOLD and FAILSAFE are left for ACTIVE only with a valid state *and* a certified plan, so the
caller must step the controller (without sending) on valid states in those modes; WAIT_STATE →
ACTIVE needs no plan (the controller has not run yet), and the plan timer starts then.

The machine has no clock and no I/O: :meth:`Supervisor.update` takes the time and the
observations and returns the transition it made, if any (one per call). Two small pure
helpers go with it: :class:`Plausibility` checks a deviation against the box, and
:class:`EventLimiter` rate-limits the STATUSTEXT and log line of each transition, so that a
flood of bad input does not flood the uplink or the log.

Length: the machine, its plausibility box and the event limiter are the supervisor's three
parts, kept together because the tests drive them together tick by tick.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    from daemon.config import SupervisorConfig

    Deviation = npt.NDArray[np.float64] | Sequence[float]

logger = logging.getLogger(__name__)


class Mode(enum.IntEnum):
    """Supervisor states (the integer is the code in the tick log)."""

    WAIT_LINK = 0
    WAIT_STATE = 1
    ACTIVE = 2
    HOLD = 3
    FAILSAFE = 4


# The members as module globals for the per-tick code: an enum member's attribute lookup
# costs about a thousand instructions on CPython 3.11, a global's under two hundred.
_WAIT_LINK, _WAIT_STATE, _ACTIVE, _HOLD, _FAILSAFE = (
    Mode.WAIT_LINK, Mode.WAIT_STATE, Mode.ACTIVE, Mode.HOLD, Mode.FAILSAFE
)  # fmt: skip


@dataclass(frozen=True, slots=True)
class Transition:
    """One supervisor transition.

    Attributes
    ----------
    t_s : float
        Monotonic time of the transition, s.
    old, new : Mode
        States before and after.
    reason : str
        Why, in a few words (also sent as STATUSTEXT).
    """

    t_s: float
    old: Mode
    new: Mode
    reason: str


# Names of the 12 deviation components, for the reasons (layout: daemon.state.deviation_yaw_fixed).
_DEVIATION_NAMES = (
    "position error x",
    "position error y",
    "position error z",
    "velocity x",
    "velocity y",
    "velocity z",
    "roll",
    "pitch",
    "yaw error",
    "roll rate",
    "pitch rate",
    "yaw rate",
)


class Plausibility:
    r"""The plausibility box of the controller's deviation.

    The deviation is the 12-state vector of :func:`daemon.state.deviation_yaw_fixed`, in the
    yaw-fixed frame: position error from the *requested* set-point (m, 3), velocity (m/s, 3),
    roll, pitch, yaw error (rad, 3), body rates (rad/s, 3). It is plausible when every
    component is finite and

    .. math::

        ‖e_p‖ ≤ e_{max}, \quad ‖v‖ ≤ v_{max}, \quad
        \max(|φ|, |θ|) ≤ θ_{max}, \quad ‖ω‖ ≤ ω_{max}.

    The norms do not depend on the yaw, so the yaw-fixed frame gives the same answer as NED.
    The yaw error is wrapped to (−π, π] and only has to be finite.

    Parameters
    ----------
    max_position_error_m : float
        Largest norm of the position error, m.
    max_speed_m_s : float
        Largest speed (norm of the velocity), m/s.
    max_tilt_rad : float
        Largest ``max(|roll|, |pitch|)``, rad.
    max_rate_rad_s : float
        Largest norm of the body rates, rad/s.
    """

    __slots__ = (
        "_inside_position", "_inside_rate", "_inside_speed", "max_position_error_m",
        "max_rate_rad_s", "max_speed_m_s", "max_tilt_rad",
    )  # fmt: skip

    def __init__(
        self,
        *,
        max_position_error_m: float,
        max_speed_m_s: float,
        max_tilt_rad: float,
        max_rate_rad_s: float,
    ) -> None:
        limits = (max_position_error_m, max_speed_m_s, max_tilt_rad, max_rate_rad_s)
        if not all(math.isfinite(v) and v > 0 for v in limits):
            raise ValueError(f"plausibility limits must be finite and > 0, got {limits}")
        self.max_position_error_m = float(max_position_error_m)
        self.max_speed_m_s = float(max_speed_m_s)
        self.max_tilt_rad = float(max_tilt_rad)
        self.max_rate_rad_s = float(max_rate_rad_s)
        self._inside_position = 0.99 * self.max_position_error_m**2
        self._inside_speed = 0.99 * self.max_speed_m_s**2
        self._inside_rate = 0.99 * self.max_rate_rad_s**2

    @classmethod
    def from_config(cls, cfg: SupervisorConfig) -> Plausibility:
        """The box of a ``[supervisor]`` table."""
        return cls(
            max_position_error_m=cfg.max_position_error_m,
            max_speed_m_s=cfg.max_speed_m_s,
            max_tilt_rad=cfg.max_tilt_rad,
            max_rate_rad_s=cfg.max_rate_rad_s,
        )

    def check(self, deviation: Deviation) -> str | None:
        """Check one deviation; no allocation unless it is implausible.

        Parameters
        ----------
        deviation : sequence of 12 floats (an ndarray (12,) in the daemon)
            The controller's deviation, layout above.

        Returns
        -------
        str or None
            None when plausible; else the first violated limit with its value, e.g.
            ``"speed 12.3 m/s > 5"`` or ``"roll rate nan"``.
        """
        x = deviation
        x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11 = x
        # The common case first, decided without hypot: well inside every limit (the sums of
        # squares 1 % below the squared limits, far beyond their rounding; NaN fails the
        # test). Anywhere else, the exact tests below give the verdict.
        if (
            x0 * x0 + x1 * x1 + x2 * x2 <= self._inside_position
            and x3 * x3 + x4 * x4 + x5 * x5 <= self._inside_speed
            and x9 * x9 + x10 * x10 + x11 * x11 <= self._inside_rate
            and -self.max_tilt_rad < x6 < self.max_tilt_rad
            and -self.max_tilt_rad < x7 < self.max_tilt_rad
            and -math.inf < x8 < math.inf
        ):
            return None
        # `not a <= b` is also true for NaN; hypot is inf or NaN if a component is.
        e = math.hypot(x[0], x[1], x[2])
        v = math.hypot(x[3], x[4], x[5])
        w = math.hypot(x[9], x[10], x[11])
        roll, pitch, yaw = abs(x[6]), abs(x[7]), abs(x[8])
        if not (e <= self.max_position_error_m and v <= self.max_speed_m_s):
            if not math.isfinite(e + v):
                return _non_finite(x)
            if e > self.max_position_error_m:
                return f"position error {e:.3g} m > {self.max_position_error_m:g}"
            return f"speed {v:.3g} m/s > {self.max_speed_m_s:g}"
        if not (roll <= self.max_tilt_rad and pitch <= self.max_tilt_rad):
            if not math.isfinite(roll + pitch):
                return _non_finite(x)
            if roll > self.max_tilt_rad:
                return f"|roll| {roll:.3g} rad > {self.max_tilt_rad:g}"
            return f"|pitch| {pitch:.3g} rad > {self.max_tilt_rad:g}"
        if not w <= self.max_rate_rad_s:
            if not math.isfinite(w):
                return _non_finite(x)
            return f"body rates {w:.3g} rad/s > {self.max_rate_rad_s:g}"
        if not math.isfinite(yaw):
            return _non_finite(x)
        return None


class EventLimiter:
    """A token bucket for events: ``burst`` at once, then one per ``min_interval_s``; the
    others are counted, not shown.

    A normal sequence of transitions (WAIT_STATE, ACTIVE, HOLD, FAILSAFE, ACTIVE within a
    second) fits in the burst and is shown whole; a flood is cut to one event per interval.
    The caller asks :meth:`allow` for each event (a transition's STATUSTEXT and log line) and
    appends :meth:`suffix` to the message it then sends, so the number of events it did not
    see is reported. When a flood stops, the last events may all have been suppressed: on
    each tick without an event the caller asks :meth:`due` and, if true, sends one summary
    of the *current* state (mode and :attr:`Supervisor.reason`) after calling :meth:`allow`,
    so that the uplink never ends a flood showing a state the machine has left.

    Parameters
    ----------
    min_interval_s : float
        Time to earn one event back, s (0 lets everything through).
    burst : int
        Events allowed at once (the bucket's size, ≥ 1).

    Attributes
    ----------
    suppressed : int
        Events refused between the previous allowed event and the one :meth:`allow` last let
        through (what that one's message reports).
    pending : int
        Events refused since the last allowed one (what the next one will report).
    total_suppressed : int
        Events refused since construction.
    """

    __slots__ = (
        "_last_s",
        "_tokens",
        "burst",
        "min_interval_s",
        "pending",
        "suppressed",
        "total_suppressed",
    )

    def __init__(self, min_interval_s: float = 1.0, *, burst: int = 1) -> None:
        if not (math.isfinite(min_interval_s) and min_interval_s >= 0):
            raise ValueError(f"min_interval_s must be finite and >= 0, got {min_interval_s!r}")
        if isinstance(burst, bool) or not isinstance(burst, int) or burst < 1:
            raise ValueError(f"burst must be an integer >= 1, got {burst!r}")
        self.min_interval_s = float(min_interval_s)
        self.burst = burst
        self._tokens = float(burst)
        self._last_s = -math.inf
        self.suppressed = 0
        self.pending = 0
        self.total_suppressed = 0

    def _refill(self, now_s: float) -> None:
        if self.min_interval_s == 0 or self._last_s == -math.inf:
            self._tokens = float(self.burst)
        elif now_s > self._last_s:
            earned = (now_s - self._last_s) / self.min_interval_s
            self._tokens = min(float(self.burst), self._tokens + earned)
        self._last_s = max(self._last_s, now_s)

    def allow(self, now_s: float) -> bool:
        """Whether an event at ``now_s`` (monotonic, s) may be shown; counts it if not."""
        self._refill(now_s)
        if self._tokens >= 1.0 - 1e-9:
            self._tokens = max(0.0, self._tokens - 1.0)
            self.suppressed = self.pending
            self.pending = 0
            return True
        self.pending += 1
        self.total_suppressed += 1
        return False

    def due(self, now_s: float) -> bool:
        """Whether refused events wait and the next event at ``now_s`` would be allowed."""
        if not self.pending:
            return False
        self._refill(now_s)
        return self._tokens >= 1.0 - 1e-9

    def suffix(self) -> str:
        """``" (+N suppressed)"`` for the event just allowed, or ``""`` if none was refused."""
        return f" (+{self.suppressed} suppressed)" if self.suppressed else ""


class Supervisor:
    """WAIT_LINK → WAIT_STATE → ACTIVE → HOLD → FAILSAFE → ACTIVE.

    Parameters
    ----------
    state_stale_s : float
        A state older than this is stale, s.
    hold_max_s : float
        Longest time in HOLD before FAILSAFE, s.
    plan_timeout_s : float
        In ACTIVE, longest time without a new certified plan before HOLD, s (> 0).

    Attributes
    ----------
    mode : Mode
        The current state.
    reason : str
        The reason of the last transition (why the machine is in ``mode``).
    transitions : int
        Transitions so far.
    """

    def __init__(
        self,
        *,
        state_stale_s: float,
        hold_max_s: float,
        plan_timeout_s: float = 0.035,
    ) -> None:
        if state_stale_s <= 0 or hold_max_s < 0:
            raise ValueError("state_stale_s must be > 0 and hold_max_s >= 0")
        if not plan_timeout_s > 0:
            raise ValueError(f"plan_timeout_s must be > 0, got {plan_timeout_s!r}")
        self.state_stale_s = state_stale_s
        self.hold_max_s = hold_max_s
        self.plan_timeout_s = plan_timeout_s
        self.mode = Mode.WAIT_LINK
        self.reason = "start"
        self.hold_since_s = float("nan")
        self.plan_s = float("nan")
        self.transitions = 0

    @classmethod
    def from_config(cls, cfg: SupervisorConfig) -> Supervisor:
        """The machine of a ``[supervisor]`` table."""
        return cls(
            state_stale_s=cfg.state_stale_s,
            hold_max_s=cfg.hold_max_s,
            plan_timeout_s=cfg.plan_timeout_s,
        )

    @property
    def outputs_enabled(self) -> bool:
        """Whether setpoints are sent in the current mode (ACTIVE and HOLD)."""
        return self.mode is _ACTIVE or self.mode is _HOLD

    def is_fresh(self, state_age_s: float | None) -> bool:
        """Whether a state of this age (s; None: no state yet) is fresh."""
        return state_age_s is not None and 0.0 <= state_age_s <= self.state_stale_s

    def update(
        self,
        now_s: float,
        *,
        link_up: bool,
        state_age_s: float | None,
        controller_ok: bool = True,
        plan_certified: bool = True,
        implausible: str | None = None,
        inhibited: str | None = None,
    ) -> Transition | None:
        """Advance the machine by one observation.

        Parameters
        ----------
        now_s : float
            Monotonic time, s.
        link_up : bool
            The autopilot's HEARTBEAT was seen recently.
        state_age_s : float or None
            Age of the freshest complete state, s; None when there is none.
        controller_ok : bool
            The controller's last step succeeded (did not raise).
        plan_certified : bool
            The controller's step since the previous update produced a new certified plan
            (False when it did not run, fell back or was not certified). The plan's time is
            taken as ``now_s``. The default (True) turns the plan timeout off.
        implausible : str or None
            None when the state is plausible, else why not (:meth:`Plausibility.check`).
        inhibited : str or None
            Why the daemon must not fly at all (the autopilot's rotor geometry disagrees with
            the configuration, or has not been read yet), else None: no state is valid then,
            WAIT_STATE and FAILSAFE are not left, and ACTIVE and HOLD end in FAILSAFE at once
            (holding a prediction of a wrong model is no better than flying it).

        Returns
        -------
        Transition or None
        """
        fresh = self.is_fresh(state_age_s)
        valid = fresh and implausible is None and inhibited is None
        if plan_certified:
            self.plan_s = now_s
        mode = self.mode
        new: Mode | None = None
        reason = ""
        if inhibited is not None and mode in (_ACTIVE, _HOLD):
            new, reason = _FAILSAFE, f"refusing to fly: {inhibited}"
        elif inhibited is not None and mode in (_WAIT_STATE, _FAILSAFE) and link_up:
            self.reason = f"refusing to fly: {inhibited}"  # announced by the loop's status
        elif mode is _WAIT_LINK:
            if link_up:
                new, reason = _WAIT_STATE, "autopilot heartbeat"
        elif mode is _WAIT_STATE:
            if not link_up:
                new, reason = _WAIT_LINK, "link lost"
            elif valid:
                new, reason = _ACTIVE, "fresh state"
        elif mode is _ACTIVE:
            if not fresh:
                new, reason = _HOLD, _stale_reason(state_age_s)
            elif implausible is not None:
                new, reason = _HOLD, f"implausible state: {implausible}"
            elif not controller_ok:
                new, reason = _HOLD, "controller failed"
            elif now_s - self.plan_s > self.plan_timeout_s:
                age_ms = (now_s - self.plan_s) * 1e3
                new, reason = _HOLD, f"no certified plan for {age_ms:.0f} ms"
        elif mode is _HOLD:
            if valid and controller_ok and plan_certified:
                new, reason = _ACTIVE, "state and plan ok"
            elif now_s - self.hold_since_s > self.hold_max_s:
                new, reason = _FAILSAFE, f"held {self.hold_max_s:.2f} s"
        elif mode is _FAILSAFE:
            if not link_up:
                new, reason = _WAIT_LINK, "link lost"
            elif valid and controller_ok and plan_certified:
                new, reason = _ACTIVE, "state and plan ok"
        if new is None:
            return None
        self.mode = new
        self.reason = reason
        self.transitions += 1
        self.hold_since_s = now_s if new is _HOLD else float("nan")
        if new is _ACTIVE:
            self.plan_s = now_s  # the plan timer starts on entry
        return Transition(now_s, mode, new, reason)


def _non_finite(x: Deviation) -> str:
    for i, name in enumerate(_DEVIATION_NAMES):
        if not math.isfinite(x[i]):
            return f"{name} {float(x[i])}"
    return "non-finite deviation"  # not reached: the caller saw a non-finite component


def _stale_reason(age_s: float | None) -> str:
    return "no state" if age_s is None else f"state {age_s * 1e3:.0f} ms old"
