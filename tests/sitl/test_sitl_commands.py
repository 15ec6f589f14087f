"""The emulated PX4's command intake, navigator commands, mission and FTP answers (sitl.px4),
driven with pymavlink messages as MAVSDK, MAVProxy and QGroundControl send them."""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2
from sitl_testkit import SitlProcess

from mpc.models.flying_platform import FlyingPlatform
from sitl.codec import MavlinkCodec
from sitl.config import Px4Config, SitlConfig
from sitl.hold import GeoOrigin, HoldController, Leg
from sitl.modes import FlightMode
from sitl.plant import Plant
from sitl.px4 import Px4Emulator
from sitl.scenarios import get_scenario
from sitl.sim import Simulation, StartCondition

NAN = math.nan
INT32_MAX = 2**31 - 1
GCS = (255, 190)
MODEL = FlyingPlatform()

ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink2.MAV_RESULT_DENIED
UNSUPPORTED = mavlink2.MAV_RESULT_UNSUPPORTED
FAILED = mavlink2.MAV_RESULT_FAILED

LOITER = (4 << 16) | (3 << 24)
TAKEOFF = (4 << 16) | (2 << 24)
LAND = (4 << 16) | (6 << 24)
RTL = (4 << 16) | (5 << 24)


# ----------------------------------------------------------------------- sans-I/O emulator
def _px4(*, armed: bool = True, landed: bool = False, z: float = -1.5) -> Px4Emulator:
    return Px4Emulator(
        config=Px4Config(),
        max_thrust_n=40.0,
        max_flap_rad=math.radians(12),
        armed=armed,
        mode=FlightMode.AUTO_LOITER,
        hold_position_ned_m=np.array([0.0, 0.0, z]),
        landed=landed,
    )


