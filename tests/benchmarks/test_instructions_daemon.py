"""The daemon-tick mode of the instruction counts (``benchmarks/instructions_daemon.py``) and its
in-process rig (``benchmarks/daemon_ticks.py``).

What is checked is the plumbing, never a figure of the daemon: a recorded flight is cut into
ticks as the daemon received them, the rig flies them through ``ihmpcd``'s own objects (ACTIVE,
a setpoint written and a tick-log row per tick), and under callgrind every tick comes back as
its parts, in order, each counted once, the harness measured for each part. One short lockstep
flight (~3 s) is recorded for the module; the callgrind run (~5 s here) needs valgrind and gcc;
``slow`` for the two together.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from _scripts import ROOT, load

daemon_ticks = load("daemon_ticks")
instructions_daemon = load("instructions_daemon")
TICKS = 6


def _frames(data: bytes) -> list[bytes]:
    """MAVLink 2 frames back to back, split by their headers."""
    out, i = [], 0
    while i < len(data):
        assert data[i] == 0xFD
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        out.append(data[i : i + n])
        i += n
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A short lockstep hover flight's logs (``ihmpc fly --lockstep``)."""
    folder = tmp_path_factory.mktemp("hover")
    config = ROOT / "configs" / "flying_platform.toml"
    yield daemon_ticks.record("hover", config, folder, duration_s=0.3)


@pytest.mark.slow
def test_a_recording_is_cut_into_the_ticks_the_daemon_received(recording: Path) -> None:
    ticks = daemon_ticks.load_ticks(recording)
    scenario = [t for t in ticks if t.scenario_t_s >= 0.0]
    assert len(ticks) > len(scenario) >= 25  # the handshake before OFFBOARD, then 0.3 s
    for t in ticks:
        frames = _frames(t.data)
        assert len(frames) == t.frames >= 1
        # Each tick ends with the autopilot's ODOMETRY (id 331 from 1/1), and has no other.
        ids = [(f[7] | f[8] << 8 | f[9] << 16, f[5], f[6]) for f in frames]
        assert ids[-1] == (331, 1, 1) and (331, 1, 1) not in ids[:-1]
        assert all(f[6] != 191 for f in frames)  # nothing the daemon sent
    times = np.array([t.t_rx_s for t in ticks])
    assert np.all(np.diff(times) > 0)  # one state per tick, on the autopilot's clock
    np.testing.assert_allclose(np.diff([t.scenario_t_s for t in scenario]), 0.01, atol=1e-6)


@pytest.mark.slow
def test_the_rig_flies_the_ticks_through_the_daemon(recording: Path, tmp_path: Path) -> None:
    from daemon.supervisor import Mode
    from daemon.ticklog import read_tick_log

    ticks = daemon_ticks.load_ticks(recording)
    rig = daemon_ticks.DaemonRig(ROOT / "configs" / "flying_platform.toml", tmp_path)
    try:
        for k, item in enumerate(ticks):
            rig.tick(item)
            if k % daemon_ticks.FLUSH_TICKS == daemon_ticks.FLUSH_TICKS - 1:
                rig.flush()
        assert rig.daemon.supervisor.mode is Mode.ACTIVE
        assert rig.last_row()["sent"] == 1
        sent = rig.daemon.loop.setpoints_sent
        assert sent >= len(ticks) - 5  # from the first fresh state on
        # Each setpoint was one write of the tick's two frames.
        assert rig.daemon.transport.counters.bytes_out >= sent * 2 * 55
    finally:
        rig.close()
    tick_log = next(tmp_path.glob("*.ihtl"))
    log = read_tick_log(tick_log)
    assert len(log.records) == len(ticks) and log.gaps == 0
    assert list(log.records["tick"]) == list(range(len(ticks)))


@pytest.mark.slow
@pytest.mark.usefixtures("callgrind")
def test_daemon_ticks_come_back_as_their_parts_in_order(recording: Path) -> None:
    run, results = instructions_daemon.measure_daemon(
        None, ["hover"], ticks=TICKS, recordings={"hover": recording}
    )
    assert list(results) == ["hover"]
    hover = results["hover"]
    # Every tick one count, each the sum of its parts, all ACTIVE with a step.
    assert hover.tick.size == TICKS and hover.stepped.all()
    assert hover.modes == ["ACTIVE"] * TICKS
    np.testing.assert_allclose(hover.tick, hover.daemon + hover.controller)
    harness = float(max(hover.harness.values()))
    assert 100 < harness < 50_000  # ctypes and Python calls, not a tick
    # Each part a tick's work, well above the harness (a hover step is ~70 k instructions).
    assert np.all(hover.controller > 3 * harness) and np.all(hover.daemon > 10 * harness)
    assert hover.figures("tick")["ticks"] == TICKS
    # The manifest: ticks 0 … TICKS−1, each before, step, after, one dump each, in order.
    parts = [
        (s["tick"], s["kind"])
        for s in run.segments
        if s["scenario"] == "hover" and s["kind"] in instructions_daemon.PARTS
    ]
    assert parts == [(k, p) for k in range(TICKS) for p in ("before", "step", "after")]
    ids = [s["id"] for s in run.segments]
    assert ids == list(range(len(run.segments))) and run.instructions.size == len(ids)
    # The harness: 30 empty ticks per part, split and whole, after 10 discarded.
    kinds = [s["kind"] for s in run.segments]
    for part in instructions_daemon.PARTS:
        assert kinds.count(f"harness-{part}") == 30 and kinds.count(f"warmup-{part}") == 10


def test_bad_arguments_fail_before_anything_flies() -> None:
    with pytest.raises(ValueError, match="scenarios"):
        instructions_daemon.measure_daemon(None, ["orbit"], ticks=1)
    with pytest.raises(ValueError, match="ticks"):
        instructions_daemon.measure_daemon(None, ["hover"], ticks=-1)
