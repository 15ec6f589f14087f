"""MAVLink 2 signing: our implementation against pymavlink's, the codec's filter, the key file,
and the role's trusted set-point sources, with pymavlink stand-ins with and without the key."""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common

from daemon.codec import MavlinkCodec
from daemon.config import MavlinkConfig, parse_config
from daemon.errors import ConfigError
from daemon.mavlink_role import MavlinkRole
from daemon.memlink import MemoryLink
from daemon.signing import NEW_STREAM_WINDOW, Signing, Verdict, load_key, timestamp_of

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(32)
UNIX_S = 1.8e9
US = (1, 191)


class Stand_in:  # noqa: N801 (a pymavlink peer, named for what it stands in for)
    """A pymavlink endpoint, signing with pymavlink's own code when given a key."""

    def __init__(
        self, ids: tuple[int, int], key: bytes | None = None, *, link_id: int = 0, ts: int = 0
    ) -> None:
        self.mav = common.MAVLink(None, srcSystem=ids[0], srcComponent=ids[1])
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.link_id = link_id
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = ts or timestamp_of(UNIX_S)

    def frame(self, msg: Any) -> bytes:
        out = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return out

    def setpoint(self, x: float = 1.0) -> bytes:
        return self.frame(
            self.mav.set_position_target_local_ned_encode(
                0, *US, 1, 0b1111_1111_1000, x, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0
            )
        )

    def heartbeat(self) -> bytes:
        return self.frame(self.mav.heartbeat_encode(2, 12, 1, 0, 4))

    def radio_status(self) -> bytes:
        return self.frame(self.mav.radio_status_encode(200, 190, 90, 10, 9, 0, 0))


def _signing(**kw: Any) -> Signing:
    return Signing(KEY, unix_clock=lambda: UNIX_S, **kw)


# ===================================================================== sign / verify
@pytest.mark.parametrize("link_id", [0, 7, 255])
def test_our_signature_is_byte_for_byte_pymavlinks(link_id: int) -> None:
    ours = _signing(link_id=link_id)
    plain = common.MAVLink(None, 1, 191)
    theirs = Stand_in(US, KEY, link_id=link_id)
    msgs = [
        plain.heartbeat_encode(18, 8, 0, 0, 4),  # short payload
        plain.set_position_target_local_ned_encode(
            5, 1, 1, 1, 0xFF8, 1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0
        ),
        plain.statustext_encode(6, b"x" * 50),
        plain.param_value_encode(b"MPC_XY_VEL_MAX", 12.0, 9, 900, 17),
    ]
    for msg in msgs:
        signed = ours.sign(msg.pack(plain))
        theirs.mav.signing.timestamp = ours.timestamp  # pymavlink signs with this one
        assert signed == bytes(msg.pack(theirs.mav))
        checker = common.MAVLink(None, 2, 1)
        checker.signing.secret_key = KEY
        assert checker.decode(bytearray(signed))._signed  # pymavlink accepts it
    assert ours.counters.signed_out == len(msgs)


def test_outgoing_timestamps_strictly_increase_even_when_the_clock_steps_back() -> None:
    clock = [UNIX_S]
    s = Signing(KEY, unix_clock=lambda: clock[0])
    plain = common.MAVLink(None, 1, 191)
    frame = plain.heartbeat_encode(18, 8, 0, 0, 4).pack(plain)
    stamps = []
    for step in (0.0, 0.0, -10.0, 0.0, 5.0):
        clock[0] += step
        signed = s.sign(frame)
        stamps.append(int.from_bytes(signed[-12:-6], "little"))
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert stamps[0] == timestamp_of(UNIX_S) + 1  # the set-up time is the first one used


