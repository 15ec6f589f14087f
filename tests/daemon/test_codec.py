"""The codec against pymavlink-encoded frames, garbage, truncation and CRC errors."""

from __future__ import annotations

import math
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator.mavcrc import x25crc_slow as x25crc

from daemon.codec import FrameTemplate, MavlinkCodec, RawFrame, unpack_odometry, x25_crc
from daemon.signing import Signing

_sender = mavlink.MAVLink(None, 1, 1)


def _frames(n: int) -> list[bytes]:
    out = []
    for k in range(n):
        if k % 3 == 0:
            m: Any = _sender.odometry_encode(
                k, 1, 12, 0.1 * k, 0.2, -1.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0.0] * 21, [0.0] * 21
            )
        elif k % 3 == 1:
            m = _sender.heartbeat_encode(2, 12, 129, 6 << 16, 4)
        else:
            m = _sender.attitude_quaternion_encode(k, 1, 0, 0, 0, 0.1, 0.2, 0.3)
        m.pack(_sender)
        _sender.seq = (_sender.seq + 1) % 256
        out.append(bytes(m.get_msgbuf()))
    return out


def _ids(msgs: list[Any]) -> list[tuple[int, int]]:
    return [(m.get_msgId(), m.get_seq()) for m in msgs]


def _expected(frames: list[bytes]) -> list[tuple[int, int]]:
    ref = mavlink.MAVLink(None)
    return [(m.get_msgId(), m.get_seq()) for f in frames for m in [ref.decode(bytearray(f))]]


@given(st.integers(1, 30), st.lists(st.integers(1, 64), min_size=1, max_size=20))
def test_split_anywhere(n: int, cuts: list[int]) -> None:
    frames = _frames(n)
    stream = b"".join(frames)
    codec = MavlinkCodec(system_id=1, component_id=191)
    got: list[Any] = []
    i = 0
    k = 0
    while i < len(stream):
        step = cuts[k % len(cuts)]
        got += codec.feed(stream[i : i + step])
        i += step
        k += 1
    assert _ids(got) == _expected(frames)
    c = codec.counters
    assert c.frames_ok == n and c.crc_errors == 0 and c.garbage_bytes == 0
    assert codec.buffered == 0


@settings(max_examples=200)
@given(st.integers(2, 12), st.data())
def test_garbage_between_frames(n: int, data: st.DataObject) -> None:
    frames = _frames(n)
    chunks = []
    for f in frames:
        junk = data.draw(st.binary(max_size=40))
        chunks += [junk, f]
    codec = MavlinkCodec(system_id=1, component_id=191)
    got = codec.feed(b"".join(chunks))
    # Every real frame survives, whatever the junk (a bogus 0xFD length cannot hide one).
    assert set(_expected(frames)) <= set(_ids(got))
    assert codec.counters.frames_ok >= n


@settings(max_examples=200)
@given(st.integers(3, 10), st.data())
def test_truncated_frame_costs_only_itself(n: int, data: st.DataObject) -> None:
    frames = _frames(n)
    victim = data.draw(st.integers(0, n - 2))
    cut = data.draw(st.integers(1, len(frames[victim]) - 1))
    stream = [*frames[:victim], frames[victim][:cut], *frames[victim + 1 :]]
    codec = MavlinkCodec(system_id=1, component_id=191)
    got = codec.feed(b"".join(stream))
    got += codec.feed(b"")
    expect = _expected(frames[:victim] + frames[victim + 1 :])
    # The frame after the truncated one is recovered, unless the cut frame's header
    # promised more bytes than the rest of the stream holds (then we wait for them).
    assert set(expect[: victim + 1]) <= set(_ids(got)) or len(got) >= victim


@settings(max_examples=200)
@given(st.integers(2, 10), st.data())
def test_crc_error_counted_and_neighbours_kept(n: int, data: st.DataObject) -> None:
    frames = _frames(n)
    victim = data.draw(st.integers(0, n - 1))
    f = bytearray(frames[victim])
    pos = data.draw(st.integers(10, len(f) - 1))  # payload or CRC byte
    f[pos] ^= data.draw(st.integers(1, 255))
    stream = [*frames[:victim], bytes(f), *frames[victim + 1 :]]
    codec = MavlinkCodec(system_id=1, component_id=191)
    got = codec.feed(b"".join(stream))
    assert _ids(got) == _expected(frames[:victim] + frames[victim + 1 :])
    assert codec.counters.crc_errors >= 1


def test_bogus_length_does_not_swallow_frames() -> None:
    frames = _frames(5)
    # A start byte claiming a 255-byte payload just before real frames.
    stream = bytes([0xFD, 255, 0, 0, 0, 1, 1, 0, 0, 0]) + b"".join(frames)
    codec = MavlinkCodec(system_id=1, component_id=191)
    got = codec.feed(stream) + codec.feed(b"\x00" * 300)
    assert _ids(got) == _expected(frames)