class _Client:
    """A client on the wire: frames packed with its identity, parsed by the PX4's codec."""

    def __init__(self, px4: Px4Emulator, system: int = 255, component: int = 190) -> None:
        self.px4 = px4
        self.codec = MavlinkCodec(system, component)
        self.px4_rx = MavlinkCodec(1, 1)
        self.identity = (system, component)

    def send(
        self, msg: mavlink2.MAVLink_message, now_s: float = 0.0
    ) -> list[mavlink2.MAVLink_message]:
        for parsed in self.px4_rx.parse(self.codec.pack(msg)):
            self.px4.handle(parsed, now_s)
        replies = self.px4.take_replies()
        out = MavlinkCodec(1, 1)
        for reply in replies:  # every reply must pack (types and ranges on the wire)
            out.pack(reply)
        return replies

    def long(
        self, command: int, *params: float, now_s: float = 0.0
    ) -> list[mavlink2.MAVLink_message]:
        p = [*params, NAN, NAN, NAN, NAN, NAN, NAN, NAN][:7]
        return self.send(mavlink2.MAVLink_command_long_message(1, 1, command, 0, *p), now_s)

    def ack(self, replies: list[mavlink2.MAVLink_message], command: int) -> int:
        acks = [m for m in replies if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1, acks
        assert acks[0].command == command
        assert (acks[0].target_system, acks[0].target_component) == self.identity
        return int(acks[0].result)


def test_the_measured_crashes_are_answered() -> None:
    """What MAVSDK sent (issue 12): disarm with param2 NaN, 511 with NaN/inf, 512 NaN, and
    COMMAND_INT 400 with NaN; each ends in one COMMAND_ACK, nothing raises."""
    px4 = _px4(armed=True, landed=True)
    client = _Client(px4)
    px4.update(0.0, landed=True)
    assert client.ack(client.long(400, 0.0, NAN), 400) == ACCEPTED  # MAVSDK action.disarm()
    assert not px4.armed
    assert client.ack(client.long(511, NAN, 1e5), 511) == FAILED
    assert client.ack(client.long(511, math.inf, 1e5), 511) == FAILED
    assert client.ack(client.long(511, 331.0, NAN), 511) == ACCEPTED  # NaN interval: default
    assert px4.streams.interval_s("ODOMETRY") == pytest.approx(1 / 30)
    assert client.ack(client.long(512, NAN), 512) == DENIED
    command_int = mavlink2.MAVLink_command_int_message(
        1, 1, 0, 400, 0, 0, NAN, NAN, NAN, NAN, INT32_MAX, INT32_MAX, NAN
    )
    assert client.ack(client.send(command_int), 400) == DENIED  # arm/disarm NaN: unsupported
    assert px4.stats.handler_errors == 0


_FLOATS = st.one_of(
    st.sampled_from([NAN, math.inf, -math.inf, 1e38, -1e38, 0.0, -0.0, 1.0, -1.0, 21196.0]),
    st.integers(-(2**31), 2**31).map(float),
    st.floats(width=32, allow_nan=True, allow_infinity=True),
)
_INT32 = st.one_of(
    st.sampled_from([INT32_MAX, -(2**31), 0, 0x7FF80000, 473977420, 85455940]),
    st.integers(-(2**31), INT32_MAX),
)
_ALL_COMMANDS = [*sorted(_px4().handled_commands), 0, 16, 176, 179, 246, 519, 528, 65535]


@st.composite
def _commands(draw: st.DrawFn) -> mavlink2.MAVLink_message:
    command = draw(st.sampled_from(_ALL_COMMANDS))
    p = [draw(_FLOATS) for _ in range(7)]
    if draw(st.booleans()):
        return mavlink2.MAVLink_command_long_message(1, 1, command, 0, *p)
    frame = draw(st.sampled_from([0, 3, 5, 6, 1, 2, 255]))
    x, y = draw(_INT32), draw(_INT32)
    return mavlink2.MAVLink_command_int_message(1, 1, frame, command, 0, 0, *p[:4], x, y, p[6])


@settings(max_examples=400, deadline=None)
@given(
    armed=st.booleans(),
    landed=st.booleans(),
    commands=st.lists(_commands(), min_size=1, max_size=6),
)
def test_any_parameters_any_command_one_ack_no_exception(
    armed: bool, landed: bool, commands: list[mavlink2.MAVLink_message]
) -> None:
    px4 = _px4(armed=armed, landed=landed)
    client = _Client(px4, 42, 7)
    for k, msg in enumerate(commands):
        now = 0.1 * k
        px4.update(now, landed)
        assert client.ack(client.send(msg, now), msg.command) in (
            ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED,
        )  # fmt: skip
        position, velocity, acceleration, yaw = px4.setpoint(now + 0.05)
        assert np.all(np.isfinite(position)) and np.all(np.isfinite(velocity))
        assert np.all(np.isfinite(acceleration)) and math.isfinite(yaw)
    assert px4.stats.handler_errors == 0


def _gcs_sim(*, airborne: bool) -> Simulation:
    return Simulation(
        model=MODEL,
        config=SitlConfig(),
        scenario=get_scenario("hover"),
        seed=5,
        start=StartCondition(airborne=airborne),
        lockstep=True,
        log=None,
    )


class _Gcs:
    """A ground station on a Simulation: sends, steps physics, keeps what arrives."""

    def __init__(self, sim: Simulation, system: int = 255, component: int = 190) -> None:
        self.sim = sim
        self.codec = MavlinkCodec(system, component)
        self.rx = MavlinkCodec(system, component)
        self.identity = (system, component)
        self.received: list[tuple[float, mavlink2.MAVLink_message]] = []

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        self.sim.receive(self.codec.pack(msg))
        self.sim.process()
        self._collect()

    def long(self, command: int, *params: float) -> None:
        p = [*params, NAN, NAN, NAN, NAN, NAN, NAN, NAN][:7]
        self.send(mavlink2.MAVLink_command_long_message(1, 1, command, 0, *p))

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / self.sim.dt_s)):
            self.sim.step_physics()
            self._collect()

    def _collect(self) -> None:
        data, _ = self.sim.pop_tx(self.sim.time_s)
        self.received += [(self.sim.time_s, m) for m in self.rx.parse(data)]

    def of(self, kind: str) -> list[mavlink2.MAVLink_message]:
        return [m for _, m in self.received if m.get_type() == kind]

    def last_ack(self, command: int) -> int:
        acks = [m for m in self.of("COMMAND_ACK") if m.command == command]
        assert acks and (acks[-1].target_system, acks[-1].target_component) == self.identity
        return int(acks[-1].result)


_SIM_CACHE: dict[str, Simulation] = {}


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(commands=st.lists(_commands(), min_size=1, max_size=4))
def test_the_simulation_survives_any_command(
    commands: list[mavlink2.MAVLink_message],
) -> None:
    """Through the whole SITL: requested messages are built and packed, physics goes on."""
    sim = _SIM_CACHE.setdefault("sim", _gcs_sim(airborne=True))
    gcs = _Gcs(sim, 42, 7)
    for msg in commands:
        before = len(gcs.of("COMMAND_ACK"))
        gcs.send(msg)
        acks = gcs.of("COMMAND_ACK")[before:]
        assert [a.command for a in acks] == [msg.command]
        gcs.run(0.02)
    assert sim.px4.stats.handler_errors == 0
    assert np.all(np.isfinite(sim.plant.state))