def test_verify_accepts_signed_and_refuses_unsigned_forged_replayed() -> None:
    s = _signing()
    gcs = Stand_in((255, 190), KEY)
    forger = Stand_in((255, 190), OTHER_KEY)
    plain = Stand_in((255, 190))
    mid = common.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
    good = gcs.setpoint()
    assert s.verify(good, mid, 255, 190) is Verdict.SIGNED
    assert s.verify(good, mid, 255, 190) is Verdict.REPLAYED  # the same frame again
    assert s.verify(plain.setpoint(), mid, 255, 190) is Verdict.UNSIGNED
    assert s.verify(forger.setpoint(), mid, 255, 190) is Verdict.BAD_SIGNATURE
    tampered = bytearray(gcs.setpoint())
    tampered[-1] ^= 0x01  # the signature is not under the CRC: only the hash finds it
    assert s.verify(tampered, mid, 255, 190) is Verdict.BAD_SIGNATURE
    assert s.verify(gcs.setpoint(), mid, 255, 190) is Verdict.SIGNED  # the stream goes on
    c = s.counters
    assert (c.signed, c.unsigned, c.bad_signature, c.replayed, c.refused) == (2, 1, 2, 1, 4)


def test_an_old_timestamp_is_a_replay_per_stream() -> None:
    s = _signing()
    gcs = Stand_in((255, 190), KEY)
    mid = common.MAVLINK_MSG_ID_HEARTBEAT
    first, second = gcs.heartbeat(), gcs.heartbeat()
    assert s.verify(second, mid, 255, 190) is Verdict.SIGNED
    assert s.verify(first, mid, 255, 190) is Verdict.REPLAYED  # older than the stream's last
    # Another link id is another stream, with its own last timestamp.
    other = Stand_in((255, 190), KEY, link_id=3, ts=gcs.mav.signing.timestamp - 100)
    assert s.verify(other.heartbeat(), mid, 255, 190) is Verdict.SIGNED


def test_a_new_stream_more_than_a_minute_old_is_a_replay() -> None:
    s = _signing()
    now = timestamp_of(UNIX_S)
    stale = Stand_in((255, 190), KEY, ts=now - NEW_STREAM_WINDOW - 1)
    recent = Stand_in((255, 191), KEY, ts=now - NEW_STREAM_WINDOW + 100)
    mid = common.MAVLINK_MSG_ID_HEARTBEAT
    assert s.verify(stale.heartbeat(), mid, 255, 190) is Verdict.REPLAYED
    assert s.verify(recent.heartbeat(), mid, 255, 191) is Verdict.SIGNED


def test_a_forged_future_timestamp_does_not_lock_the_sender_out() -> None:
    s = _signing()
    gcs = Stand_in((255, 190), KEY)
    mid = common.MAVLINK_MSG_ID_HEARTBEAT
    assert s.verify(gcs.heartbeat(), mid, 255, 190) is Verdict.SIGNED
    forger = Stand_in((255, 190), OTHER_KEY, ts=timestamp_of(UNIX_S + 86_400))
    assert s.verify(forger.heartbeat(), mid, 255, 190) is Verdict.BAD_SIGNATURE
    assert s.verify(gcs.heartbeat(), mid, 255, 190) is Verdict.SIGNED


def test_accept_unsigned_lets_listed_ids_through_only() -> None:
    s = _signing(accept_unsigned={common.MAVLINK_MSG_ID_RADIO_STATUS})
    radio = Stand_in((51, 68))
    v = s.verify(radio.radio_status(), common.MAVLINK_MSG_ID_RADIO_STATUS, 51, 68)
    assert v is Verdict.UNSIGNED_ACCEPTED
    assert s.verify(radio.heartbeat(), 0, 51, 68) is Verdict.UNSIGNED
    v1 = common.MAVLink(None, 51, 68)  # MAVLink 1 frames cannot be signed
    hb1 = v1.heartbeat_encode(2, 12, 1, 0, 4).pack(v1, force_mavlink1=True)
    assert s.verify(hb1, 0, 51, 68) is Verdict.UNSIGNED


# ===================================================================== key file
def _key_file(tmp_path: Path, data: bytes, mode: int = 0o600) -> Path:
    p = tmp_path / "mavlink.key"
    p.write_bytes(data)
    os.chmod(p, mode)
    return p