def test_encode_advances_sequence_and_roundtrips() -> None:
    codec = MavlinkCodec(system_id=1, component_id=191)
    frames = [
        codec.encode(codec.mav.set_actuator_control_target_encode(k, 0, 1, 1, [0.5] * 8))
        for k in range(300)
    ]
    ref = mavlink.MAVLink(None)
    msgs = [ref.decode(bytearray(f)) for f in frames]
    assert [m.get_seq() for m in msgs] == [k % 256 for k in range(300)]
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for m in msgs)
    assert codec.counters.frames_out == 300
    back = MavlinkCodec(system_id=1, component_id=1).feed(b"".join(frames))
    assert len(back) == 300 and back[7].controls == [0.5] * 8


# ===================================================================== the hot path (issue 15)
_odo_sender = mavlink.MAVLink(None, 1, 1)
_finite = st.floats(-1e6, 1e6, width=32)
_any32 = _finite | st.sampled_from([math.nan, math.inf, -math.inf, 0.0])


def _odometry_frame(values: list[float], tail: tuple[int, int, int], cov: float) -> bytes:
    m = _odo_sender.odometry_encode(
        123_456_789, tail[0], tail[1], *values[:3], values[3:7], *values[7:13], [cov] * 21,
        [cov] * 21, tail[2], 0, 0,
    )  # fmt: skip
    frame = bytes(m.pack(_odo_sender))
    _odo_sender.seq = (_odo_sender.seq + 1) % 256
    return frame


@settings(max_examples=150, deadline=None)
@given(
    st.lists(_any32, min_size=13, max_size=13),
    st.tuples(st.sampled_from([0, 1, 20]), st.sampled_from([0, 1, 12]), st.integers(0, 255)),
    st.sampled_from([0.0, math.nan, 1.5]),
)
def test_a_raw_odometry_is_what_pymavlink_decodes(
    values: list[float], tail: tuple[int, int, int], cov: float
) -> None:
    """Checked as pymavlink checks it and unpacked to pymavlink's values, whatever MAVLink 2
    cut off the end of the payload (zero covariances, frame ids, counter)."""
    frame = _odometry_frame(values, tail, cov)
    (raw,) = MavlinkCodec(system_id=1, component_id=191, raw_ids={331}).feed(frame)
    (msg,) = MavlinkCodec(system_id=1, component_id=191).feed(frame)
    assert isinstance(raw, RawFrame) and raw.frame == bytes(msg.get_msgbuf())
    assert (raw.msg_id, raw.system, raw.component) == (331, 1, 1)
    expected = (
        msg.time_usec, msg.x, msg.y, msg.z, *msg.q, msg.vx, msg.vy, msg.vz, msg.rollspeed,
        msg.pitchspeed, msg.yawspeed, msg.frame_id, msg.child_frame_id, msg.reset_counter,
    )  # fmt: skip
    got = unpack_odometry(raw.frame)
    assert len(got) == len(expected)
    assert all(a == b or (a != a and b != b) for a, b in zip(got, expected, strict=True))


def test_a_raw_frame_with_a_bad_crc_or_flags_is_refused_and_rescanned() -> None:
    good = _odometry_frame([0.1] * 13, (1, 12, 0), math.nan)
    bad_crc = bytearray(good)
    bad_crc[20] ^= 0x01
    bad_flags = bytearray(good)
    bad_flags[2] = 0x02  # an incompat flag nobody knows
    for broken in (bytes(bad_crc), bytes(bad_flags)):
        codec = MavlinkCodec(system_id=1, component_id=191, raw_ids={331})
        got = codec.feed(broken + good)
        assert [type(m) for m in got] == [RawFrame] and got[0].frame == good
        assert codec.counters.crc_errors >= 1 and codec.counters.frames_ok == 1


