"""Supervisor transitions, plan timeout, plausibility and the event limiter, tick by tick."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.config import SupervisorConfig
from daemon.supervisor import EventLimiter, Mode, Plausibility, Supervisor

PERIOD_S = 0.01


def test_full_cycle() -> None:
    s = Supervisor(state_stale_s=0.03, hold_max_s=0.3)
    assert s.mode is Mode.WAIT_LINK and not s.outputs_enabled
    assert s.update(0.0, link_up=False, state_age_s=None) is None
    t = s.update(0.01, link_up=True, state_age_s=None)
    assert t is not None and (t.old, t.new) == (Mode.WAIT_LINK, Mode.WAIT_STATE)
    assert s.update(0.02, link_up=True, state_age_s=0.5) is None  # old state: not fresh
    t = s.update(0.03, link_up=True, state_age_s=0.001)
    assert t is not None and t.new is Mode.ACTIVE and s.outputs_enabled
    assert s.update(0.04, link_up=True, state_age_s=0.03) is None  # at the limit: fresh
    t = s.update(0.05, link_up=True, state_age_s=0.031)
    assert t is not None and t.new is Mode.HOLD and "31 ms" in t.reason and s.outputs_enabled
    assert s.update(0.35, link_up=True, state_age_s=0.33) is None  # 0.30 s held: still HOLD
    t = s.update(0.36, link_up=True, state_age_s=0.34)
    assert t is not None and t.new is Mode.FAILSAFE and not s.outputs_enabled
    t = s.update(0.5, link_up=True, state_age_s=0.002)
    assert t is not None and (t.old, t.new) == (Mode.FAILSAFE, Mode.ACTIVE)


def test_hold_recovers_and_controller_failure() -> None:
    s = Supervisor(state_stale_s=0.03, hold_max_s=0.3)
    s.update(0, link_up=True, state_age_s=None)
    s.update(0, link_up=True, state_age_s=0.0)
    t = s.update(0.1, link_up=True, state_age_s=0.0, controller_ok=False)
    assert t is not None and t.new is Mode.HOLD and t.reason == "controller failed"
    assert s.update(0.11, link_up=True, state_age_s=0.0, controller_ok=False) is None
    t = s.update(0.12, link_up=True, state_age_s=0.0)
    assert t is not None and t.new is Mode.ACTIVE


def test_link_loss() -> None:
    s = Supervisor(state_stale_s=0.03, hold_max_s=0.0)
    s.update(0, link_up=True, state_age_s=None)
    t = s.update(1, link_up=False, state_age_s=None)
    assert t is not None and t.new is Mode.WAIT_LINK
    s.update(2, link_up=True, state_age_s=None)
    s.update(2, link_up=True, state_age_s=0.0)
    assert s.update(3, link_up=False, state_age_s=1.0).new is Mode.HOLD  # type: ignore[union-attr]
    assert s.update(3.01, link_up=False, state_age_s=1.0).new is Mode.FAILSAFE  # type: ignore[union-attr]
    assert s.update(3.02, link_up=False, state_age_s=1.0).new is Mode.WAIT_LINK  # type: ignore[union-attr]
    assert s.transitions == 7


# ------------------------------------------------------------------ tick-by-tick harness
class Ticks:
    """Drives a supervisor at 100 Hz with an injected time; records each tick's mode."""

    def __init__(self, s: Supervisor, t0_s: float = 1000.0) -> None:
        self.s = s
        self.k = 0
        self.t0_s = t0_s
        self.modes: list[Mode] = []
        self.reasons: list[str] = []

    @property
    def now_s(self) -> float:
        return self.t0_s + self.k * PERIOD_S

    def tick(
        self,
        *,
        certified: bool = True,
        implausible: str | None = None,
        age_s: float | None = 0.002,
        ok: bool = True,
    ) -> Mode:
        tr = self.s.update(
            self.now_s,
            link_up=True,
            state_age_s=age_s,
            controller_ok=ok,
            plan_certified=certified,
            implausible=implausible,
        )
        self.reasons.append("" if tr is None else tr.reason)
        self.modes.append(self.s.mode)
        self.k += 1
        return self.s.mode