def test_a_failing_handler_is_answered_failed_logged_and_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    px4 = _px4()
    client = _Client(px4)

    def broken(command: object, now_s: float) -> int:
        raise RuntimeError("boom")

    px4._commands[mavlink2.MAV_CMD_NAV_LAND] = broken  # fault injection
    px4._handlers["TIMESYNC"] = lambda msg, now_s: broken(msg, now_s)
    with caplog.at_level(logging.ERROR, logger="sitl.px4"):
        for k in range(5):
            assert client.ack(client.long(21, now_s=0.1 * k), 21) == FAILED
            client.send(mavlink2.MAVLink_timesync_message(0, 1), 0.1 * k)
        client.long(21, now_s=1.5)
    assert px4.stats.handler_errors == 11
    logged = [r for r in caplog.records if "failed" in r.getMessage()]
    assert len(logged) == 2  # t = 0 and t = 1.5: at most one a second of sim time
    assert logged[0].exc_info is not None


def test_commands_for_others_are_not_answered() -> None:
    px4 = _px4()
    client = _Client(px4)
    replies = client.send(mavlink2.MAVLink_command_long_message(2, 1, 400, 0, 1, *[0.0] * 6))
    replies += client.send(mavlink2.MAVLink_command_long_message(1, 42, 400, 0, 1, *[0.0] * 6))
    assert replies == [] and px4.stats.ignored_messages == 2
    # PX4 answers 520 whatever the component (MAVSDK and MAVROS broadcast it).
    replies = client.send(mavlink2.MAVLink_command_long_message(1, 0, 520, 0, 1, *[0.0] * 6))
    replies += client.send(mavlink2.MAVLink_command_long_message(1, 42, 520, 0, 1, *[0.0] * 6))
    assert [r.result for r in replies] == [ACCEPTED, ACCEPTED]
    assert px4.take_requested() == ["AUTOPILOT_VERSION", "AUTOPILOT_VERSION"]


def test_px4_receiver_sanity_checks() -> None:
    """PX4 denies a COMMAND_LONG with INT32_MAX in param5/6 and a COMMAND_INT with NaN's bits
    in x/y; INT32_MAX in x and y of a COMMAND_INT means "unused"."""
    px4 = _px4()
    client = _Client(px4)
    as_float = float(np.float32(INT32_MAX))
    replies = client.long(192, -1, 1, 0, NAN, as_float, as_float, NAN)
    assert client.ack(replies, 192) == DENIED
    nan_bits = mavlink2.MAVLink_command_int_message(
        1, 1, 0, 192, 0, 0, -1, 1, 0, NAN, 0x7FF80000, 0x7FF80000, NAN
    )
    assert client.ack(client.send(nan_bits), 192) == DENIED
    pause = mavlink2.MAVLink_command_int_message(
        1, 1, 5, 192, 0, 0, -1, 1, 0, NAN, INT32_MAX, INT32_MAX, NAN
    )
    assert client.ack(client.send(pause), 192) == ACCEPTED
    np.testing.assert_allclose(px4.setpoint(10.0)[0], [0.0, 0.0, -1.5])  # pause: stays


# ----------------------------------------------------------------------- arming and modes
def test_arm_disarm_as_px4_v1_13() -> None:
    px4 = _px4(armed=True, landed=False)
    client = _Client(px4)
    assert client.ack(client.long(400, 0.0, 0.0), 400) == TEMPORARILY_REJECTED  # in the air
    assert client.ack(client.long(400, 0.0, NAN), 400) == TEMPORARILY_REJECTED  # NaN: not forced
    assert client.ack(client.long(400, 0.0, 21196.0), 400) == ACCEPTED  # forced
    assert not px4.armed
    assert client.ack(client.long(400, 0.6), 400) == ACCEPTED  # lroundf(0.6) = 1: arm
    assert client.ack(client.long(400, 2.0), 400) == DENIED  # neither 0 nor 1
    replies = client.long(400, math.inf)
    assert client.ack(replies, 400) == DENIED
    assert [m.text for m in replies if m.get_type() == "STATUSTEXT"] == [
        "Unsupported ARM_DISARM param: inf"
    ]


def test_legacy_set_mode_is_answered_as_do_set_mode() -> None:
    """MAVProxy and older ground stations send SET_MODE (11): PX4's receiver makes it a
    DO_SET_MODE, and the commander's COMMAND_ACK (command 176) goes back to the sender."""
    px4 = _px4()
    client = _Client(px4)
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    replies = client.send(mavlink2.MAVLink_set_mode_message(1, base, LAND))
    assert client.ack(replies, 176) == ACCEPTED and px4.mode is FlightMode.AUTO_LAND
    replies = client.send(mavlink2.MAVLink_set_mode_message(1, base, 3 << 16))
    assert client.ack(replies, 176) == ACCEPTED and px4.mode is FlightMode.POSCTL
    replies = client.send(mavlink2.MAVLink_set_mode_message(1, base, 1 << 16))  # MANUAL
    assert client.ack(replies, 176) == DENIED and px4.mode is FlightMode.POSCTL
    replies = client.send(mavlink2.MAVLink_set_mode_message(1, base, (4 << 16) | (4 << 24)))
    assert client.ack(replies, 176) == TEMPORARILY_REJECTED  # AUTO_MISSION: no mission
    assert client.send(mavlink2.MAVLink_set_mode_message(7, base, LAND)) == []  # not for us


