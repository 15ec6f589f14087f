"""The control loop's set-point intake: a flood is counted whole but announced at a bounded rate."""

from __future__ import annotations

from typing import Any

import pytest

from configs.vehicle import load_controller
from daemon.actuators import ActuatorMap
from daemon.config import ReferenceConfig, SupervisorConfig
from daemon.core import POSITION_TARGET_YAW_IGNORE, ControlCore
from daemon.loop import ControlLoop
from daemon.notify import Notifier
from daemon.recorder import Recorder
from daemon.scheduler import LockstepTicker
from daemon.state import MAV_FRAME_LOCAL_NED, StateEstimator
from daemon.supervisor import Plausibility, Supervisor

MASK = 0b1111_1111_1000 | POSITION_TARGET_YAW_IGNORE


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def controller() -> Any:
    return load_controller()


def _loop(controller: Any, clock: _Clock, texts: list[tuple[int, str]]) -> ControlLoop:
    controller.reset()
    sup = SupervisorConfig()
    actuators = ActuatorMap.for_model(controller.model)
    core = ControlCore(
        controller=controller,
        actuators=actuators,
        supervisor=Supervisor.from_config(sup),
        plausibility=Plausibility.from_config(sup),
        reference=ReferenceConfig(),
    )
    return ControlLoop(
        ticker=LockstepTicker(0.05),
        core=core,
        output=None,  # type: ignore[arg-type]  # not used by the set-point intake
        actuators=actuators,
        estimator=StateEstimator("odometry"),
        recorder=Recorder(None),
        notifier=Notifier.from_env({}),
        link_up=lambda now_s: True,
        send_statustext=lambda sev, text: texts.append((sev, text)),
        clock=clock,
        period_s=0.01,
    )


def test_a_flood_of_refused_setpoints_is_counted_not_echoed(
    controller: Any, caplog: pytest.LogCaptureFixture
) -> None:
    clock, texts = _Clock(), []
    loop = _loop(controller, clock, texts)
    caplog.set_level("INFO", logger="daemon.loop")
    for _ in range(5000):  # 1 kHz for 5 s, each outside the box
        loop.on_position_target((9.0, 0.0, -1.5), None, MAV_FRAME_LOCAL_NED, MASK)
        clock.t += 0.001
    assert loop.setpoint_refusals == 5000
    # A burst of 5, then one a second: at most 5 + 5 over the 5 s.
    assert 5 <= len(texts) <= 10
    assert len(caplog.records) == len(texts)
    assert all(len(t.encode()) <= 50 and sev == 4 for sev, t in texts)
    assert "suppressed)" in texts[-1][1]


def test_the_same_setpoint_streamed_is_announced_once(controller: Any) -> None:
    clock, texts = _Clock(), []
    loop = _loop(controller, clock, texts)
    for _ in range(100):
        loop.on_position_target((1.0, 0.0, -1.5), None, MAV_FRAME_LOCAL_NED, MASK)
        clock.t += 0.01
    assert texts == [(6, "ihmpcd: setpoint 1.00 0.00 -1.50")]
    assert loop.setpoint_refusals == 0