def test_a_raw_frame_split_across_reads() -> None:
    frames = [_odometry_frame([0.1 * k] * 13, (1, 12, k), math.nan) for k in range(4)]
    stream = b"".join(frames)
    codec = MavlinkCodec(system_id=1, component_id=191, raw_ids={331})
    got: list[Any] = []
    for i in range(0, len(stream), 97):
        got += codec.feed(stream[i : i + 97])
    assert [m.frame for m in got] == frames and codec.buffered == 0


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 2**64 - 1),
            st.lists(st.sampled_from([0.0, -0.0, 0.5, -1.0, 1.0, 1e-30]), min_size=16, max_size=16),
            st.integers(0, 255),
            st.integers(0, 255),
        ),
        min_size=1,
        max_size=4,
    ),
    st.booleans(),
)
def test_frame_templates_pack_what_pymavlink_packs(
    ticks: list[tuple[int, list[float], int, int]], signed: bool
) -> None:
    """Byte for byte ``codec.encode(msg)``'s frames, joined (sequence numbers, MAVLink 2's cut
    of trailing zeros, signatures), for the tick's pair and for one frame."""
    key = bytes(range(32))

    def codec() -> MavlinkCodec:
        signing = Signing(key, unix_clock=lambda: 1.7e9) if signed else None
        return MavlinkCodec(system_id=1, component_id=191, signing=signing)

    ref, ours = codec(), codec()
    pair = FrameTemplate(ours, mavlink.MAVLink_set_actuator_control_target_message, count=2)
    sync = FrameTemplate(ours, mavlink.MAVLink_timesync_message)
    text = FrameTemplate(ours, mavlink.MAVLink_statustext_message)
    for t_us, controls, system, component in ticks:
        expected = b"".join(
            ref.encode(
                ref.mav.set_actuator_control_target_encode(
                    t_us, g, system, component, controls[8 * g : 8 * g + 8]
                )
            )
            for g in (0, 1)
        )
        got = pair.frames(
            (t_us, *controls[:8], 0, system, component),
            (t_us, *controls[8:], 1, system, component),
        )
        assert got == expected
        tc1 = t_us >> 1
        assert sync.frame(tc1, t_us >> 2) == ref.encode(ref.mav.timesync_encode(tc1, t_us >> 2))
        words = f"ihmpcd: setpoint {controls[0]:.2f} ".encode() * (1 + system % 4)
        raw = words[:50]
        assert text.frame(system % 8, raw, 0, 0) == ref.encode(
            ref.mav.statustext_encode(system % 8, raw)
        )
    assert ours.counters.frames_out == ref.counters.frames_out and ours.mav.seq == ref.mav.seq


def test_x25_crc_is_pymavlinks() -> None:
    frame = _odometry_frame([0.3] * 13, (1, 12, 0), math.nan)
    crc = x25crc(frame[1:-2])
    crc.accumulate(bytes((mavlink.MAVLink_odometry_message.crc_extra,)))
    assert x25_crc(frame[1:-2], mavlink.MAVLink_odometry_message.crc_extra) == crc.crc
    assert crc.crc == frame[-2] | frame[-1] << 8


def _mixed_frames(kinds: list[int]) -> list[bytes]:
    """Frames of raw ids (ODOMETRY, HEARTBEAT, SYSTEM_TIME, signed-flag ATTITUDE_QUATERNION),
    a decoded one (COMMAND_ACK) and MAVLink 1, one per entry of ``kinds``."""
    out = []
    for k, kind in enumerate(kinds):
        if kind == 0:
            out.append(_odometry_frame([0.01 * k] * 13, (1, 12, k % 256), math.nan))
            continue
        if kind == 1:
            m: Any = _sender.heartbeat_encode(2, 12, 129, 6 << 16, 4)
        elif kind == 2:
            m = _sender.system_time_encode(k * 1000, k)
        elif kind == 3:
            m = _sender.command_ack_encode(511, 0)
        elif kind == 4:
            m = _sender.attitude_quaternion_encode(k, 1, 0, 0, 0, 0.1, 0.2, 0.3)
        else:  # MAVLink 1: the codec's Python loop (never raw)
            v1 = mavlink.MAVLink(None, 1, 1)
            v1.WIRE_PROTOCOL_VERSION = "1.0"
            m = v1.heartbeat_encode(2, 12, 129, 0, 4)
            out.append(bytes(m.pack(v1, force_mavlink1=True)))
            continue
        frame = bytearray(m.pack(_sender))
        _sender.seq = (_sender.seq + 1) % 256
        if kind == 4:  # the signed flag and a 13-byte signature (not checked without signing)
            frame[2] |= 0x01
            end = 10 + frame[1]
            crc = x25_crc(bytes(frame[1:end]), m.crc_extra)  # the flag is in the CRC
            frame[end], frame[end + 1] = crc & 0xFF, crc >> 8
            frame += bytes(range(13))
        out.append(bytes(frame))
    return out


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.integers(0, 5), min_size=1, max_size=14),
    st.lists(st.integers(1, 90), min_size=1, max_size=8),
    st.data(),
)
def test_the_compiled_framing_is_the_python_loop(
    kinds: list[int], cuts: list[int], data: st.DataObject
) -> None:
    """daemon._framing's scanner against the Python loop: the same messages (type, frame,
    id, source) and the same counters from any mix of raw and decoded ids, MAVLink 1,
    signed-flag frames, garbage, a corrupted byte and reads cut anywhere."""
    from daemon import codec as codec_module

    if codec_module._framing is None:
        import pytest

        pytest.skip("daemon._framing is not built here")
    frames = _mixed_frames(kinds)
    chunks = []
    for f in frames:
        chunks += [data.draw(st.binary(max_size=6)), f]
    stream = bytearray(b"".join(chunks))
    corrupted = data.draw(st.booleans())
    if corrupted:
        stream[data.draw(st.integers(0, len(stream) - 1))] ^= data.draw(st.integers(1, 255))
    raw_ids = frozenset(mavlink.mavlink_map) - {mavlink.MAVLINK_MSG_ID_COMMAND_ACK}
    codecs = [
        MavlinkCodec(system_id=1, component_id=191, raw_ids=raw_ids, compiled=flag)
        for flag in (True, False)
    ]
    assert codecs[0]._scanner is not None and codecs[1]._scanner is None
    got: list[list[tuple[Any, ...]]] = [[], []]
    i = k = 0
    while i < len(stream):
        step = cuts[k % len(cuts)]
        for out, codec in zip(got, codecs, strict=True):
            out += [
                (m.__class__, bytes(m.get_msgbuf()), m.get_msgId(), m.get_srcSystem())
                for m in codec.feed(bytes(stream[i : i + step]))
            ]
        i += step
        k += 1
    assert got[0] == got[1]
    assert codecs[0].counters == codecs[1].counters
    assert codecs[0].buffered == codecs[1].buffered
    if not corrupted:  # garbage costs no frame: every one came out, in order
        assert [frame for _, frame, _, _ in got[0]] == frames