def test_pymavlink_px4_mode_map_is_understood() -> None:
    """``mavutil.mavfile.set_mode_px4`` (MAVProxy's ``mode``) sends DO_SET_MODE with the
    (base, main, sub) of pymavlink's PX4 map."""
    px4 = _px4()
    client = _Client(px4)
    flown = {
        "LOITER": FlightMode.AUTO_LOITER, "RTL": FlightMode.AUTO_RTL, "LAND": FlightMode.AUTO_LAND,
        "TAKEOFF": FlightMode.AUTO_TAKEOFF, "POSCTL": FlightMode.POSCTL,
    }  # fmt: skip
    for name, (base, main, sub) in mavutil.px4_map.items():
        result = client.ack(client.long(176, base, main, sub, 0, 0, 0, 0), 176)
        if name in flown:
            assert result == ACCEPTED and px4.mode is flown[name], name
        elif name == "OFFBOARD":
            assert result == TEMPORARILY_REJECTED  # no setpoint stream
        elif name == "MISSION":
            assert result == TEMPORARILY_REJECTED
        else:
            assert result == DENIED, name


# ----------------------------------------------------------------------- flights
def test_takeoff_hover_land_sequence_with_landed_states() -> None:
    """MAVSDK's takeoff: NAV_TAKEOFF (all NaN) accepted while disarmed, the climb starts on
    arming, AUTO_LOITER at MIS_TAKEOFF_ALT; NAV_LAND, touchdown, disarm. EXTENDED_SYS_STATE
    (asked for at 10 Hz, as MAVSDK's set_rate_landed_state does) goes ON_GROUND → TAKEOFF →
    IN_AIR → LANDING → ON_GROUND and the HEARTBEAT modes follow."""
    sim = _gcs_sim(airborne=False)
    gcs = _Gcs(sim)
    gcs.long(511, 245, 1e5)
    gcs.run(0.5)
    gcs.long(22)
    assert gcs.last_ack(22) == ACCEPTED and not sim.px4.armed
    gcs.run(1.0)
    assert sim.plant.on_ground and sim.px4.mode is FlightMode.AUTO_TAKEOFF
    gcs.long(400, 1.0)
    assert gcs.last_ack(400) == ACCEPTED
    gcs.run(5.0)
    assert sim.px4.mode is FlightMode.AUTO_LOITER
    assert sim.plant.state[2] == pytest.approx(-2.5, abs=0.05)
    gcs.long(21)
    assert gcs.last_ack(21) == ACCEPTED
    gcs.run(9.0)
    assert sim.plant.on_ground and not sim.px4.armed
    states = [m.landed_state for m in gcs.of("EXTENDED_SYS_STATE")]
    transitions = [s for k, s in enumerate(states) if k == 0 or s != states[k - 1]]
    assert transitions == [
        mavlink2.MAV_LANDED_STATE_ON_GROUND,
        mavlink2.MAV_LANDED_STATE_TAKEOFF,
        mavlink2.MAV_LANDED_STATE_IN_AIR,
        mavlink2.MAV_LANDED_STATE_LANDING,
        mavlink2.MAV_LANDED_STATE_ON_GROUND,
    ]
    assert all(
        m.vtol_state == mavlink2.MAV_VTOL_STATE_UNDEFINED for m in gcs.of("EXTENDED_SYS_STATE")
    )
    modes = [m.custom_mode for m in gcs.of("HEARTBEAT")]
    modes = [c for k, c in enumerate(modes) if k == 0 or c != modes[k - 1]]
    assert modes == [LOITER, TAKEOFF, LOITER, LAND]
    texts = [m.text for m in gcs.of("STATUSTEXT")]
    assert "Using minimum takeoff altitude: 2.50 m" in texts
    assert "Landing at current position" in texts and "Disarmed by landing" in texts


def test_takeoff_altitude_param7_and_already_higher() -> None:
    px4 = _px4(armed=True, landed=False, z=-1.5)
    client = _Client(px4)
    home_alt = px4.origin.alt_m  # home on the ground at the origin
    assert client.ack(client.long(22, 0, 0, 0, NAN, NAN, NAN, home_alt + 4.0), 22) == ACCEPTED
    leg = px4.hold.leg
    assert leg is not None and leg.goal_ned_m[2] == pytest.approx(-4.0)
    replies = client.long(22, 0, 0, 0, NAN, NAN, NAN, home_alt + 1.0)  # below 2.5 m: raised
    assert "Using minimum takeoff altitude: 2.50 m" in [
        m.text for m in replies if m.get_type() == "STATUSTEXT"
    ]
    assert px4.hold.leg is not None and px4.hold.leg.goal_ned_m[2] == pytest.approx(-2.5)
    px4.observe(np.array([0.0, 0.0, -6.0]), 0.0)
    replies = client.long(22)
    assert "Already higher than takeoff altitude" in [
        m.text for m in replies if m.get_type() == "STATUSTEXT"
    ]
    assert px4.hold.leg is not None and px4.hold.leg.goal_ned_m[2] == pytest.approx(-6.0)


