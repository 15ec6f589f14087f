"""The control core, tick by tick: no pty, no clock, no output — what the daemon and replay run."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from configs.vehicle import load_controller
from daemon.actuators import ActuatorMap
from daemon.config import ReferenceConfig, SupervisorConfig
from daemon.core import ControlCore, Setpoint
from daemon.supervisor import Mode, Plausibility, Supervisor
from daemon.ticklog import TICK_DTYPE, TickStatus
from mpc import Controller

PERIOD_S = 0.01
HOVER = (0.0, 0.0, -1.5)


@pytest.fixture(scope="module")
def controller() -> Controller:
    return load_controller()


class Drive:
    """A core and a clock; ``tick()`` steps one period."""

    def __init__(self, controller: Controller) -> None:
        controller.reset()
        sup = SupervisorConfig()
        self.core = ControlCore(
            controller=controller,
            actuators=ActuatorMap.for_model(controller.model),
            supervisor=Supervisor.from_config(sup),
            plausibility=Plausibility.from_config(sup),
            reference=ReferenceConfig(),
        )
        self.row = np.zeros(1, dtype=TICK_DTYPE)[0]
        self.now_s = 100.0
        self.state = np.zeros(12)
        self.state[:3] = HOVER

    def tick(self, *, age_s: float | None = 0.002, link_up: bool = True, state: bool = True):  # type: ignore[no-untyped-def]
        self.now_s += PERIOD_S
        return self.core.tick(
            self.now_s,
            state=self.state if state else None,
            state_age_s=age_s if state else None,
            link_up=link_up,
            row=self.row,
        )


def test_start_up_active_hold_failsafe_and_back(controller: Controller) -> None:
    d = Drive(controller)
    r = d.tick(link_up=False, state=False)
    assert r.mode is Mode.WAIT_LINK and r.command is None and not r.failsafe
    assert d.row["status"] == TickStatus.NONE and math.isnan(d.row["u"][0])
    r = d.tick(state=False)
    assert r.mode is Mode.WAIT_STATE and r.transition is not None and r.command is None
    r = d.tick()
    assert r.mode is Mode.ACTIVE and r.command is not None
    assert d.row["status"] == TickStatus.CERTIFIED and d.row["certified"] == 1
    # At hover on the set-point: the trim, and the effective reference is the requested one.
    np.testing.assert_allclose(d.row["u"], d.core.actuators.trim_u, atol=1e-9)
    np.testing.assert_array_equal(d.row["effective_reference"], d.row["reference"])
    assert (r.command.motor_thrust_n > 0).all()
    # Stale state: HOLD on the predicted input, then FAILSAFE after hold_max_s (0.3 s).
    r = d.tick(age_s=0.05)
    assert r.mode is Mode.HOLD and r.command is not None
    assert d.row["status"] == TickStatus.HOLD
    modes = [d.tick(age_s=0.05).mode for _ in range(35)]
    first = modes.index(Mode.FAILSAFE)
    assert first in (29, 30)  # 0.30 s after entering HOLD (+ one tick of float rounding)
    assert all(m is Mode.HOLD for m in modes[:first])
    r = d.tick(age_s=0.05)
    assert r.mode is Mode.FAILSAFE and r.failsafe and r.command is None
    # A fresh state in FAILSAFE: the controller solves (nothing sent) ...
    r = d.tick()
    assert r.mode is Mode.FAILSAFE and r.command is None and d.row["certified"] == 1
    # ... and with its certified plan the next tick is ACTIVE again.
    r = d.tick()
    assert r.mode is Mode.ACTIVE and r.command is not None


def test_implausible_state_holds_and_is_not_solved(controller: Controller) -> None:
    d = Drive(controller)
    d.tick(state=False)
    assert d.tick().mode is Mode.ACTIVE
    d.state[9] = 8.0  # 8 rad/s roll rate
    r = d.tick()
    assert r.mode is Mode.HOLD and r.transition is not None
    assert "body rates" in r.transition.reason
    assert d.row["status"] == TickStatus.HOLD  # the predicted input, not a solve
    d.state[9] = 0.0
    assert d.tick().mode is Mode.HOLD  # solved and certified this tick ...
    assert d.tick().mode is Mode.ACTIVE  # ... so ACTIVE on the next


def test_setpoint_requests_are_validated_and_yaw_unwrapped(controller: Controller) -> None:
    core = Drive(controller).core
    local_ned = 1
    assert core.request_setpoint((1.0, 2.0, -3.0), 0.5, frame=local_ned, type_mask=0) is None
    assert core.setpoint == Setpoint((1.0, 2.0, -3.0), 0.5)
    assert core.request_setpoint((9.0, 0.0, -1.0), 0.0, frame=local_ned, type_mask=0) == (
        "outside the box"
    )
    assert core.request_setpoint((1.0, 0.0, -1.0), 0.0, frame=8, type_mask=0) == (
        "frame 8 not LOCAL_NED"
    )
    assert core.request_setpoint((1.0, 0.0, -1.0), 0.0, frame=local_ned, type_mask=0b111) == (
        "no position"
    )
    assert core.request_setpoint((math.nan, 0.0, -1.0), 0.0, frame=local_ned, type_mask=0) == (
        "not finite"
    )
    assert core.setpoint == Setpoint((1.0, 2.0, -3.0), 0.5)  # refusals change nothing
    # YAW_IGNORE keeps the yaw (whatever the field holds, NaN included).
    assert (
        core.request_setpoint((0.0, 0.0, -1.0), math.nan, frame=local_ned, type_mask=1 << 10)
        is None
    )
    assert core.setpoint.yaw_rad == 0.5
    # Across ±π the requested yaw is unwrapped for the governor: 3.1 → −3.1 is a 0.08 rad turn.
    core.request_setpoint((0.0, 0.0, -1.0), 3.1, frame=local_ned, type_mask=0)
    core.request_setpoint((0.0, 0.0, -1.0), -3.1, frame=local_ned, type_mask=0)
    assert core.setpoint.yaw_rad == -3.1
    assert core.reference_vector[8] == pytest.approx(2 * math.pi - 3.1)


def test_a_streamed_setpoint_is_one_comparison_and_a_changed_world_checks_again(
    controller: Controller,
) -> None:
    """A client re-sending its set-point (every second, or at the link's rate) is accepted at
    once when nothing changed; a new config, or a set-point set another way, runs the checks
    again."""
    import dataclasses

    core = Drive(controller).core
    local_ned = 1
    assert core.request_setpoint((1.0, 2.0, -3.0), 0.5, frame=local_ned, type_mask=0) is None
    made = core.setpoint
    assert core.request_setpoint((1.0, 2.0, -3.0), 0.5, frame=local_ned, type_mask=0) is None
    assert core.setpoint is made  # not even a new Setpoint
    # The box shrinks (a reload of [reference]): the same request is refused now.
    core.reference_config = dataclasses.replace(
        core.reference_config, box_max_ned_m=(0.5, 0.5, 0.0)
    )
    assert core.request_setpoint((1.0, 2.0, -3.0), 0.5, frame=local_ned, type_mask=0) == (
        "outside the box"
    )
    core.reference_config = ReferenceConfig()
    assert core.request_setpoint((1.0, 2.0, -3.0), 0.5, frame=local_ned, type_mask=0) is None
    # Set another way (the loop's reset, a replay): the same request is applied again.
    core.set_setpoint(Setpoint((0.0, 0.0, -1.0), 0.0))
    assert core.request_setpoint((1.0, 2.0, -3.0), 0.5, frame=local_ned, type_mask=0) is None
    assert core.setpoint == Setpoint((1.0, 2.0, -3.0), 0.5)
    # YAW_IGNORE repeated keeps the yaw of the set-point it was accepted with.
    core.request_setpoint((1.0, 2.0, -3.0), math.nan, frame=local_ned, type_mask=1 << 10)
    core.request_setpoint((1.0, 2.0, -3.0), math.nan, frame=local_ned, type_mask=1 << 10)
    assert core.setpoint.yaw_rad == 0.5


def test_a_far_setpoint_is_governed_in_the_record(controller: Controller) -> None:
    d = Drive(controller)
    d.tick(state=False)
    d.tick()
    d.core.request_setpoint((5.0, 5.0, -5.0), 0.0, frame=1, type_mask=0)
    gaps = []
    for _ in range(20):
        r = d.tick()
        assert r.mode is Mode.ACTIVE and d.row["certified"] == 1
        eff, req = d.row["effective_reference"], d.row["reference"]
        gaps.append(float(np.linalg.norm(eff[:3] - req[:3])))
    assert 0.0 < gaps[-1] < gaps[0] < float(np.linalg.norm(np.subtract((5, 5, -5), HOVER)))
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(gaps))