def active(plan_timeout_s: float = 0.035, hold_max_s: float = 0.3) -> Ticks:
    """A supervisor brought to ACTIVE (link, then a fresh state; no plan yet)."""
    d = Ticks(Supervisor(state_stale_s=0.035, hold_max_s=hold_max_s, plan_timeout_s=plan_timeout_s))
    d.tick(age_s=None, certified=False)
    assert d.tick(certified=False) is Mode.ACTIVE
    return d


# ---------------------------------------------------------------------- plan timeout
def test_plan_timeout_hold_then_failsafe() -> None:
    d = active()
    for _ in range(5):
        assert d.tick() is Mode.ACTIVE
    # From here no tick has a new certified plan: 3 ticks are tolerated, the 4th is a HOLD.
    assert [d.tick(certified=False) for _ in range(3)] == [Mode.ACTIVE] * 3
    assert d.tick(certified=False) is Mode.HOLD
    assert d.reasons[-1] == "no certified plan for 40 ms"
    hold_k = d.k - 1
    # HOLD lasts hold_max_s = 0.3 s = 30 ticks, then FAILSAFE on the 31st.
    while d.tick(certified=False) is Mode.HOLD:
        pass
    assert d.modes[-1] is Mode.FAILSAFE and d.reasons[-1] == "held 0.30 s"
    assert d.k - 1 - hold_k == 31
    assert not d.s.outputs_enabled


def test_plan_timer_starts_on_entering_active() -> None:
    # WAIT_STATE → ACTIVE needs no plan (the controller has not run), but the timer starts then.
    d = active()
    modes = [d.tick(certified=False) for _ in range(4)]
    assert modes == [Mode.ACTIVE] * 3 + [Mode.HOLD]


def test_one_certified_tick_restarts_the_plan_timer() -> None:
    d = active()
    for _ in range(20):  # two plan-less ticks out of three: never a HOLD
        assert d.tick(certified=False) is Mode.ACTIVE
        assert d.tick(certified=False) is Mode.ACTIVE
        assert d.tick(certified=True) is Mode.ACTIVE


def test_plan_timeout_with_jittered_ticks() -> None:
    # Ticks up to ±2.4 ms off the 10 ms grid: still 3 plan-less ticks tolerated (0.035 s: a
    # timeout of exactly 3 periods would give 2 or 3 depending on rounding and jitter).
    rng = np.random.default_rng(1)
    for _ in range(50):
        s = Supervisor(state_stale_s=0.035, hold_max_s=0.3, plan_timeout_s=0.035)
        times = 5000.0 + PERIOD_S * np.arange(12) + rng.uniform(-0.0024, 0.0024, 12)
        s.update(times[0], link_up=True, state_age_s=None)
        s.update(times[1], link_up=True, state_age_s=0.0)
        s.update(times[2], link_up=True, state_age_s=0.0, plan_certified=True)
        modes = [
            (s.update(t, link_up=True, state_age_s=0.0, plan_certified=False), s.mode)[1]
            for t in times[3:7]
        ]
        assert modes == [Mode.ACTIVE] * 3 + [Mode.HOLD]


def test_plan_recovery_needs_a_certified_plan() -> None:
    d = active()
    d.tick()
    for _ in range(4):
        d.tick(certified=False)
    assert d.s.mode is Mode.HOLD
    assert d.tick(certified=False) is Mode.HOLD  # fresh, plausible, but no plan
    assert d.tick(certified=True, ok=False) is Mode.HOLD  # plan, but the controller raised
    assert d.tick(certified=True) is Mode.ACTIVE
    assert d.reasons[-1] == "state and plan ok"


def test_failsafe_recovery_needs_a_certified_plan_and_the_timer_restarts() -> None:
    d = active(hold_max_s=0.0)
    for _ in range(4):
        d.tick(certified=False)
    assert d.tick(certified=False) is Mode.FAILSAFE
    for _ in range(20):  # a fresh state alone does not leave FAILSAFE
        assert d.tick(certified=False) is Mode.FAILSAFE
    assert d.tick(certified=True, implausible="speed 9 m/s > 5") is Mode.FAILSAFE
    assert d.tick(certified=True) is Mode.ACTIVE
    assert [d.tick(certified=False) for _ in range(4)] == [Mode.ACTIVE] * 3 + [Mode.HOLD]


def test_controller_failure_is_an_immediate_hold() -> None:
    d = active()
    d.tick()
    assert d.tick(ok=False) is Mode.HOLD and d.reasons[-1] == "controller failed"