def test_reposition_like_mavsdk_goto_then_rtl_home_and_land() -> None:
    """MAVSDK's goto_location: DO_REPOSITION as COMMAND_INT, frame GLOBAL_INT, param2 =
    CHANGE_MODE, altitude AMSL; then NAV_RETURN_TO_LAUNCH: back to home at the same height,
    land, disarm. A second RTL while returning is TEMPORARILY_REJECTED, as PX4 does."""
    sim = _gcs_sim(airborne=True)
    gcs = _Gcs(sim)
    origin = sim.px4.origin
    lat, lon, alt = origin.global_from_ned(np.array([2.0, -1.0, -2.0]))
    goto = mavlink2.MAVLink_command_int_message(
        1, 1, mavlink2.MAV_FRAME_GLOBAL_INT, 192, 0, 0, -1.0, 1.0, 0.0, math.radians(30),
        round(lat * 1e7), round(lon * 1e7), alt,
    )  # fmt: skip
    gcs.send(goto)
    assert gcs.last_ack(192) == ACCEPTED and sim.px4.mode is FlightMode.AUTO_LOITER
    gcs.run(12.0)
    np.testing.assert_allclose(sim.plant.state[0:3], [2.0, -1.0, -2.0], atol=0.05)
    assert sim.plant.state[8] == pytest.approx(math.radians(30), abs=0.02)
    gcs.long(20)
    assert gcs.last_ack(20) == ACCEPTED and sim.px4.mode is FlightMode.AUTO_RTL
    gcs.long(20)
    assert gcs.last_ack(20) == TEMPORARILY_REJECTED
    gcs.run(6.0)
    assert np.hypot(*sim.plant.state[0:2]) < 0.2 and sim.plant.state[2] < -1.5
    gcs.run(10.0)
    assert sim.plant.on_ground and not sim.px4.armed and sim.px4.mode is FlightMode.AUTO_RTL
    assert np.hypot(*sim.plant.state[0:2]) < 0.05
    texts = [m.text for m in gcs.of("STATUSTEXT")]
    assert "Returning to launch" in texts and "Return to launch denied" in texts


def test_reposition_and_loiter_rules() -> None:
    px4 = _px4(armed=False, landed=True, z=0.0)
    client = _Client(px4)
    lat, lon, alt = px4.origin.global_from_ned(np.array([5.0, 0.0, -2.0]))
    assert client.ack(client.long(192, -1, 1, 0, NAN, lat, lon, alt), 192) == ACCEPTED
    assert px4.mode is FlightMode.AUTO_LOITER and px4.hold.leg is None  # disarmed: no move
    assert client.ack(client.long(192, -1, 1, 0, NAN, 91.0, lon, alt), 192) == DENIED
    assert client.ack(client.long(192, -1, 1, 0, NAN, lat, 1e38, alt), 192) == DENIED
    px4 = _px4(armed=True)
    client = _Client(px4)
    px4.mode = FlightMode.POSCTL
    assert client.ack(client.long(192, -1, 0, 0, NAN, lat, lon, alt), 192) == ACCEPTED
    assert px4.mode is FlightMode.POSCTL and px4.hold.leg is None  # no CHANGE_MODE flag
    assert client.ack(client.long(17, 0, 0, 0, NAN, lat, lon, NAN), 17) == ACCEPTED
    assert px4.mode is FlightMode.AUTO_LOITER
    leg = px4.hold.leg
    assert leg is not None
    # COMMAND_LONG carries latitude and longitude as float32: ±0.4 m here (hence COMMAND_INT)
    np.testing.assert_allclose(leg.goal_ned_m, [5.0, 0.0, -1.5], atol=0.4)
    distance = float(np.hypot(*leg.goal_ned_m[:2]))
    assert leg.duration_s == pytest.approx(1.5 * distance / 0.5)  # xy_cruise 0.5 m/s at the peak
    assert client.ack(client.long(192, 3.0, 1, 0, NAN, lat, lon, NAN, now_s=1.0), 192) == ACCEPTED
    leg = px4.hold.leg
    assert leg is not None and leg.duration_s < 1.5 * 5.0 / 0.99  # param1 speed, ≤ 1 m/s


