"""The SITL core, without I/O: plant, sensors, emulated PX4, scenario, UART models and truth log.

A clock (sitl/clock.py) drives it: it feeds received bytes with :meth:`Simulation.receive`,
advances physics with :meth:`Simulation.step_physics`, and collects the bytes due on the wire with
:meth:`Simulation.pop_tx`. Sim time is ``step_index · dt`` exactly, so lockstep runs repeat.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2

from mpc.models.flying_platform import FlyingPlatform
from mpc.models.multirotor import Multirotor
from sitl.codec import MavlinkCodec
from sitl.config import SitlConfig
from sitl.hold import HoldController
from sitl.link import LinkStats, uarts
from sitl.modes import FlightMode
from sitl.params import PARAM_VALUE_FRAME_BYTES, ParamServer
from sitl.perturbation import Perturbation
from sitl.plant import NO_DISTURBANCE, Disturbance, Plant
from sitl.px4 import Px4Emulator
from sitl.scenarios import Scenario, SetpointEvent
from sitl.sensors import SensorModel, StateEstimate
from sitl.telemetry import SITL_EPOCH_UNIX_US, BatteryModel, TelemetryContext, build_message
from sitl.truthlog import TruthLog

if TYPE_CHECKING:
    from sitl.can.nodes import CanBusEmulator

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

PX4_SYSTEM_ID = 1
PX4_COMPONENT_ID = 1
COMPANION_COMPONENT_ID = 191
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190
SETPOINT_REPEAT_S = 1.0
POSITION_TYPE_MASK = 0b0000_1001_1111_1000  # position + yaw; ignore velocity, accel, yaw rate


#: HEARTBEAT.type of a multirotor by its rotor count (PX4's MAV_TYPE for its airframes).
_MAV_TYPES = {
    4: mavlink2.MAV_TYPE_QUADROTOR,
    6: mavlink2.MAV_TYPE_HEXAROTOR,
    8: mavlink2.MAV_TYPE_OCTOROTOR,
}


def position_target(
    time_boot_ms: int, position_ned_m: Sequence[float], yaw_rad: float
) -> mavlink2.MAVLink_set_position_target_local_ned_message:
    """The ground station's SET_POSITION_TARGET_LOCAL_NED to the companion: position and yaw."""
    x, y, z = (float(v) for v in position_ned_m)
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, PX4_SYSTEM_ID, COMPANION_COMPONENT_ID,
        mavlink2.MAV_FRAME_LOCAL_NED, POSITION_TYPE_MASK,
        x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(yaw_rad), 0.0,
    )  # fmt: skip


def _is_mode_request(msg: mavlink2.MAVLink_message) -> bool:
    """DO_SET_MODE (COMMAND_LONG or COMMAND_INT) or the legacy SET_MODE."""
    msg_id = msg.get_msgId()
    if msg_id == mavlink2.MAVLINK_MSG_ID_SET_MODE:
        return True
    commands = (mavlink2.MAVLINK_MSG_ID_COMMAND_LONG, mavlink2.MAVLINK_MSG_ID_COMMAND_INT)
    return msg_id in commands and int(msg.command) == mavlink2.MAV_CMD_DO_SET_MODE


@dataclass(frozen=True)
class StartCondition:
    """Where and how the vehicle starts."""

    airborne: bool  # True: hover, armed, AUTO_LOITER; False: on the ground, disarmed