def test_default_plan_certified_keeps_the_old_behaviour() -> None:
    s = Supervisor(state_stale_s=0.035, hold_max_s=0.3)
    s.update(0.0, link_up=True, state_age_s=None)
    s.update(0.01, link_up=True, state_age_s=0.0)
    for k in range(2, 500):
        assert s.update(k * PERIOD_S, link_up=True, state_age_s=0.0) is None
    assert s.mode is Mode.ACTIVE


def test_bad_plan_timeout_refused() -> None:
    with pytest.raises(ValueError, match="plan_timeout_s"):
        Supervisor(state_stale_s=0.035, hold_max_s=0.3, plan_timeout_s=0.0)


def test_from_config() -> None:
    cfg = SupervisorConfig(plan_timeout_s=0.05, max_speed_m_s=2.0)
    s = Supervisor.from_config(cfg)
    assert (s.state_stale_s, s.hold_max_s, s.plan_timeout_s) == (0.035, 0.3, 0.05)
    p = Plausibility.from_config(cfg)
    assert (p.max_position_error_m, p.max_speed_m_s, p.max_tilt_rad, p.max_rate_rad_s) == (
        20.0,
        2.0,
        0.6,
        4.0,
    )


# ---------------------------------------------------------------------- plausibility
BOX = Plausibility(
    max_position_error_m=20.0, max_speed_m_s=5.0, max_tilt_rad=0.6, max_rate_rad_s=4.0
)


def deviation(**parts: tuple[float, ...]) -> np.ndarray:
    x = np.zeros(12)
    slices = {"p": slice(0, 3), "v": slice(3, 6), "att": slice(6, 9), "w": slice(9, 12)}
    for name, values in parts.items():
        x[slices[name]] = values
    return x


@pytest.mark.parametrize(
    ("x", "reason"),
    [
        (deviation(p=(12.0, 12.0, 12.0)), "position error 20.8 m > 20"),
        (deviation(p=(100.0, 0.0, 0.0)), "position error 100 m > 20"),
        (deviation(v=(0.0, 12.3, 0.0)), "speed 12.3 m/s > 5"),
        (deviation(v=(1e30, 0.0, 0.0)), "speed 1e+30 m/s > 5"),
        (deviation(att=(-3.08, 0.0, 0.0)), "|roll| 3.08 rad > 0.6"),  # upside down
        (deviation(att=(0.0, 0.7, 0.0)), "|pitch| 0.7 rad > 0.6"),
        (deviation(w=(3.0, 3.0, 0.0)), "body rates 4.24 rad/s > 4"),
        (deviation(v=(0.0, math.nan, 0.0)), "velocity y nan"),
        (deviation(p=(math.inf, math.nan, 0.0)), "position error x inf"),
        (deviation(att=(0.0, 0.0, math.nan)), "yaw error nan"),
        (deviation(att=(math.nan, 0.0, 0.0)), "roll nan"),
        (deviation(w=(0.0, 0.0, -math.inf)), "yaw rate -inf"),
    ],
)
def test_plausibility_reasons(x: np.ndarray, reason: str) -> None:
    assert BOX.check(x) == reason
    assert BOX.check(x.tolist()) == reason  # any sequence of 12 floats


@pytest.mark.parametrize(
    "x",
    [
        np.zeros(12),
        deviation(p=(10.0, 10.0, 5.0)),  # corner to corner of the ±5 m box: 15 m
        deviation(p=(20.0, 0.0, 0.0), v=(0.0, 0.0, -5.0), w=(0.0, 4.0, 0.0)),  # at the limits
        deviation(att=(0.6, -0.6, math.pi)),  # any finite yaw error
    ],
)
def test_plausible(x: np.ndarray) -> None:
    assert BOX.check(x) is None