# ----------------------------------------------------------------------- streams on request
def test_autopilot_version_on_request_message_and_520() -> None:
    """MAVSDK's info plugin asks with REQUEST_MESSAGE(148), older clients with 520."""
    sim = _gcs_sim(airborne=True)
    gcs = _Gcs(sim)
    gcs.long(512, 148)
    assert gcs.last_ack(512) == ACCEPTED
    gcs.run(0.004)
    gcs.long(520, 1)
    assert gcs.last_ack(520) == ACCEPTED
    gcs.run(0.004)
    versions = gcs.of("AUTOPILOT_VERSION")
    assert len(versions) == 2
    v = versions[0]
    version = v.flight_sw_version
    assert (version >> 24, (version >> 16) & 255, (version >> 8) & 255) == (1, 13, 3)
    assert version & 255 == mavlink2.FIRMWARE_VERSION_TYPE_OFFICIAL
    caps = v.capabilities
    for bit in (
        mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
        mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
        mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
    ):
        assert caps & bit, bit
    assert not caps & mavlink2.MAV_PROTOCOL_CAPABILITY_FTP  # our FTP only says NAK
    assert not caps & mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert v.uid != 0 and any(v.uid2)
    assert v.get_srcSystem() == 1 and v.get_srcComponent() == 1


def test_request_message_and_intervals_for_every_message() -> None:
    """Everything the SITL can send can be requested once and given any rate."""
    from sitl.streams import STREAM_IDS

    sim = _gcs_sim(airborne=True)
    gcs = _Gcs(sim)
    gcs.run(0.1)
    for name, msg_id in STREAM_IDS.items():
        before = len(gcs.of(name))
        gcs.long(512, msg_id)
        assert gcs.last_ack(512) == ACCEPTED
        gcs.run(0.002)
        assert len(gcs.of(name)) >= before + 1, name
    gcs.long(512, 12345)
    assert gcs.last_ack(512) == DENIED
    for name, msg_id in STREAM_IDS.items():
        gcs.long(511, msg_id, 50_000)  # 20 Hz
        assert gcs.last_ack(511) == (FAILED if name == "HEARTBEAT" else ACCEPTED), name
    gcs.received.clear()
    gcs.run(2.0)
    for name in STREAM_IDS:
        count = len(gcs.of(name))
        expected = 2 if name == "HEARTBEAT" else 40
        assert abs(count - expected) <= 1, (name, count)
    gcs.long(510, 331)
    interval = gcs.of("MESSAGE_INTERVAL")[-1]
    assert (interval.message_id, interval.interval_us) == (331, 50_000)
    assert gcs.last_ack(510) == ACCEPTED
    gcs.long(511, 331, -1)
    gcs.long(512, 244, 331)  # REQUEST_MESSAGE(MESSAGE_INTERVAL) for ODOMETRY
    assert gcs.of("MESSAGE_INTERVAL")[-1].interval_us == -1
    gcs.long(511, 331, 0)  # default again
    gcs.long(510, 331)
    assert gcs.of("MESSAGE_INTERVAL")[-1].interval_us == round(1e6 / 30)
    gcs.long(510, 12345)
    assert gcs.of("MESSAGE_INTERVAL")[-1].interval_us == 0  # not a message the SITL has


def test_home_position_on_change_and_on_request() -> None:
    sim = _gcs_sim(airborne=False)
    gcs = _Gcs(sim)
    gcs.long(511, mavlink2.MAVLINK_MSG_ID_HOME_POSITION, -1)  # stream off: only the events
    gcs.received.clear()  # the t = 0 burst had one
    gcs.run(1.0)
    assert gcs.of("HOME_POSITION") == []
    gcs.long(410)
    assert gcs.last_ack(410) == ACCEPTED
    gcs.run(0.002)
    assert len(gcs.of("HOME_POSITION")) == 1
    sim.plant.state[0:2] = [0.3, 0.4]  # pushed on the ground before arming
    gcs.run(0.1)
    gcs.long(400, 1.0)
    gcs.run(0.002)
    homes = gcs.of("HOME_POSITION")
    assert len(homes) == 2  # sent when arming moved home
    home = homes[-1]
    assert (home.x, home.y) == pytest.approx((0.3, 0.4), abs=0.01)
    lat, lon, alt = sim.px4.origin.global_from_ned(np.array([home.x, home.y, home.z]))
    assert (home.latitude, home.longitude) == (round(lat * 1e7), round(lon * 1e7))
    assert home.altitude == pytest.approx(alt * 1e3, abs=1)