def test_key_file_raw_or_hex(tmp_path: Path) -> None:
    assert load_key(_key_file(tmp_path, KEY)) == KEY
    assert load_key(_key_file(tmp_path, KEY.hex().encode() + b"\n")) == KEY
    spaced = b" ".join(KEY.hex()[i : i + 8].encode() for i in range(0, 64, 8))
    assert load_key(_key_file(tmp_path, spaced)) == KEY


@pytest.mark.parametrize(
    ("data", "mode", "what"),
    [
        (KEY, 0o644, "mode 0644"),
        (KEY, 0o640, "mode 0640"),
        (KEY[:31], 0o600, "found 31 bytes"),
        (b"zz" * 32, 0o600, "64 hex digits"),
    ],
)
def test_bad_key_files_are_one_line_errors(
    tmp_path: Path, data: bytes, mode: int, what: str
) -> None:
    p = _key_file(tmp_path, data, mode)
    with pytest.raises(ConfigError, match=what) as err:
        load_key(p)
    assert str(p) in str(err.value) and "\n" not in str(err.value)


def test_missing_key_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_key(tmp_path / "nope.key")


def test_config_keys_are_checked() -> None:
    base = "[vehicle]\n[controller]\n[mavlink]\n"
    cfg = parse_config(base + 'accept_unsigned = ["radio_status", 0]\n')
    assert cfg.mavlink.accept_unsigned == ("RADIO_STATUS", "HEARTBEAT")
    assert cfg.mavlink.accept_unsigned_ids() == {0, common.MAVLINK_MSG_ID_RADIO_STATUS}
    with pytest.raises(ConfigError, match=r"COMMAND_LONG carries commands.*must be signed"):
        parse_config(base + "accept_unsigned = [76]\n")
    with pytest.raises(ConfigError, match=r"SET_POSITION_TARGET_LOCAL_NED.*must be signed"):
        parse_config(base + 'accept_unsigned = ["set_position_target_local_ned"]\n')
    with pytest.raises(ConfigError, match="not a message"):
        parse_config(base + 'accept_unsigned = ["NO_SUCH_MESSAGE"]\n')
    with pytest.raises(ConfigError, match="setpoint_sources"):
        parse_config(base + "setpoint_sources = [[0, 190]]\n")
    default = parse_config(base).mavlink
    assert default.trusted_setpoint_sources() == ((255, 190), (1, 1))
    cfg = parse_config(base + "setpoint_sources = [[42, 0]]\n")
    assert cfg.mavlink.trusted_setpoint_sources() == ((42, 0),)


# ===================================================================== codec and role
def test_codec_hands_out_only_accepted_frames_and_signs_what_it_sends() -> None:
    codec = MavlinkCodec(system_id=1, component_id=191, signing=_signing())
    gcs, plain = Stand_in((255, 190), KEY), Stand_in((255, 190))
    forger = Stand_in((7, 1), KEY[::-1])
    replay = gcs.setpoint(1.0)
    stream = replay + plain.setpoint(2.0) + forger.setpoint(3.0) + replay + gcs.setpoint(4.0)
    msgs = codec.feed(stream)
    assert [m.x for m in msgs] == [1.0, 4.0]
    assert codec.counters.frames_ok == 5 and codec.counters.crc_errors == 0
    assert codec.signing is not None and codec.signing.counters.refused == 3
    frame = codec.encode(codec.mav.heartbeat_encode(18, 8, 0, 0, 4))
    peer = common.MAVLink(None, 1, 1)
    peer.signing.secret_key = KEY
    assert peer.decode(bytearray(frame))._signed


class _RoleRig:
    def __init__(self, *, signing: Signing | None, config: MavlinkConfig | None = None) -> None:
        self.targets: list[tuple[float, float, float]] = []
        self.link = MemoryLink()
        self.role = MavlinkRole(
            config=config or MavlinkConfig(),
            link=self.link,
            link_timeout_s=3.0,
            healthy=lambda now_s: True,
            record=lambda frame, t: None,
            on_state=lambda t: None,
            on_position_target=lambda pos, *rest: self.targets.append(pos),
            clock=lambda: 100.0,
            unix_clock=lambda: UNIX_S,
            signing=signing,
        )

    def feed(self, frame: bytes) -> None:
        self.role.feed(frame, 100.0)