@pytest.mark.parametrize(
    "x",
    [
        deviation(p=(100.0, 0.0, 0.0)),
        deviation(v=(1e30, 0.0, 0.0)),
        deviation(att=(math.pi, 0.0, 0.0)),
        deviation(w=(0.0, 0.0, 5.0)),
        deviation(v=(math.nan, 0.0, 0.0)),
    ],
    ids=["position", "speed", "tilt", "rates", "nan"],
)
def test_implausible_state_holds_and_never_activates(x: np.ndarray) -> None:
    reason = BOX.check(x)
    assert reason is not None
    # WAIT_STATE: an implausible state does not activate.
    d = Ticks(Supervisor(state_stale_s=0.035, hold_max_s=0.3))
    d.tick(age_s=None)
    for _ in range(10):
        assert d.tick(implausible=reason) is Mode.WAIT_STATE
    # ACTIVE → HOLD at once, then FAILSAFE after hold_max_s; never ACTIVE while implausible,
    # even with a certified plan and a fresh state.
    assert d.tick() is Mode.ACTIVE
    assert d.tick(implausible=reason) is Mode.HOLD
    assert d.reasons[-1] == f"implausible state: {reason}"
    for _ in range(100):
        assert d.tick(implausible=reason, certified=True) in (Mode.HOLD, Mode.FAILSAFE)
    assert d.modes[-1] is Mode.FAILSAFE
    # Plausible again, with a certified plan: ACTIVE.
    assert d.tick() is Mode.ACTIVE


def test_stale_reason_wins_over_implausible() -> None:
    d = active()
    assert d.tick(age_s=0.05, implausible="speed 9 m/s > 5") is Mode.HOLD
    assert d.reasons[-1] == "state 50 ms old"


def test_flapping_state_never_reaches_failsafe_silently() -> None:
    # Plausible/implausible every tick: the controller is stepped only on plausible ticks, so
    # the next tick's plan report follows the previous tick's plausibility.
    d = active()
    d.tick()
    implausible_prev = False
    for k in range(200):
        implausible = k % 2 == 0
        d.tick(
            implausible="speed 9 m/s > 5" if implausible else None, certified=not implausible_prev
        )
        implausible_prev = implausible
    assert Mode.ACTIVE not in d.modes[3:]  # never back to ACTIVE, so FAILSAFE after 0.3 s
    assert d.modes[-1] is Mode.FAILSAFE
    assert d.s.transitions == 4  # WAIT_STATE, ACTIVE, HOLD, FAILSAFE: no flood


def test_plausibility_limits_validated() -> None:
    with pytest.raises(ValueError, match="finite and > 0"):
        Plausibility(max_position_error_m=0.0, max_speed_m_s=5, max_tilt_rad=0.6, max_rate_rad_s=4)
    with pytest.raises(ValueError, match="finite and > 0"):
        Plausibility(
            max_position_error_m=20, max_speed_m_s=math.nan, max_tilt_rad=0.6, max_rate_rad_s=4
        )


# ---------------------------------------------------------------------- event limiter
def test_limiter_one_event_per_interval() -> None:
    lim = EventLimiter(min_interval_s=1.0)
    t0 = 2000.0
    allowed = [k for k in range(300) if lim.allow(t0 + k * PERIOD_S)]  # 3 s of events at 100 Hz
    assert allowed == [0, 100, 200]
    assert lim.suppressed == 99  # reported with event 200
    assert lim.suffix() == " (+99 suppressed)"
    assert lim.pending == 99 and lim.total_suppressed == 3 * 99


def test_limiter_first_event_and_quiet_periods() -> None:
    lim = EventLimiter(min_interval_s=1.0)
    assert lim.allow(0.0) and lim.suppressed == 0 and lim.suffix() == ""
    assert not lim.allow(0.5)
    assert not lim.due(0.9) and lim.due(1.0)  # the summary of the pending event is due
    assert lim.allow(5.0) and lim.suppressed == 1 and lim.suffix() == " (+1 suppressed)"
    assert not lim.due(10.0)  # nothing pending
    assert lim.allow(10.0) and lim.suppressed == 0


def test_limiter_with_the_supervisor_flood() -> None:
    # Flapping every 2 ticks: ACTIVE/HOLD transitions at ~30 Hz, at most one shown per second,
    # and the state after the flood is reported within a second of its end.
    d = active()
    lim = EventLimiter(min_interval_s=1.0)
    shown: list[str] = []
    pattern = [None, None, "speed 9 m/s > 5"]
    implausible_prev = False
    for k in range(700):
        bad = pattern[k % 3] if k < 400 else "speed 9 m/s > 5"  # ends implausible
        tr = d.s.update(
            d.now_s,
            link_up=True,
            state_age_s=0.002,
            plan_certified=not implausible_prev,
            implausible=bad,
        )
        implausible_prev = bad is not None
        if tr is not None:
            if lim.allow(tr.t_s):
                shown.append(f"{tr.new.name}: {tr.reason}{lim.suffix()}")
        elif lim.due(d.now_s):
            assert lim.allow(d.now_s)
            shown.append(f"{d.s.mode.name}: {d.s.reason}{lim.suffix()}")
        d.k += 1
    assert d.s.transitions > 100
    assert len(shown) <= 8  # 7 s of ticks
    assert shown[-1].startswith("FAILSAFE: held 0.30 s")
    assert "suppressed)" in shown[1]