# ----------------------------------------------------------------------- mission and FTP
def test_missions_answered_as_a_px4_without_a_mission() -> None:
    """What QGroundControl and MAVProxy ask at connect (mission, fence, rally), what an upload,
    a clear, a set-current and a download of an item get."""
    px4 = _px4()
    client = _Client(px4)
    for mission_type in (0, 1, 2):
        (count,) = client.send(mavlink2.MAVLink_mission_request_list_message(1, 1, mission_type))
        assert count.get_type() == "MISSION_COUNT"
        assert (count.count, count.mission_type) == (0, mission_type)
        assert (count.target_system, count.target_component) == GCS
    (ack,) = client.send(mavlink2.MAVLink_mission_request_list_message(1, 1, 255))
    assert (ack.type, ack.mission_type) == (mavlink2.MAV_MISSION_UNSUPPORTED, 255)
    (ack,) = client.send(mavlink2.MAVLink_mission_count_message(1, 1, 0, 0))
    assert ack.get_type() == "MISSION_ACK" and ack.type == mavlink2.MAV_MISSION_ACCEPTED
    replies = client.send(mavlink2.MAVLink_mission_count_message(1, 190, 3, 1))
    (ack,) = [m for m in replies if m.get_type() == "MISSION_ACK"]
    assert (ack.type, ack.mission_type) == (mavlink2.MAV_MISSION_DENIED, 1)
    (ack,) = client.send(mavlink2.MAVLink_mission_clear_all_message(1, 1, 255))
    assert (ack.type, ack.mission_type) == (mavlink2.MAV_MISSION_ACCEPTED, 255)
    (current,) = client.send(mavlink2.MAVLink_mission_set_current_message(1, 1, 0))
    assert current.get_type() == "MISSION_CURRENT" and current.seq == 0
    assert current.mission_state == mavlink2.MISSION_STATE_NO_MISSION
    (ack,) = client.send(mavlink2.MAVLink_mission_request_int_message(1, 1, 0, 0))
    assert ack.type == mavlink2.MAV_MISSION_INVALID_SEQUENCE
    assert client.send(mavlink2.MAVLink_mission_request_list_message(9, 1, 0)) == []
    assert px4.stats.mission_requests == 9


def _ftp_request(seq: int, opcode: int, data: bytes = b"", session: int = 0) -> list[int]:
    header = struct.pack("<HBBBBBBI", seq, session, opcode, len(data), 0, 0, 0, 0)
    return list((header + data).ljust(251, b"\0"))


@pytest.mark.parametrize(
    ("opcode", "data", "reply_opcode", "error"),
    [
        (3, b"/\0", 129, 10),  # ListDirectory "/": FileNotFound (MAVSDK list_directory)
        (4, b"@PARAM/param.pck\0", 129, 10),  # OpenFileRO (QGC's parameter cache)
        (4, b"/fs/microsd/etc/extras.txt\0", 129, 10),
        (5, b"", 129, 4),  # ReadFile without a session: InvalidSession
        (15, b"", 129, 4),  # BurstReadFile
        (6, b"/x\0", 129, 10),  # CreateFile
        (14, b"/x\0", 129, 10),  # CalcFileCRC32
        (99, b"", 129, 7),  # unknown opcode: UnknownCommand
        (1, b"", 128, None),  # TerminateSession: ACK
        (2, b"", 128, None),  # ResetSessions: ACK
        (0, b"", 128, None),  # None: ACK
    ],
)
def test_ftp_answers_nak_so_clients_give_up_at_once(
    opcode: int, data: bytes, reply_opcode: int, error: int | None
) -> None:
    px4 = _px4()
    client = _Client(px4)
    (reply,) = client.send(
        mavlink2.MAVLink_file_transfer_protocol_message(0, 1, 1, _ftp_request(41, opcode, data, 3))
    )
    assert reply.get_type() == "FILE_TRANSFER_PROTOCOL"
    assert (reply.target_network, reply.target_system, reply.target_component) == (0, *GCS)
    payload = bytes(reply.payload)
    seq, session, op, size, req_opcode = struct.unpack_from("<HBBBB", payload)
    assert (seq, session, op, req_opcode) == (42, 3, reply_opcode, opcode)
    if error is None:
        assert size == 0
    else:
        assert (size, payload[12]) == (1, error)


def test_ftp_for_another_system_is_ignored() -> None:
    px4 = _px4()
    client = _Client(px4)
    msg = mavlink2.MAVLink_file_transfer_protocol_message(0, 2, 1, _ftp_request(1, 3, b"/\0"))
    assert client.send(msg) == [] and px4.stats.ftp_requests == 0


# ----------------------------------------------------------------------- guidance
def test_geo_origin_round_trip_and_scale() -> None:
    origin = GeoOrigin(47.397742, 8.545594, 488.0)
    ned = np.array([12.5, -30.25, -4.0])
    lat, lon, alt = origin.global_from_ned(ned)
    np.testing.assert_allclose(origin.ned_from_global(lat, lon, alt), ned, atol=1e-9)
    assert alt == pytest.approx(492.0)
    one_degree_north = origin.ned_from_global(48.397742, 8.545594, 488.0)
    assert one_degree_north[0] == pytest.approx(111_194.9, abs=0.1)  # R · π / 180