def test_role_with_a_key_takes_only_signed_setpoints_from_trusted_sources() -> None:
    rig = _RoleRig(signing=_signing())
    gcs = Stand_in((255, 190), KEY)
    captured = gcs.setpoint(1.0)
    rig.feed(captured)
    rig.feed(Stand_in((255, 190)).setpoint(2.0))  # unsigned, trusted source
    rig.feed(Stand_in((255, 190), OTHER_KEY).setpoint(3.0))  # forged
    rig.feed(captured)  # replayed
    rig.feed(Stand_in((77, 33), KEY).setpoint(5.0))  # signed, but not a trusted source
    rig.feed(gcs.setpoint(6.0))
    assert rig.targets == [(1.0, 2.0, -3.0), (6.0, 2.0, -3.0)]
    assert rig.role.signing is not None
    c = rig.role.signing.counters
    assert (c.unsigned, c.bad_signature, c.replayed) == (1, 1, 1)
    assert rig.role.untrusted_setpoints == 1 and rig.role.last_untrusted_source == (77, 33)
    rig.role.send_statustext(6, "hello")
    peer = common.MAVLink(None, 255, 190)
    peer.signing.secret_key = KEY
    assert all(peer.decode(bytearray(f))._signed for f in rig.link.written)


def test_role_without_a_key_still_refuses_untrusted_sources() -> None:
    rig = _RoleRig(signing=None)
    for ids in [(255, 190), (1, 1), (255, 1), (77, 33), (200, 190)]:
        rig.feed(Stand_in(ids).setpoint(float(ids[0])))
    assert [p[0] for p in rig.targets] == [255.0, 1.0]
    assert rig.role.untrusted_setpoints == 3
    any_comp = MavlinkConfig(setpoint_sources=((77, 0),))
    rig = _RoleRig(signing=None, config=any_comp)
    for ids in [(255, 190), (77, 33), (77, 1)]:
        rig.feed(Stand_in(ids).setpoint(float(ids[1])))
    assert [p[0] for p in rig.targets] == [33.0, 1.0]
    assert math.isnan(rig.role.rtt_s)


def test_a_signed_role_takes_only_signed_states_on_the_raw_odometry_path() -> None:
    """ODOMETRY is not decoded on the hot path (a RawFrame), but its frame goes through the
    signing policy all the same: unsigned, forged and replayed states never reach the
    estimator, and the role's frames (the tick's two setpoints) are signed."""
    rig = _RoleRig(signing=_signing())
    autopilot, plain = Stand_in((1, 1), KEY), Stand_in((1, 1))

    def odometry(peer: Stand_in, t_us: int) -> bytes:
        nan21 = [math.nan] * 21
        return peer.frame(
            peer.mav.odometry_encode(
                t_us, 1, 12, 0.5, 0.2, -1.5, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, nan21, nan21
            )
        )

    signed = odometry(autopilot, 1_000_000)
    rig.feed(signed)
    rig.feed(odometry(plain, 1_010_000))  # unsigned
    rig.feed(odometry(Stand_in((1, 1), OTHER_KEY), 1_020_000))  # forged
    rig.feed(signed)  # replayed
    est = rig.role.estimator
    assert est.received == {331: 1} and est.latest is not None
    assert est.latest.time_boot_us == 1_000_000
    assert rig.role.signing is not None
    c = rig.role.signing.counters
    assert (c.signed, c.unsigned, c.bad_signature, c.replayed) == (1, 1, 1, 1)
    assert rig.role.send_actuator_targets([0.0] * 16, 1.0)
    (pair,) = rig.link.written
    peer = common.MAVLink(None, 255, 190)
    peer.signing.secret_key = KEY
    msgs = peer.parse_buffer(pair)
    assert msgs is not None and [m.group_mlx for m in msgs] == [0, 1]
    assert all(m._signed for m in msgs)