def test_the_scanner_takes_the_raw_frames_and_stops_at_anything_else() -> None:
    """The scanner's own contract: the leading raw frames as RawFrames, and where it stopped
    (a decoded id, MAVLink 1, garbage, a bad CRC), for the Python loop to go on from."""
    from daemon import codec as codec_module

    if codec_module._framing is None:
        import pytest

        pytest.skip("daemon._framing is not built here")
    raw_ids = frozenset(mavlink.mavlink_map) - {mavlink.MAVLINK_MSG_ID_COMMAND_ACK}
    scanner = MavlinkCodec(system_id=1, component_id=191, raw_ids=raw_ids)._scanner
    raw = _mixed_frames([0, 1, 2, 4])
    for tail in (_mixed_frames([3])[0], _mixed_frames([5])[0], b"\x00\xfd", b""):
        stream = b"".join(raw) + tail
        frames, stop = scanner.scan(stream, 0)
        assert [f.__class__ for f in frames] == [RawFrame] * 4
        assert [(f.frame, f.msg_id, f.system, f.component) for f in frames] == [
            (r, r[7] | r[8] << 8, 1, 1) for r in raw
        ]
        assert stop == len(stream) - len(tail)
    bad = bytearray(raw[1])
    bad[-1] ^= 0xFF
    frames, stop = scanner.scan(raw[0] + bytes(bad) + raw[2], 0)
    assert len(frames) == 1 and stop == len(raw[0])
    assert scanner.scan(b"".join(raw), len(raw[0]))[1] == sum(map(len, raw))


def test_the_compiled_raw_frame_is_the_python_one() -> None:
    """Where daemon._framing is built its RawFrame is the codec's: the same attributes,
    pymavlink's methods and the repr of the Python class."""
    from daemon import codec as codec_module

    if codec_module._framing is None:
        import pytest

        pytest.skip("daemon._framing is not built here")
    frame = _mixed_frames([0])[0]
    c = codec_module.RawFrame(frame, 331, 1, 200)
    py = codec_module.PyRawFrame(frame, 331, 1, 200)
    assert type(c) is not type(py) and type(c).__name__ == "RawFrame"
    for a, b in ((c, py), (codec_module.RawFrame(frame=b"", msg_id=0, system=0, component=0),
                           codec_module.PyRawFrame(b"", 0, 0, 0))):  # fmt: skip
        assert (a.frame, a.msg_id, a.system, a.component) == (
            b.frame, b.msg_id, b.system, b.component
        )  # fmt: skip
        assert (a.get_msgbuf(), a.get_msgId(), a.get_srcSystem(), a.get_srcComponent()) == (
            b.get_msgbuf(), b.get_msgId(), b.get_srcSystem(), b.get_srcComponent()
        )  # fmt: skip
        assert repr(a) == repr(b)
    assert c.get_msgbuf() is frame
    import pytest

    with pytest.raises(AttributeError):
        c.msg_id = 1  # type: ignore[misc]
    with pytest.raises(TypeError):
        codec_module.RawFrame(bytearray(frame), 331, 1, 1)