def test_leg_profile_speed_limits_and_ends() -> None:
    start, goal = np.array([0.0, 0.0, -1.0]), np.array([3.0, 4.0, -3.0])
    leg = Leg.between(start, goal, 2.0, xy_speed_m_s=0.5, up_speed_m_s=1.5, down_speed_m_s=1.0)
    assert leg.duration_s == pytest.approx(1.5 * 5.0 / 0.5)
    times = np.linspace(2.0, leg.end_s, 2001)
    velocities = np.array([leg.at(t)[1] for t in times])
    assert np.max(np.hypot(velocities[:, 0], velocities[:, 1])) == pytest.approx(0.5, rel=1e-4)
    np.testing.assert_allclose(leg.at(2.0)[0], start)
    np.testing.assert_allclose(leg.at(leg.end_s + 1.0)[0], goal)
    np.testing.assert_allclose(leg.at(1.0)[1], 0.0)
    mid = leg.at(2.0 + leg.duration_s / 2)
    np.testing.assert_allclose(mid[0], 0.5 * (start + goal))
    np.testing.assert_allclose(mid[2], 0.0, atol=1e-12)  # no acceleration half-way
    # velocity is the derivative of position
    h = 1e-6
    t = 3.0
    np.testing.assert_allclose(
        (leg.at(t + h)[0] - leg.at(t - h)[0]) / (2 * h), leg.at(t)[1], atol=1e-6
    )


def test_hold_feedforward_tracks_a_moving_reference() -> None:
    """At the default 0.5 m/s the hold stays within 10 cm of a leg (without the feedforward
    it trails by more than half a metre); holding still the feedforward is exactly zero."""
    hold = HoldController(MODEL)
    cfg = SitlConfig()
    x0 = np.zeros(12)
    x0[0:3] = [0.0, 0.0, -2.0]
    plant = Plant(MODEL, cfg.actuators, ground_z_ned_m=0.0, state=x0)
    leg = Leg.between(
        x0[0:3], np.array([4.0, 2.0, -2.5]), 0.0,
        xy_speed_m_s=0.5, up_speed_m_s=1.5, down_speed_m_s=1.0,
    )  # fmt: skip
    worst = 0.0
    for k in range(round((leg.duration_s + 2.0) / 0.002)):
        t = k * 0.002
        if k % 5 == 0:
            ref, vel, acc = leg.at(t)
            plant.command(*hold.actuators(plant.state, ref, vel, 0.0, acc))
        plant.step(0.002)
        worst = max(worst, float(np.linalg.norm(plant.state[0:3] - leg.at(t + 0.002)[0])))
    assert worst < 0.1
    np.testing.assert_allclose(plant.state[0:3], [4.0, 2.0, -2.5], atol=0.01)
    still = hold.thrust_vectors(x0, x0[0:3], np.zeros(3), 0.0)
    assert np.array_equal(still, hold.thrust_vectors(x0, x0[0:3], np.zeros(3), 0.0, np.zeros(3)))


# ----------------------------------------------------------------------- over the pty
@pytest.fixture
def sitl(tmp_path: Path) -> Iterator[SitlProcess]:
    proc = SitlProcess(tmp_path / "ttySITL", "--start", "ground")
    yield proc
    proc.kill()


def test_what_crashed_ihmpc_sitl_is_answered_over_the_pty(sitl: SitlProcess) -> None:
    """The commands of issue 12 sent by a pymavlink client over the real pty: ACKs come back
    and the process (and its pty) stay."""
    conn = mavutil.mavlink_connection(
        str(sitl.link), baud=921600, source_system=255, source_component=190
    )
    assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
    mav = conn.mav
    sent = [400, 511, 511, 512]
    mav.command_long_send(1, 1, 400, 0, 0.0, NAN, NAN, NAN, NAN, NAN, NAN)
    mav.command_long_send(1, 1, 511, 0, NAN, 1e5, NAN, NAN, NAN, NAN, NAN)
    mav.command_long_send(1, 1, 511, 0, math.inf, 1e5, NAN, NAN, NAN, NAN, NAN)
    mav.command_long_send(1, 1, 512, 0, NAN, NAN, NAN, NAN, NAN, NAN, NAN)
    mav.command_int_send(1, 1, 0, 400, 0, 0, NAN, NAN, NAN, NAN, INT32_MAX, INT32_MAX, NAN)
    mav.command_long_send(1, 1, 512, 0, 148, NAN, NAN, NAN, NAN, NAN, NAN)
    sent += [400, 512]
    acks: list[int] = []
    version = None
    deadline = time.monotonic() + 5
    while (len(acks) < len(sent) or version is None) and time.monotonic() < deadline:
        msg = conn.recv_match(type=["COMMAND_ACK", "AUTOPILOT_VERSION"], blocking=True, timeout=0.5)
        if msg is None:
            continue
        if msg.get_type() == "COMMAND_ACK":
            acks.append(msg.command)
        else:
            version = msg
    assert acks == sent
    assert version is not None and version.flight_sw_version >> 16 == 0x010D
    assert sitl.alive()
    conn.close()
