"""sitl.telemetry and sitl.streams: what the emulated PX4 streams, at which rates, in which
fields; the link budget at the default rates; bytes that repeat run for run."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mpc.models.flying_platform import FlyingPlatform
from sitl.codec import MavlinkCodec
from sitl.config import DEFAULT_STREAM_RATES_HZ, SitlConfig
from sitl.scenarios import get_scenario
from sitl.sim import Simulation, StartCondition
from sitl.streams import STREAM_IDS, StreamScheduler
from sitl.telemetry import SITL_EPOCH_UNIX_US, BatteryModel

MODEL = FlyingPlatform()
NAN = math.nan


def _sim(*, airborne: bool = True, seed: int = 2) -> Simulation:
    return Simulation(
        model=MODEL,
        config=SitlConfig(),
        scenario=get_scenario("hover"),
        seed=seed,
        start=StartCondition(airborne=airborne),
        lockstep=True,
        log=None,
    )


Received = list[tuple[float, mavlink2.MAVLink_message]]


def _run(sim: Simulation, seconds: float, rx: MavlinkCodec) -> Received:
    out: Received = []
    for _ in range(round(seconds / sim.dt_s)):
        sim.step_physics()
        data, _ = sim.pop_tx(sim.time_s)
        out += [(sim.time_s, m) for m in rx.parse(data)]
    return out


def _of(received: Received, kind: str) -> list[mavlink2.MAVLink_message]:
    return [m for _, m in received if m.get_type() == kind]


def _send(sim: Simulation, msg: mavlink2.MAVLink_message) -> None:
    sim.receive(MavlinkCodec(255, 190).pack(msg))
    sim.process()


def test_default_streams_and_rates() -> None:
    """PX4's onboard streams plus what ground stations need, at the configured rates."""
    sim = _sim()
    received = _run(sim, 4.0, MavlinkCodec(255, 190))
    counts: dict[str, int] = {}
    for _, m in received:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    for name, rate in DEFAULT_STREAM_RATES_HZ.items():
        assert abs(counts.get(name, 0) - rate * 4.0) <= 1, (name, counts.get(name))
    assert DEFAULT_STREAM_RATES_HZ["EXTENDED_SYS_STATE"] == 1.0
    assert DEFAULT_STREAM_RATES_HZ["VFR_HUD"] == 4.0
    assert DEFAULT_STREAM_RATES_HZ["AUTOPILOT_VERSION"] == 0.0  # on request only


def test_link_budget_at_default_rates_and_with_the_daemons_100_hz() -> None:
    """921600 baud is 92 160 B/s: the defaults use under a third of it, and the daemon's
    100 Hz ODOMETRY and ATTITUDE_QUATERNION on top stay under 60 %, with nothing dropped."""
    sim = _sim()
    _run(sim, 2.0, MavlinkCodec(255, 190))
    bytes_per_s = sim.link_stats.tx_bytes / sim.time_s
    print(f"default streams: {bytes_per_s:.0f} B/s")
    assert bytes_per_s < 0.33 * 92_160
    for msg_id in (331, 31):
        _send(sim, mavlink2.MAVLink_command_long_message(1, 1, 511, 0, msg_id, 1e4, 0, 0, 0, 0, 0))
    before, t0 = sim.link_stats.tx_bytes, sim.time_s
    _run(sim, 2.0, MavlinkCodec(255, 190))
    bytes_per_s = (sim.link_stats.tx_bytes - before) / (sim.time_s - t0)
    print(f"with 100 Hz ODOMETRY and ATTITUDE_QUATERNION: {bytes_per_s:.0f} B/s")
    assert bytes_per_s < 0.6 * 92_160
    assert sim.link_stats.tx_dropped_frames == 0


def test_status_messages_say_armable_landed_healthy() -> None:
    sim = _sim(airborne=False)
    received = _run(sim, 1.01, MavlinkCodec(255, 190))
    status = _of(received, "SYS_STATUS")[-1]
    prearm = mavlink2.MAV_SYS_STATUS_PREARM_CHECK
    for field in ("present", "enabled", "health"):
        assert getattr(status, f"onboard_control_sensors_{field}") & prearm, field
    vision = mavlink2.MAV_SYS_STATUS_SENSOR_VISION_POSITION  # MAVSDK: local position ok
    assert status.onboard_control_sensors_health & vision
    assert not status.onboard_control_sensors_present & mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    assert 40_000 < status.voltage_battery < 51_000 and status.battery_remaining == 100
    state = _of(received, "EXTENDED_SYS_STATE")[-1]
    assert state.landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND
    estimator = _of(received, "ESTIMATOR_STATUS")[-1]
    for flag in (
        mavlink2.ESTIMATOR_ATTITUDE,
        mavlink2.ESTIMATOR_VELOCITY_HORIZ,
        mavlink2.ESTIMATOR_VELOCITY_VERT,
        mavlink2.ESTIMATOR_POS_HORIZ_REL,
        mavlink2.ESTIMATOR_POS_HORIZ_ABS,
        mavlink2.ESTIMATOR_POS_VERT_ABS,
    ):
        assert estimator.flags & flag, flag
    assert not estimator.flags & (mavlink2.ESTIMATOR_GPS_GLITCH | mavlink2.ESTIMATOR_ACCEL_ERROR)
    airborne = _run(_sim(airborne=True), 1.01, MavlinkCodec(255, 190))
    assert _of(airborne, "EXTENDED_SYS_STATE")[-1].landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR


def test_system_time_is_a_fixed_epoch_plus_sim_time() -> None:
    sim = _sim()
    received = _run(sim, 2.01, MavlinkCodec(255, 190))
    times = _of(received, "SYSTEM_TIME")
    assert [m.time_boot_ms for m in times] == [0, 1000, 2000]  # stamped when generated
    assert [m.time_unix_usec - SITL_EPOCH_UNIX_US for m in times] == [0, 1_000_000, 2_000_000]


def test_global_position_and_vfr_hud_agree_with_the_local_position() -> None:
    sim = _sim()
    received = _run(sim, 1.0, MavlinkCodec(255, 190))
    origin = sim.px4.origin
    local = _of(received, "LOCAL_POSITION_NED")[-1]
    glob = _of(received, "GLOBAL_POSITION_INT")[-1]
    north_east_down = origin.ned_from_global(glob.lat * 1e-7, glob.lon * 1e-7, glob.alt * 1e-3)
    np.testing.assert_allclose(north_east_down, [local.x, local.y, local.z], atol=0.02)
    assert glob.relative_alt == pytest.approx(1500, abs=20)  # 1.5 m above home on the ground
    hud = _of(received, "VFR_HUD")[-1]
    assert hud.alt == pytest.approx(origin.alt_m + 1.5, abs=0.02)
    assert 50 <= hud.throttle <= 80  # hover: 26 of 40 N a fan
    assert hud.groundspeed < 0.1


def test_battery_status_as_mavsdk_reads_it_and_drains_while_flying() -> None:
    sim = _sim()
    received = _run(sim, 3.01, MavlinkCodec(255, 190))
    first, last = _of(received, "BATTERY_STATUS")[0], _of(received, "BATTERY_STATUS")[-1]
    volts = sum(v for v in last.voltages if v != 65535) + sum(v for v in last.voltages_ext if v > 1)
    assert 45_000 < volts < 51_000  # 12S
    assert last.current_battery > 4000  # > 40 A hovering (cA)
    assert last.current_consumed > first.current_consumed >= 0
    assert last.charge_state == mavlink2.MAV_BATTERY_CHARGE_STATE_OK
    battery = BatteryModel(hover_thrust_n=MODEL.hover_thrust_n)
    for _ in range(500):
        battery.step(0.002, np.zeros(3), armed=False)
    assert battery.current_a == pytest.approx(0.5)  # avionics only when disarmed


def test_messages_pack_however_far_the_vehicle_went() -> None:
    """Clamped integer fields: a vehicle sent (by a client) thousands of km away, or a NaN in
    the estimate, still gives messages that pack."""
    from sitl.telemetry import build_message

    sim = _sim()
    ctx = sim._context(0.0)  # the sim's own context, then moved far away
    far = sim.estimate.__class__(**{**sim.estimate.__dict__})
    far.position_ned_m[:] = [4e7, -9e7, -1e6]
    far.velocity_ned_m_s[:] = [1e6, NAN, -1e6]
    codec = MavlinkCodec(1, 1)
    for name in STREAM_IDS:
        codec.pack(build_message(name, far, ctx, sim.config.sensors))


def test_stream_scheduler_knows_every_message() -> None:
    streams = StreamScheduler({"ODOMETRY": 30.0})
    assert math.isinf(streams.interval_s("VFR_HUD"))  # not listed: off until asked for
    assert streams.set_interval(74, 250_000, 0.0)  # VFR_HUD at 4 Hz
    assert streams.interval_us(74) == 250_000
    assert not streams.set_interval(0, 1e5, 0.0)  # HEARTBEAT: PX4 refuses
    assert not streams.set_interval(12345, 1e5, 0.0)
    assert streams.set_interval(331, NAN, 0.0) and streams.interval_s("ODOMETRY") == 1 / 30
    assert streams.set_interval(331, math.inf, 0.0) and streams.interval_us(331) == -1
    assert streams.set_interval(331, 1e38, 0.0) and streams.interval_us(331) == 2**31 - 1
    assert streams.set_interval(331, 1.0, 0.0) and streams.interval_s("ODOMETRY") == 1e-3
    assert streams.interval_us(12345) == 0


def test_the_byte_stream_repeats_run_for_run() -> None:
    """Same seed, same commands: the same bytes (lockstep needs it; SYSTEM_TIME included)."""

    def run() -> bytes:
        sim = _sim(airborne=False, seed=9)
        out = bytearray()
        for step in range(1500):
            if step == 100:
                _send(sim, mavlink2.MAVLink_command_long_message(1, 1, 22, 0, *[NAN] * 7))
            if step == 200:
                _send(sim, mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, *[NAN] * 6))
            if step == 300:
                _send(sim, mavlink2.MAVLink_command_long_message(1, 1, 512, 0, 148, *[NAN] * 6))
            sim.step_physics()
            data, _ = sim.pop_tx(sim.time_s)
            out += data
        return bytes(out)

    assert run() == run()