def test_limiter_burst_shows_a_normal_sequence_whole_and_cuts_a_flood() -> None:
    # As the daemon uses it: the start-up and a HOLD → FAILSAFE → ACTIVE escalation within one
    # second are all shown (the burst); a 100 Hz flood then gets one event per second.
    lim = EventLimiter(min_interval_s=1.0, burst=5)
    quick = [lim.allow(k * PERIOD_S) for k in range(7)]  # seven transitions in 70 ms
    assert quick == [True] * 5 + [False] * 2 and lim.pending == 2
    # A 100 Hz flood for 3 s from t = 2 s: the bucket has earned two events back (one per
    # second), then earns one a second: events at 2.0, 2.01, 3.0 and 4.0 s; the rest counted.
    flood = [k for k in range(300) if lim.allow(2.0 + k * PERIOD_S)]
    assert flood == [0, 1, 100, 200]
    assert lim.total_suppressed == 2 + 300 - len(flood)
    with pytest.raises(ValueError, match="burst"):
        EventLimiter(burst=0)


@pytest.mark.parametrize("bad", [-1.0, math.inf, math.nan])
def test_limiter_interval_validated(bad: float) -> None:
    with pytest.raises(ValueError, match="min_interval_s"):
        EventLimiter(min_interval_s=bad)


def test_an_inhibited_daemon_does_not_fly_and_stops_flying_at_once() -> None:
    """A rotor geometry that disagrees with the autopilot's (or is not read yet): no state is
    valid, WAIT_STATE and FAILSAFE are not left, ACTIVE ends in FAILSAFE without a HOLD."""
    why = "rotor geometry: CA_ROTOR2_PY -0.25 != -0.22"
    s = Supervisor(state_stale_s=0.03, hold_max_s=0.3)
    s.update(0.0, link_up=True, state_age_s=None)
    assert s.mode is Mode.WAIT_STATE
    for k in range(1, 50):
        assert s.update(0.01 * k, link_up=True, state_age_s=0.001, inhibited=why) is None
    assert s.mode is Mode.WAIT_STATE and s.reason == f"refusing to fly: {why}"
    t = s.update(0.6, link_up=True, state_age_s=0.001)  # the geometry agrees now
    assert t is not None and t.new is Mode.ACTIVE
    t = s.update(0.61, link_up=True, state_age_s=0.001, inhibited=why)
    assert t is not None and (t.old, t.new) == (Mode.ACTIVE, Mode.FAILSAFE)
    assert t.reason == f"refusing to fly: {why}" and not s.outputs_enabled
    assert s.update(0.62, link_up=True, state_age_s=0.001, inhibited=why) is None
    t = s.update(0.63, link_up=False, state_age_s=None, inhibited=why)  # link loss still counts
    assert t is not None and t.new is Mode.WAIT_LINK


@settings(max_examples=400, deadline=None)
@given(
    st.lists(
        st.sampled_from([0.0, math.nan, math.inf])
        | st.floats(-25.0, 25.0)
        | st.sampled_from([19.99999, 20.0, 20.00001, 5.0, 4.99999, 0.5, 0.49999]),
        min_size=12,
        max_size=12,
    ),
)
def test_the_fast_plausible_verdict_is_the_exact_one(x: list[float]) -> None:
    """The check's common case (well inside every limit, without hypot) gives the verdict the
    exact tests give, near the limits too."""
    box = Plausibility(max_position_error_m=20.0, max_speed_m_s=5.0, max_tilt_rad=0.5,
                       max_rate_rad_s=5.0)  # fmt: skip
    exact = Plausibility.__new__(Plausibility)
    for name in ("max_position_error_m", "max_speed_m_s", "max_tilt_rad", "max_rate_rad_s"):
        setattr(exact, name, getattr(box, name))
    # No common case: its sums of squares can never be below -1.
    exact._inside_position = exact._inside_speed = exact._inside_rate = -1.0
    assert box.check(x) == exact.check(x)
    assert box.check(np.array(x)) == box.check(x)
