"""The MAVLink role over an in-memory link with injected clocks and sleep.

A fake autopilot (and a ground station) built with pymavlink feeds frames into
``role.feed``; whatever the role writes is decoded back with pymavlink's ``parse_buffer``.
No pty, no thread; time moves only when a test moves it, so the asserts are on counts,
orders and values. The only real waits are the COMMAND_ACK timeouts of the two retry
tests (10 ms each, nothing asserted on their duration).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable, Coroutine
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common

from daemon.config import MavlinkConfig, OffboardConfig
from daemon.core import POSITION_TARGET_YAW_IGNORE
from daemon.mavlink_role import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_TYPE_ONBOARD_CONTROLLER,
    PX4_MAIN_MODE_OFFBOARD,
    MavlinkRole,
)
from daemon.memlink import MemoryLink
from daemon.state import MAV_FRAME_LOCAL_NED, MSG_ODOMETRY, StateEstimator

AUTOPILOT = (1, 1)
US = (1, 191)
GCS = (255, 190)
ARMED = 128 | 1  # MAV_MODE_FLAG_SAFETY_ARMED | CUSTOM_MODE_ENABLED
Loop = Callable[[], Coroutine[Any, Any, None]]


class Peer:
    """Another MAVLink system on the link (its own sequence numbers)."""

    def __init__(self, ids: tuple[int, int]) -> None:
        self.mav = common.MAVLink(None, srcSystem=ids[0], srcComponent=ids[1])

    def frame(self, msg: Any) -> bytes:
        out = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return out

    def heartbeat(self, *, base_mode: int = 1, main_mode: int = 0, mav_type: int = 2) -> bytes:
        return self.frame(self.mav.heartbeat_encode(mav_type, 12, base_mode, main_mode << 16, 4))

    def odometry(self, time_usec: int, x: float = 0.5) -> bytes:
        nan21 = [math.nan] * 21
        return self.frame(
            self.mav.odometry_encode(
                time_usec, 1, 12, x, 0.2, -1.5, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, nan21, nan21
            )
        )

    def position_target(
        self, target: tuple[int, int], type_mask: int, xyz: tuple[float, float, float], yaw: float
    ) -> bytes:
        return self.frame(
            self.mav.set_position_target_local_ned_encode(
                0, *target, MAV_FRAME_LOCAL_NED, type_mask, *xyz, 0, 0, 0, 0, 0, 0, yaw, 0
            )
        )


class Rig:
    """A role wired to a memory link, a fake autopilot, fake clocks and a fake sleep.

    Every frame the role writes is decoded into :attr:`sent` as ``(t_s, msg)``. A
    COMMAND_LONG is answered from :attr:`acks` (command id → results per attempt; None:
    no answer), synchronously, as a fast autopilot would.
    """

    def __init__(
        self,
        *,
        config: MavlinkConfig | None = None,
        offboard: OffboardConfig | None = None,
    ) -> None:
        self.t_s = 100.0
        self.t_ns = 7_000_000_000
        self.unix_s = 1.7e9
        self.healthy = True
        self.active = False
        self.streaming_since_s = math.nan
        self.records: list[tuple[bytes, float]] = []
        self.states: list[float] = []
        self.targets: list[tuple[tuple[float, float, float], float | None, int, int]] = []
        self.sent: list[tuple[float, Any]] = []
        self.acks: dict[int, list[int | None]] = {}
        self.slept: list[float] = []
        #: ``after_ack(command_long, result)``: what the autopilot does once it answered.
        self.after_ack: Callable[[Any, int], None] = lambda m, result: None
        self.autopilot = Peer(AUTOPILOT)
        self.gcs = Peer(GCS)
        self._rx = common.MAVLink(None)
        self._budget = 0
        self._actions: dict[int, Callable[[], None]] = {}
        self._parked: asyncio.Event | None = None
        self.link = MemoryLink(on_write=self._on_write)
        self.role = MavlinkRole(
            config=config or MavlinkConfig(),
            link=self.link,
            link_timeout_s=3.0,
            healthy=lambda now_s: self.healthy,
            record=lambda frame, t: self.records.append((bytes(frame), t)),
            on_state=self.states.append,
            on_position_target=lambda *a: self.targets.append(a),
            offboard=offboard,
            supervisor_active=lambda: self.active,
            streaming_since_s=lambda: self.streaming_since_s,
            clock=lambda: self.t_s,
            clock_ns=lambda: self.t_ns,
            unix_clock=lambda: self.unix_s,
            sleep=self.sleep,
        )
        self.link.on_connection = self.role.on_connection
        self.link.on_written = self.role.frame_written

    # ----------------------------------------------------------------- the peers
    def feed(self, frame: bytes, t_rx_s: float | None = None) -> None:
        self.role.feed(frame, self.t_s if t_rx_s is None else t_rx_s)

    def _on_write(self, frame: bytes) -> None:
        for m in self._rx.parse_buffer(frame) or []:
            self.sent.append((self.t_s, m))
            if m.get_type() == "COMMAND_LONG":
                script = self.acks.get(m.command)
                result = script.pop(0) if script else None
                if result is not None:
                    ap = self.autopilot
                    self.feed(ap.frame(ap.mav.command_ack_encode(m.command, result)))
                    self.after_ack(m, result)

    def of_type(self, name: str) -> list[Any]:
        return [m for _, m in self.sent if m.get_type() == name]

    # ----------------------------------------------------------------- time
    async def sleep(self, delay_s: float) -> None:
        """Advance the clocks by ``delay_s``; run the action for this sleep; park at the end."""
        k = len(self.slept)
        self.slept.append(delay_s)
        self.t_s += delay_s
        self.t_ns += round(delay_s * 1e9)
        if k >= self._budget:
            assert self._parked is not None
            self._parked.set()
            await asyncio.get_running_loop().create_future()  # until cancelled
        action = self._actions.get(k)
        if action is not None:
            action()

    def run_loop(
        self, body: Loop, sleeps: int, actions: dict[int, Callable[[], None]] | None = None
    ) -> None:
        """Run ``body`` through ``sleeps`` sleeps (``actions[k]`` after the k-th), then stop it."""
        self._budget = len(self.slept) + sleeps
        self._actions = actions or {}

        async def main() -> None:
            self._parked = asyncio.Event()
            task = asyncio.create_task(body())
            parked = asyncio.create_task(self._parked.wait())
            done, _ = await asyncio.wait({task, parked}, return_when=asyncio.FIRST_COMPLETED)
            parked.cancel()
            if task in done:
                task.result()
                return
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

        asyncio.run(main())


async def _until(pred: Callable[[], bool], yields: int = 200) -> None:
    """Let other tasks run until ``pred()`` (a bounded number of loop iterations, no clock)."""
    for _ in range(yields):
        if pred():
            return
        await asyncio.sleep(0)
    raise AssertionError("condition not reached")


async def _settle(yields: int = 50) -> None:
    for _ in range(yields):
        await asyncio.sleep(0)


# ===================================================================== link and heartbeat
def test_link_up_and_down_by_heartbeat_timeout() -> None:
    rig = Rig()
    role = rig.role
    assert not role.link_up(100.0)
    rig.feed(rig.autopilot.heartbeat(base_mode=ARMED, main_mode=PX4_MAIN_MODE_OFFBOARD), 100.0)
    assert role.link_up(100.0) and role.link_up(103.0)
    assert not role.link_up(103.001)
    assert role.autopilot_armed and role.autopilot_main_mode == PX4_MAIN_MODE_OFFBOARD
    rig.feed(rig.autopilot.heartbeat(base_mode=1, main_mode=3), 102.0)
    assert role.link_up(105.0) and not role.autopilot_armed and role.autopilot_main_mode == 3
    # The device closing takes the link down at once, and a reopen waits for a heartbeat.
    rig.link.set_connected(False)
    assert not role.link_up(102.0)
    rig.link.set_connected(True)
    assert not role.link_up(102.0) and role.heartbeat_rx_s == -math.inf


def test_own_kind_and_other_systems_heartbeats_are_ignored() -> None:
    rig = Rig()
    onboard = MAV_TYPE_ONBOARD_CONTROLLER
    rig.feed(rig.autopilot.heartbeat(mav_type=onboard, base_mode=ARMED))  # type 18 from 1/1
    rig.feed(Peer(US).heartbeat(mav_type=onboard))  # our own, echoed
    rig.feed(rig.gcs.heartbeat(mav_type=6, base_mode=ARMED))  # a ground station
    assert not rig.role.link_up(rig.t_s)
    assert not rig.role.autopilot_armed and rig.role.autopilot_main_mode == -1
    assert len(rig.records) == 3  # recorded all the same


def test_heartbeat_loop_only_while_connected_and_healthy() -> None:
    rig = Rig()

    def unhealthy() -> None:
        rig.healthy = False

    def healthy_but_closed() -> None:
        rig.healthy = True
        rig.link.set_connected(False)

    rig.run_loop(
        rig.role.heartbeat_loop,
        sleeps=5,
        actions={2: unhealthy, 3: healthy_but_closed, 4: lambda: rig.link.set_connected(True)},
    )
    beats = [(t, m) for t, m in rig.sent if m.get_type() == "HEARTBEAT"]
    assert [t for t, _ in beats] == [101.0, 102.0, 105.0]
    assert rig.slept == [1.0] * 6
    for _, m in beats:
        assert (m.type, m.autopilot, m.system_status) == (18, 8, 4)
        assert (m.get_srcSystem(), m.get_srcComponent()) == US


# ===================================================================== state and streams
def test_state_messages_reach_the_estimator_and_on_state() -> None:
    rig = Rig()
    rig.feed(rig.autopilot.odometry(1_000_000, x=0.5), 100.0)
    rig.feed(rig.gcs.odometry(1_010_000, x=9.0), 100.01)  # not the autopilot: ignored
    rig.feed(rig.autopilot.odometry(1_020_000, x=0.7), 100.02)
    assert rig.states == [100.0, 100.02]
    latest = rig.role.estimator.latest
    assert latest is not None and latest.position_ned_m == pytest.approx((0.7, 0.2, -1.5))
    assert rig.role.estimator.received == {MSG_ODOMETRY: 2}


def test_composite_source_streams_and_state() -> None:
    rig = Rig(config=MavlinkConfig(state_source="composite"))
    assert rig.role.stream_ids() == [31, 32, 105]
    ap = rig.autopilot
    rig.feed(ap.frame(ap.mav.attitude_quaternion_encode(1000, 1, 0, 0, 0, 0.1, 0.2, 0.3)), 100.0)
    assert rig.states == []  # attitude alone makes no state
    rig.feed(ap.frame(ap.mav.local_position_ned_encode(1010, 1, 2, -3, 0, 0, 0)), 100.01)
    assert rig.states == [100.01]


def test_streams_on_link_up_and_again_after_a_reboot() -> None:
    rig = Rig()
    rig.acks[MAV_CMD_SET_MESSAGE_INTERVAL] = [0] * 40
    ap = rig.autopilot

    def state_requests() -> list[Any]:
        return [m for m in rig.of_type("COMMAND_LONG") if m.param2 > 0]

    def requests() -> int:
        return len(state_requests())

    async def main() -> None:
        task = asyncio.create_task(rig.role.streams_loop())
        await _settle()
        assert requests() == 0  # nothing before the link is up
        rig.feed(ap.heartbeat(), 100.0)
        await _until(lambda: requests() == 1)
        rig.feed(ap.heartbeat(), 101.0)  # the link stays up: no new request
        rig.feed(ap.odometry(50_000_000), 101.01)
        rig.feed(ap.odometry(50_010_000), 101.02)
        await _settle()
        assert requests() == 1
        rig.feed(ap.odometry(2_000_000), 101.03)  # boot clock back 48 s, heartbeat on: no
        await _settle()  # reboot (a stale or replayed state), so no request
        assert requests() == 1 and rig.role.estimator.reboots == 0
        rig.feed(ap.heartbeat(), 104.5)  # after 3.5 s of silence: link up again
        await _until(lambda: requests() == 2)
        rig.feed(ap.odometry(2_000_000), 104.6)  # up 2 s after 3.5 s of silence: a reboot
        await _until(lambda: requests() == 3)
        await _settle()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task

    asyncio.run(main())
    cmds = state_requests()
    assert len(cmds) == 3
    for m in cmds:
        assert (m.target_system, m.target_component) == AUTOPILOT
        assert (m.command, m.confirmation, m.param1, m.param2) == (511, 0, 331, 10_000)
    # After each: the streams the state does not use, off (interval -1), ODOMETRY not among
    # them; nothing else is asked for.
    unused = rig.role.unused_stream_ids()
    assert MSG_ODOMETRY not in unused and 30 in unused  # ATTITUDE, 100 Hz on a PX4
    everything = rig.of_type("COMMAND_LONG")
    first_round = everything[: 1 + len(unused)]
    assert [m.param1 for m in first_round] == [331, *unused]
    assert all((m.command, m.param2) == (511, -1) for m in first_round[1:])
    assert all(m.param2 in (-1, 10_000) for m in everything)
    assert rig.states == [101.01, 101.02, 104.6]
    assert rig.role.estimator.reboots == 1
    res = rig.role.stream_results[MSG_ODOMETRY]
    assert res.accepted and res.attempts == 1


def test_streams_not_requested_when_disabled() -> None:
    rig = Rig(config=MavlinkConfig(request_streams=False))
    rig.feed(rig.autopilot.heartbeat())
    rig.run_loop(rig.role.streams_loop, sleeps=0)  # returns at once
    assert rig.of_type("COMMAND_LONG") == []


# ===================================================================== commands
def test_command_retries_on_timeout_then_returns_the_ack_result() -> None:
    rig = Rig(config=MavlinkConfig(command_timeout_s=0.01, command_retries=3))
    rig.acks[MAV_CMD_COMPONENT_ARM_DISARM] = [None, None, 4]  # answered on the third: DENIED
    res = asyncio.run(rig.role.command(MAV_CMD_COMPONENT_ARM_DISARM, 1))
    assert (res.command, res.result, res.attempts, res.accepted) == (400, 4, 3, False)
    cmds = rig.of_type("COMMAND_LONG")
    assert [m.confirmation for m in cmds] == [0, 1, 2]
    assert all((m.param1, m.param2, m.param7) == (1, 0, 0) for m in cmds)


def test_command_without_ack_gives_none_after_all_tries() -> None:
    rig = Rig(config=MavlinkConfig(command_timeout_s=0.01, command_retries=2))
    autopilot_side = rig.link.on_write
    assert autopilot_side is not None

    def and_a_gcs_ack(frame: bytes) -> None:  # an ACK from anyone else does not count
        autopilot_side(frame)
        rig.feed(rig.gcs.frame(rig.gcs.mav.command_ack_encode(MAV_CMD_DO_SET_MODE, 0)))

    rig.link.on_write = and_a_gcs_ack
    res = asyncio.run(rig.role.command(MAV_CMD_DO_SET_MODE, 1, 6))
    assert (res.result, res.attempts) == (None, 3)
    assert len(rig.of_type("COMMAND_LONG")) == 3


def test_cancelled_command_task_reraises() -> None:
    rig = Rig(config=MavlinkConfig(command_timeout_s=10.0))

    async def main() -> None:
        task = asyncio.create_task(rig.role.command(MAV_CMD_DO_SET_MODE, 1, 6))
        await _until(lambda: len(rig.of_type("COMMAND_LONG")) == 1)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        # A late ACK finds nothing pending; the next command is not disturbed by it.
        ap = rig.autopilot
        rig.feed(ap.frame(ap.mav.command_ack_encode(MAV_CMD_DO_SET_MODE, 0)))
        rig.acks[MAV_CMD_DO_SET_MODE] = [0]
        res = await rig.role.command(MAV_CMD_DO_SET_MODE, 1, 6)
        assert res.accepted and res.attempts == 1

    asyncio.run(main())
    assert len(rig.of_type("COMMAND_LONG")) == 2


def test_link_drop_during_a_command_moves_to_the_next_attempt() -> None:
    rig = Rig(config=MavlinkConfig(command_timeout_s=10.0, command_retries=3))
    rig.acks[MAV_CMD_DO_SET_MODE] = [None, 0]

    async def main() -> Any:
        task = asyncio.create_task(rig.role.command(MAV_CMD_DO_SET_MODE, 1, 6))
        await _until(lambda: len(rig.of_type("COMMAND_LONG")) == 1)
        rig.link.set_connected(False)  # cancels the wait, not the task
        rig.link.set_connected(True)
        return await task

    res = asyncio.run(main())
    assert res.accepted and res.attempts == 2
    assert [m.confirmation for m in rig.of_type("COMMAND_LONG")] == [0, 1]


def test_command_long_with_nan_params_to_us_is_ignored() -> None:
    rig = Rig()
    for peer in (rig.gcs, rig.autopilot):
        nan = math.nan
        msg = peer.mav.command_long_encode(*US, 400, 0, nan, nan, nan, nan, nan, nan, nan)
        rig.feed(peer.frame(msg))
    assert rig.link.written == [] and rig.targets == [] and rig.states == []
    assert len(rig.records) == 2


# ===================================================================== timesync
def test_timesync_request_is_answered() -> None:
    rig = Rig()
    ap = rig.autopilot
    rig.feed(ap.frame(ap.mav.timesync_encode(0, 123_456_789)))
    rig.feed(rig.gcs.frame(rig.gcs.mav.timesync_encode(0, 42)))  # only the autopilot's
    (answer,) = rig.of_type("TIMESYNC")
    assert (answer.tc1, answer.ts1) == (rig.t_ns, 123_456_789) and answer.tc1 != 0


def test_timesync_rtt_of_our_own_request() -> None:
    rig = Rig()
    ap = rig.autopilot
    autopilot_side = rig.link.on_write
    assert autopilot_side is not None

    def answer(frame: bytes) -> None:  # the autopilot answers 3 ms later, after a stray one
        autopilot_side(frame)
        _, req = rig.sent[-1]
        if req.get_type() == "TIMESYNC" and req.tc1 == 0:
            rig.feed(ap.frame(ap.mav.timesync_encode(999, req.ts1 + 1)))  # not ours: no RTT
            assert math.isnan(rig.role.rtt_s)
            rig.t_ns += 3_000_000
            rig.feed(ap.frame(ap.mav.timesync_encode(999, req.ts1)))

    rig.link.on_write = answer
    rig.run_loop(rig.role.timesync_loop, sleeps=1)  # sleep, request, sleep (parks)
    (req,) = rig.of_type("TIMESYNC")
    assert req.tc1 == 0 and req.ts1 == 7_000_000_000 + 1_000_000_000
    assert rig.role.rtt_s == pytest.approx(0.003)
    assert rig.slept == [1.0, 1.0]


def test_no_timesync_request_while_disconnected() -> None:
    rig = Rig()
    rig.link.set_connected(False)
    rig.run_loop(rig.role.timesync_loop, sleeps=3)
    assert rig.sent == [] and math.isnan(rig.role.rtt_s)


# ===================================================================== position targets
def test_position_target_addressed_to_us_from_anyone() -> None:
    rig = Rig()
    rig.feed(rig.gcs.position_target(US, 0b100111111000, (1.0, 2.0, -3.0), 0.5))
    rig.feed(rig.autopilot.position_target(US, 0b100111111000, (1.5, 2.0, -3.0), 0.25))
    rig.feed(rig.gcs.position_target(AUTOPILOT, 0, (9.0, 9.0, 9.0), 0.0))  # not to us
    rig.feed(rig.gcs.position_target((2, 191), 0, (9.0, 9.0, 9.0), 0.0))  # not to us
    mask = 0b100111111000 | POSITION_TARGET_YAW_IGNORE
    rig.feed(rig.gcs.position_target(US, mask, (0.0, 0.0, -1.0), 1.0))
    rig.feed(rig.gcs.position_target(US, 0b111, (math.nan, 0.0, -1.0), math.nan))  # passed on
    assert len(rig.targets) == 4
    assert rig.targets[0] == ((1.0, 2.0, -3.0), 0.5, MAV_FRAME_LOCAL_NED, 0b100111111000)
    assert rig.targets[1][0] == (1.5, 2.0, -3.0)
    assert rig.targets[2] == ((0.0, 0.0, -1.0), None, MAV_FRAME_LOCAL_NED, mask)
    pos, yaw, _, type_mask = rig.targets[3]
    assert math.isnan(pos[0]) and yaw is not None and math.isnan(yaw) and type_mask == 0b111
    assert rig.link.written == []  # validation and any STATUSTEXT are the caller's


# ===================================================================== output
def test_statustext_cut_to_50_bytes_and_not_sent_while_disconnected() -> None:
    rig = Rig()
    rig.role.send_statustext(4, "x" * 80)
    rig.link.set_connected(False)
    rig.role.send_statustext(4, "not sent")
    rig.link.set_connected(True)
    rig.role.send_statustext(6, "short")
    texts = rig.of_type("STATUSTEXT")
    assert [(m.severity, m.text) for m in texts] == [(4, "x" * 50), (6, "short")]
    assert rig.link.dropped == 0  # not even tried


def test_actuator_targets_two_frames_groups_0_and_1() -> None:
    rig = Rig()
    controls = np.linspace(-1.0, 1.0, 16)
    assert rig.role.send_actuator_targets(controls, 12.345678)
    controls2 = controls[::-1].copy()
    assert rig.role.send_actuator_targets(controls2, 12.355678)
    msgs = rig.of_type("SET_ACTUATOR_CONTROL_TARGET")
    assert [m.group_mlx for m in msgs] == [0, 1, 0, 1]
    assert [m.time_usec for m in msgs] == [12_345_678] * 2 + [12_355_678] * 2
    for k, m in enumerate(msgs):
        c = controls if k < 2 else controls2
        g = m.group_mlx
        assert m.controls == pytest.approx(c[8 * g : 8 * g + 8], abs=1e-7)
        assert (m.target_system, m.target_component) == AUTOPILOT
    assert [m.get_seq() for m in msgs] == [0, 1, 2, 3]
    # One write per tick, both groups, recorded as written (the recorder splits it into the
    # .tlog's items: tests/daemon/test_recorder.py).
    assert len(rig.link.written) == 2
    assert [f for f, _ in rig.records] == rig.link.written
    # Byte for byte what pymavlink packs.
    mav = common.MAVLink(None, *US)
    packed = b""
    for c, t_us in ((controls, 12_345_678), (controls2, 12_355_678)):
        for g in (0, 1):
            msg = mav.set_actuator_control_target_encode(
                t_us, g, *AUTOPILOT, c[8 * g : 8 * g + 8].tolist()
            )
            packed += msg.pack(mav)
            mav.seq += 1
    assert b"".join(rig.link.written) == packed
    rig.link.set_connected(False)
    assert not rig.role.send_actuator_targets(controls, 12.4)
    assert rig.link.dropped == 1  # the tick's write


def test_received_and_sent_frames_are_recorded_with_the_unix_clock() -> None:
    rig = Rig()
    hb = rig.autopilot.heartbeat()
    rig.feed(hb)
    rig.unix_s += 0.5
    rig.role.send_statustext(6, "hello")
    assert rig.records[0] == (hb, 1.7e9)
    assert rig.records[1] == (rig.link.written[0], 1.7e9 + 0.5)


# ===================================================================== framing
def test_garbage_between_frames_loses_no_frame() -> None:
    rig = Rig()
    ap = rig.autopilot
    frames = [ap.heartbeat(), ap.odometry(1_000_000), ap.odometry(1_010_000), ap.heartbeat()]
    garbage = [b"\x00\x01", b"\xfd\x30\x00\x00", b"\xfe\xff\xfd", b"noise\xfd"]
    stream = b"".join(g + f for g, f in zip(garbage, frames, strict=True))
    for k in range(0, len(stream), 7):  # in odd-sized chunks
        rig.feed(stream[k : k + 7], 100.0 + k * 1e-4)
    assert [f for f, _ in rig.records] == frames
    assert len(rig.states) == 2 and rig.role.link_up(100.1)
    assert rig.role.counters.frames_ok == 4 and rig.role.counters.garbage_bytes > 0


def test_reconnect_forgets_a_partial_frame() -> None:
    rig = Rig()
    hb = rig.autopilot.heartbeat()
    rig.feed(hb[:10])
    rig.link.set_connected(False)
    rig.link.set_connected(True)
    rig.feed(hb[10:])
    assert rig.records == []
    rig.feed(rig.autopilot.heartbeat())
    assert len(rig.records) == 1


# ===================================================================== offboard
def test_offboard_loop_sets_offboard_then_arms_once_streaming() -> None:
    rig = Rig(offboard=OffboardConfig(enable=True, arm=True, stream_before_s=1.0))
    rig.acks[MAV_CMD_DO_SET_MODE] = [0]
    rig.acks[MAV_CMD_COMPONENT_ARM_DISARM] = [0]
    modes = {"main": 0, "base": 1}

    def after_ack(m: Any, result: int) -> None:  # the autopilot's next heartbeat tells
        if m.command == MAV_CMD_DO_SET_MODE:
            modes["main"] = int(m.param2)
        else:
            modes["base"] |= 128
        rig.feed(rig.autopilot.heartbeat(base_mode=modes["base"], main_mode=modes["main"]))

    rig.after_ack = after_ack

    def start_streaming() -> None:
        rig.active = True
        rig.streaming_since_s = rig.t_s

    rig.run_loop(rig.role.offboard_loop, sleeps=30, actions={3: start_streaming})
    cmds = [(t, m) for t, m in rig.sent if m.get_type() == "COMMAND_LONG"]
    assert [(m.command, m.param1, m.param2) for _, m in cmds] == [(176, 1, 6), (400, 1, 0)]
    since = 100.0 + 0.4
    assert cmds[0][0] >= since + 1.0 - 1e-9
    assert rig.role.autopilot_armed and rig.role.autopilot_main_mode == PX4_MAIN_MODE_OFFBOARD
    assert rig.slept.count(1.0) == 2  # one retry period after each command


def test_offboard_loop_idle_unless_active() -> None:
    rig = Rig(offboard=OffboardConfig(enable=True, arm=True))
    rig.streaming_since_s = 0.0
    rig.run_loop(rig.role.offboard_loop, sleeps=20)
    assert rig.of_type("COMMAND_LONG") == []


# ===================================================================== construction
def test_constructor_checks() -> None:
    kw: dict[str, Any] = {
        "config": MavlinkConfig(),
        "link": MemoryLink(),
        "healthy": lambda now_s: True,
        "record": lambda frame, t: None,
        "on_state": lambda t: None,
        "on_position_target": lambda *a: None,
    }
    with pytest.raises(ValueError, match="link_timeout_s"):
        MavlinkRole(link_timeout_s=0.0, **kw)
    with pytest.raises(ValueError, match="state_source"):
        MavlinkRole(link_timeout_s=3.0, estimator=StateEstimator("composite"), **kw)
    with pytest.raises(ValueError, match="offboard"):
        MavlinkRole(link_timeout_s=3.0, offboard=OffboardConfig(enable=True), **kw)
    role = MavlinkRole(link_timeout_s=3.0, **kw)
    assert role.stream_ids() == [MSG_ODOMETRY] and (role.sysid, role.compid) == US


def test_heartbeat_loss_is_logged_once_with_the_mode(caplog: pytest.LogCaptureFixture) -> None:
    rig = Rig()
    rig.active = True
    caplog.set_level("INFO", logger="daemon.mavlink_role")
    assert not rig.role.check_heartbeat(100.0)  # never had one: nothing to lose
    rig.feed(rig.autopilot.heartbeat(), 100.0)
    assert not rig.role.check_heartbeat(102.9)
    assert rig.role.check_heartbeat(103.5)  # 3.5 s > link_timeout_s
    assert not rig.role.check_heartbeat(104.5)  # once per silence
    rig.feed(rig.autopilot.heartbeat(), 105.0)
    lines = [r.getMessage() for r in caplog.records]
    assert any("heartbeat lost: none for 3.5 s while ACTIVE" in m for m in lines)
    assert any("heartbeat back after 5.0 s" in m for m in lines)
    assert rig.role.check_heartbeat(108.5)  # a new silence is logged again


def test_states_in_one_read_are_coalesced_for_the_ticker() -> None:
    rig = Rig()
    ap = rig.autopilot
    burst = b"".join(ap.odometry(1_000_000 + 10_000 * k) for k in range(5))
    rig.feed(burst, 100.0)  # five states in one read: all taken, the ticker told once
    assert rig.states == [100.0]
    assert rig.role.estimator.latest is not None
    assert rig.role.estimator.latest.time_boot_us == 1_040_000
    rig.feed(ap.odometry(1_050_000), 100.01)
    assert rig.states == [100.0, 100.01]
