"""Where actuator commands go: one protocol, two implementations.

The control core (:mod:`daemon.core`) hands each tick's physical :class:`ActuatorCommand` (motor
thrusts N, servo angles rad; any vehicle) to an :class:`Output` and never asks which one it has:

* :class:`MavlinkOutput` — SET_ACTUATOR_CONTROL_TARGET groups 0 (motors) and 1 (servos) to the
  PX4. FAILSAFE and stop send nothing: the PX4's own offboard-loss failsafe (COM_OF_LOSS_T) takes
  over, and an old setpoint is never re-sent.
* :class:`daemon.can.backend.CanBackend` — esc.RawCommand (one element per motor) and, when the
  vehicle has servos, actuator.ArrayCommand on the CAN bus. With no autopilot on the path,
  FAILSAFE sends its own bounded descent-then-stop sequence and stop sends zero thrust three
  times (docs/can.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from daemon.actuators import ActuatorCommand, ActuatorMap
from daemon.supervisor import Mode
from daemon.ticklog import TickRow

FloatArray = npt.NDArray[np.float64]

__all__ = ["ActuatorCommand", "MavlinkOutput", "Output"]

_STATUS_FIELDS = ("esc_rpm", "esc_current_a", "esc_age_s", "servo_position_rad", "servo_age_s")


class Output(Protocol):
    """An actuator output of the daemon."""

    name: str

    def send(self, command: ActuatorCommand, now_s: float) -> bool:
        """Send this tick's command (ACTIVE and HOLD); whether it was written."""
        ...

    def failsafe(self, now_s: float) -> tuple[ActuatorCommand | None, bool]:
        """A FAILSAFE tick: ``(command sent or None, written)``."""
        ...

    def on_mode(self, mode: Mode, now_s: float) -> None:
        """The supervisor entered ``mode`` at ``now_s``."""
        ...

    def fill_status(self, row: Any, now_s: float) -> None:
        """The actuators' own status into a tick record (NaN where there is none)."""
        ...

    def stop(self) -> None:
        """The daemon stops: the output's stop sequence."""
        ...

    def close(self) -> None:
        """Release the output."""
        ...

    def summary(self) -> str:
        """Counters for the exit summary ('' if none)."""
        ...


class MavlinkOutput:
    """SET_ACTUATOR_CONTROL_TARGET groups 0 and 1, encoded by ``actuators``.

    Parameters
    ----------
    actuators : ActuatorMap
        Encodes a command to the 16 normalised controls.
    send_targets : callable
        ``(controls (16 floats), now_s) -> bool``: writes the two messages (the MAVLink
        role's).
    """

    name = "mavlink"

    def __init__(
        self, actuators: ActuatorMap, send_targets: Callable[[list[float], float], bool]
    ) -> None:
        self._actuators = actuators
        self._send_targets = send_targets
        self._filled: TickRow | None = None

    def send(self, command: ActuatorCommand, now_s: float) -> bool:
        return self._send_targets(self._actuators.controls_list(command), now_s)

    def failsafe(self, now_s: float) -> tuple[ActuatorCommand | None, bool]:
        return None, False

    def on_mode(self, mode: Mode, now_s: float) -> None:
        return None

    def fill_status(self, row: Any, now_s: float) -> None:
        if row is self._filled:
            return  # the loop's own TickRow keeps them: NaN already, and nobody else sets them
        for name in _STATUS_FIELDS:
            row[name] = math.nan
        if row.__class__ is TickRow:
            self._filled = row

    def stop(self) -> None:
        return None

    def close(self) -> None:
        return None

    def summary(self) -> str:
        return ""