class Simulation:
    """The SITL, advanced one physics step at a time.

    Parameters
    ----------
    model : FlyingPlatform or Multirotor
        Vehicle model.
    config : SitlConfig
        SITL parameters (link parameters already merged with the command line).
    scenario : Scenario
        What happens after OFFBOARD is engaged.
    seed : int
        Seed of every random draw (sensor noise, link corruption).
    start : StartCondition
        Initial condition.
    lockstep : bool
        Lockstep clock: no wire delay or RX pacing (see docs/sitl.md).
    log : TruthLog or None
        Where ground truth goes.
    can : CanBusEmulator or None
        The DroneCAN actuator bus (``--can-link``): once it has engaged (first RawCommand) the
        plant's actuators follow its ESC and servo nodes instead of the emulated PX4, and
        scenario time counts from that engagement instead of OFFBOARD's.
    signing_key : bytes, optional
        MAVLink 2 signing key of the PX4 and the GCS (pymavlink's signing; link ids 0 and 1).
    perturbation : Perturbation, optional
        How the plant and its sensors differ from ``model`` (sitl/perturbation.py); the
        emulated PX4 (its hold controller, the telemetry's covariances) keeps the model's.
        None or identity: not at all.
    engage_hold_s : float, optional
        Lockstep: engagement happens at the first control period at or after this time. A
        mode request (DO_SET_MODE, SET_MODE) that arrives earlier is answered then, and sim
        time waits there until the companion has engaged OFFBOARD, for at most ``[lockstep]
        timeout_s`` of wall time; so engagement does not depend on when the companion's
        handshake happens to run on its wall clock (docs/sitl.md, "Lockstep"). None, or a CAN
        bus (engaged by its first RawCommand): neither.

    Raises
    ------
    configs.schema.FieldError
        A perturbation that does not fit the vehicle or the sensors.
    """

    def __init__(
        self,
        *,
        model: FlyingPlatform | Multirotor,
        config: SitlConfig,
        scenario: Scenario,
        seed: int,
        start: StartCondition,
        lockstep: bool,
        log: TruthLog | None,
        can: CanBusEmulator | None = None,
        signing_key: bytes | None = None,
        perturbation: Perturbation | None = None,
        engage_hold_s: float | None = None,
    ) -> None:
        self.model = model
        self.can = can
        if can is not None:
            can.on_event = self._event
        self.config = config
        self.scenario = scenario
        self.lockstep = lockstep
        self.log = log
        self.dt_s = config.physics.dt_s
        self.step_index = 0
        substeps = config.physics.substeps
        # The engagement hold (lockstep, MAVLink: with a CAN bus, engagement is its first
        # RawCommand, which no handshake delays).
        self._hold_step = (
            None
            if engage_hold_s is None or not lockstep or can is not None
            else math.ceil(engage_hold_s / config.physics.control_period_s - 1e-9) * substeps
        )
        sensor_seq, tx_seq, rx_seq = np.random.SeedSequence(seed).spawn(3)
        x0 = np.zeros(12)
        x0[0:3] = config.physics.start_position_ned_m
        if not start.airborne:
            x0[2] = config.physics.ground_z_ned_m
        self.plant = Plant(
            model,
            config.actuators,
            ground_z_ned_m=config.physics.ground_z_ned_m,
            state=x0,
            perturbation=perturbation,
        )
        self.perturbation = self.plant.perturbation
        """The perturbation applied, every per-actuator key in full; None for none."""
        sensors = config.sensors if perturbation is None else perturbation.sensors(config.sensors)
        self.hold = HoldController(model)
        self.sensors = SensorModel(sensors, self.dt_s, np.random.default_rng(sensor_seq))
        self.px4 = Px4Emulator(
            config=config.px4,
            max_thrust_n=1.0,
            max_flap_rad=1.0,
            armed=start.airborne,
            mode=FlightMode.AUTO_LOITER,
            hold_position_ned_m=x0[0:3],
            system_id=PX4_SYSTEM_ID,
            component_id=PX4_COMPONENT_ID,
            ground_z_ned_m=config.physics.ground_z_ned_m,
            landed=not start.airborne,
            params=ParamServer.from_px4_config(
                config.px4,
                link=config.link,
                system_id=PX4_SYSTEM_ID,
                component_id=PX4_COMPONENT_ID,
                # A signed PARAM_VALUE carries 13 more bytes: the pacing counts them.
                frame_bytes=PARAM_VALUE_FRAME_BYTES + (13 if signing_key is not None else 0),
                geometry=(
                    model.px4_geometry_params() if hasattr(model, "px4_geometry_params") else None
                ),
            ),
            layout=self.plant.vehicle.layout,
        )
        vehicle = self.plant.vehicle
        self._mav_type = _MAV_TYPES.get(
            vehicle.n_motors if vehicle.kind == "multirotor" else 0,
            mavlink2.MAV_TYPE_TRICOPTER,
        )
        self.battery = BatteryModel(
            hover_thrust_n=float(np.mean(vehicle.hover_motor_thrust_n)),
            # An EDF of the Flying Platform draws 870 W at hover; an x500-class motor ~100 W.
            hover_power_w=870.0 if vehicle.kind == "flying_platform" else 100.0,
        )
        if not start.airborne:
            self.plant.set_actuators(np.zeros(self.plant.n_actuators))
            self.plant.on_ground = True
        self.codec = MavlinkCodec(PX4_SYSTEM_ID, PX4_COMPONENT_ID, signing_key=signing_key)
        self.gcs_codec = MavlinkCodec(
            GCS_SYSTEM_ID, GCS_COMPONENT_ID, signing_key=signing_key, link_id=1
        )
        self.link_stats = LinkStats()
        self.uart_tx, self.uart_rx = uarts(
            config.link, lockstep=lockstep, tx_seed=tx_seq, rx_seed=rx_seq, stats=self.link_stats
        )
        self._pending: collections.deque[mavlink2.MAVLink_message] = collections.deque()
        self._deferred: collections.deque[mavlink2.MAVLink_message] = collections.deque()
        self.beacons = 0
        self._setpoint_sent: SetpointEvent | None = None
        self._setpoint_sent_s = -math.inf
        self._was_dropout = False
        self._was_force = False
        self._disturbance: Disturbance = NO_DISTURBANCE
        self.estimate: StateEstimate = self.sensors.sample(0.0, self.plant.state)
        self._update_commands()
        self._emit(0.0)
        self.log_row()

    # ------------------------------------------------------------------ time
    @property
    def time_s(self) -> float:
        """Sim time, s."""
        return self.step_index * self.dt_s

    @property
    def engaged_s(self) -> float | None:
        """When the companion took the actuators: OFFBOARD, or with a CAN bus its engagement."""
        if self.can is not None:
            return self.can.engaged_s
        return self.px4.offboard_engaged_s

    def scenario_time_s(self, time_s: float | None = None) -> float | None:
        """Seconds since the companion took the actuators (None before)."""
        engaged = self.engaged_s
        if engaged is None:
            return None
        return (self.time_s if time_s is None else time_s) - engaged

    @property
    def finished(self) -> bool:
        """True when the scenario's duration has elapsed."""
        st = self.scenario_time_s()
        return st is not None and st >= self.scenario.duration_s - 1e-9

    # ------------------------------------------------------------------ receive
    def receive(self, data: bytes) -> None:
        """Parse bytes from the companion; messages wait in order for :meth:`process`."""
        self._pending.extend(self.codec.parse(data))

    def process(self, *, stop_at_complete_setpoint: bool = False) -> bool:
        """Handle pending messages at the current sim time.

        Parameters
        ----------
        stop_at_complete_setpoint : bool
            Lockstep: stop right after the message that completes the setpoint (both groups
            since the last period); later messages stay pending for the next period.

        Returns
        -------
        bool
            True if a complete setpoint is in (lockstep), else whether any message was handled.
        """
        now = self.time_s
        handled = False
        can = self.can
        # The engagement hold: mode requests before it wait for it; at it every message is
        # handled (the OFFBOARD request comes after the period's setpoint) and the period is
        # not complete until the companion has engaged.
        hold = self._hold_step is not None and self.engaged_s is None
        deferring = hold and self.step_index < (self._hold_step or 0)
        holding = hold and stop_at_complete_setpoint and self.step_index == self._hold_step
        while self._deferred and not deferring:  # at the hold (or once past it), first
            self.px4.handle(self._deferred.popleft(), now)
            handled = True
        stop_mavlink = stop_at_complete_setpoint and can is None and not holding
        while self._pending:
            if stop_mavlink and self.px4.complete_setpoint():
                break
            msg = self._pending.popleft()
            if deferring and _is_mode_request(msg):
                self._deferred.append(msg)
                continue
            self.px4.handle(msg, now)
            handled = True
        if can is not None:
            handled = can.process(now, stop_at_complete_setpoint=stop_at_complete_setpoint) or (
                handled and not stop_at_complete_setpoint
            )
        self._submit_replies(now)
        if holding and self.engaged_s is None:
            return False
        if stop_at_complete_setpoint:
            if can is not None:  # CAN commands, or the lockstep acknowledgement on MAVLink
                return handled or self.px4.lockstep_acked
            return self.px4.complete_setpoint()
        return handled

    def receive_can(self, data: bytes) -> None:
        """Bytes from the slcan pty (no-op without a CAN bus)."""
        if self.can is not None:
            self.can.receive(data, self.time_s)

    def pop_can_tx(self) -> bytes:
        """Bytes due on the slcan pty."""
        return b"" if self.can is None else self.can.pop_tx()

    def clear_step(self) -> None:
        """Lockstep: start collecting the next period's complete setpoint."""
        self.px4.clear_step()
        if self.can is not None:
            self.can.clear_step()

    # ------------------------------------------------------------------ physics
    def step_physics(self) -> None:
        """Advance one physics step; emit the messages due at the new time."""
        t0 = self.time_s
        st0 = self.scenario_time_s(t0)
        if st0 is not None:
            # The end is the next step's start, computed the same way: st0 + dt can fall short
            # of it by a rounding error and let an impulse at the boundary slip between steps.
            st1 = self.scenario_time_s((self.step_index + 1) * self.dt_s)
            assert st1 is not None
            for impulse in self.scenario.impulses_between(st0, st1):
                self.plant.apply_rate_impulse(np.array(impulse.delta_rates_frd_rad_s))
                self._event(t0, "rate_impulse", str(impulse.delta_rates_frd_rad_s))
        disturbance = self.scenario.disturbance_at(st0)
        force_now = disturbance.force_ned_n is not None
        if force_now != self._was_force:
            self._event(t0, "force_on" if force_now else "force_off", "")
            self._was_force = force_now
        self._disturbance = disturbance
        self.plant.step(self.dt_s, disturbance)
        motors, _ = self.plant.vehicle.split(self.plant.actuators)
        self.battery.step(self.dt_s, motors, self.px4.armed)
        self.step_index += 1
        t = self.time_s
        self.estimate = self.sensors.sample(t, self.plant.state)
        self.px4.observe(self.estimate.position_ned_m, float(self.estimate.euler_rad[2]))
        self.px4.update(t, self.plant.on_ground)
        if (
            self.step_index % self.config.physics.substeps == 0
            or self.px4.mode is FlightMode.OFFBOARD
            or (self.can is not None and self.can.engaged)
        ):
            self._update_commands()  # PX4's own hold controller runs once a control period
        self._emit(t)

    def _update_commands(self) -> None:
        px4 = self.px4
        if self.can is not None and self.can.engaged:
            self.plant.command(*self.can.actuator_commands(self.time_s))
        elif not px4.armed:
            self.plant.command(np.zeros(self.plant.n_actuators), np.zeros(0))
        elif px4.mode is FlightMode.OFFBOARD:
            self.plant.command(*px4.offboard_actuators())
        else:
            ref, vel, acc, yaw = px4.setpoint(self.time_s)
            est = self.estimate.as_state()
            self.plant.command(*self.hold.actuators(est, ref, vel, yaw, acc))

    # ------------------------------------------------------------------ transmit
    def _submit(self, msg: mavlink2.MAVLink_message, now: float, codec: MavlinkCodec) -> None:
        frame = codec.pack(msg)
        st = self.scenario_time_s(now)
        dropout = self.scenario.dropout_at(st)
        if dropout != self._was_dropout:
            self._event(now, "dropout_start" if dropout else "dropout_end", "")
            self._was_dropout = dropout
        if not dropout:
            self.uart_tx.submit(frame, now, msg.get_type())

    def _submit_replies(self, now: float) -> None:
        for msg in self.px4.take_replies():
            self._submit(msg, now, self.codec)
        # A parameter list goes out as PX4 sends it: a few at a time, while the UART has room.
        free = self.config.link.tx_buffer_bytes - math.ceil(self.uart_tx.backlog_bytes(now))
        for msg in self.px4.poll_params(now, tx_free_bytes=free):
            self._submit(msg, now, self.codec)
        for event in self.px4.take_events():
            self._event(event.time_s, event.name, event.detail)

    def _context(self, now: float) -> TelemetryContext:
        g0, g1 = self.plant.vehicle.encode(self.plant.commands)
        cs, ls = self.codec.stats, self.link_stats
        return TelemetryContext(
            time_s=now,
            mode=self.px4.mode,
            armed=self.px4.armed,
            system_status=self.px4.system_status,
            controls_group0=g0,
            controls_group1=g1,
            errors_comm=cs.rx_bad_data + cs.rx_unknown + self.px4.stats.setpoints_nonfinite,
            drop_rate_comm_pct=100.0 * ls.tx_dropped_frames / max(1, ls.tx_frames),
            landed_state=self.px4.landed_state,
            prearm_ok=self.px4.prearm_ok,
            home_position_ned_m=self.px4.home_position_ned_m,
            home_yaw_rad=self.px4.home_yaw_rad,
            origin=self.px4.origin,
            battery=self.battery.state(),
            mav_type=self._mav_type,
        )

    def _emit(self, now: float) -> None:
        self._submit_replies(now)
        if self.can is not None:
            self.can.emit(now, self.plant.actuators, self.plant.commands)
        names = self.px4.streams.due(now) + self.px4.take_requested()
        if names:
            if "HIGHRES_IMU" in names:
                accel = self.sensors.accelerometer(
                    self.plant.specific_force_frd_m_s2(self._disturbance)
                )
                self.estimate = dataclasses.replace(self.estimate, specific_force_frd_m_s2=accel)
            ctx = self._context(now)
            for name in names:
                try:
                    msg = build_message(name, self.estimate, ctx, self.config.sensors)
                except Exception:  # never expected (tests count these); never fatal either
                    self.px4.note_failure(f"building {name}", now)
                    continue
                self._submit(msg, now, self.codec)
        self._emit_setpoint(now)

    def _emit_setpoint(self, now: float) -> None:
        st = self.scenario_time_s(now)
        active = self.scenario.setpoint_at(-math.inf if st is None else st)
        if active == self._setpoint_sent and now - self._setpoint_sent_s < SETPOINT_REPEAT_S:
            return
        if active != self._setpoint_sent:
            self._event(now, "setpoint", f"{active.position_ned_m} yaw {active.yaw_rad}")
        self._setpoint_sent, self._setpoint_sent_s = active, now
        msg = position_target(round(now * 1e3), active.position_ned_m, active.yaw_rad)
        self._submit(msg, now, self.gcs_codec)

    def pop_tx(self, now_s: float) -> tuple[bytes, int]:
        """Bytes due on the wire by ``now_s`` and how many lockstep trigger messages they hold."""
        frames = self.uart_tx.pop_due(now_s)
        trigger = self.config.lockstep.trigger_message
        return b"".join(f for _, f in frames), sum(1 for tag, _ in frames if tag == trigger)

    def beacon(self, now_s: float) -> bytes:
        """The lockstep clock beacon of a period without a trigger (a dropout): a SYSTEM_TIME
        at ``now_s`` from the PX4 (docs/sitl.md, "Lockstep").

        It is the simulation's clock, not the PX4's telemetry, so a link dropout does not drop
        it: in lockstep the companion's clock is made of the messages' times, and without it a
        dropout would take no time at all for the companion.
        """
        self.beacons += 1
        msg = mavlink2.MAVLink_system_time_message(
            SITL_EPOCH_UNIX_US + round(now_s * 1e6), round(now_s * 1e3)
        )
        return self.codec.pack(msg)

    # ------------------------------------------------------------------ logging
    def _event(self, time_s: float, name: str, detail: str) -> None:
        logger.info("t=%.3f event %s %s", time_s, name, detail)
        if self.log is not None:
            st = self.scenario_time_s(time_s)
            self.log.event(time_s, math.nan if st is None else st, name, detail)

    def log_row(self) -> None:
        """Write the truth row for the current sim time."""
        if self.log is None:
            return
        st = self.scenario_time_s()
        sp = self.scenario.setpoint_at(-math.inf if st is None else st)
        force = self._disturbance.force_ned_n
        force_ned = np.zeros(3) if force is None else force
        layout = self.plant.vehicle.layout
        raw0 = self.px4.controls.get(0, np.full(8, math.nan))[: layout.n_motors]
        raw1 = self.px4.controls.get(1, np.full(8, math.nan))[: layout.n_servos]
        values: list[object] = [
            self.time_s,
            math.nan if st is None else st,
            self.px4.mode.name,
            self.px4.armed,
            self.px4.failsafe,
            self.plant.on_ground,
        ]
        values += [float(v) for v in self.plant.state]
        values += [float(v) for v in self.plant.thrust_vectors()]
        values += [float(v) for v in self.plant.actuators]
        values += [float(v) for v in self.plant.commands]
        values += [float(v) for v in raw0] + [float(v) for v in raw1]
        values += [*(float(v) for v in sp.position_ned_m), float(sp.yaw_rad)]
        values += [float(v) for v in force_ned] + [self.scenario.dropout_at(st)]
        values += [self.px4.stats.setpoints, self.link_stats.tx_dropped_frames]
        self.log.row(values)
