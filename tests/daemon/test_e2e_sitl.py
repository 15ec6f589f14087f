"""End to end: ``ihmpcd`` (the real CLI, real Controller) against ``ihmpc-sitl`` over a pty.

Each flight runs the SITL and the daemon as subprocesses, stops the daemon with SIGTERM
and then checks the daemon's tick log, .tlog and stderr. Tolerances are generous where
the machine is shared (2 cores), but real.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from daemon.supervisor import Mode
from daemon.ticklog import TickLog, read_tick_log

ROOT = Path(__file__).parents[2]
CONFIG = ROOT / "configs" / "flying_platform.toml"

pytestmark = pytest.mark.slow

if not (ROOT / "sitl" / "__main__.py").exists() or not (ROOT / "mpc" / "controller.py").exists():
    pytest.skip("ihmpc-sitl or mpc.Controller not available", allow_module_level=True)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def write_config(path: Path, **overrides: dict[str, Any]) -> Path:
    """The project config with some daemon keys replaced (a flat TOML writer)."""
    doc = tomllib.loads(CONFIG.read_text())
    for table, keys in overrides.items():
        doc.setdefault(table, {}).update(keys)
    lines = []
    for table, keys in doc.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in keys.items()]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


@dataclass
class Flight:
    rc: int
    stderr: str
    log: TickLog
    tlog: Path
    sitl_out: str


def _wait_for(path: Path, timeout_s: float) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"{path} did not appear")
        time.sleep(0.02)


def _start_sitl(link: Path, out: Path, *args: str) -> subprocess.Popen[bytes]:
    with open(out, "ab") as f:
        return subprocess.Popen(
            [sys.executable, "-m", "sitl", "--link", str(link), *args],
            cwd=ROOT,
            stdout=f,
            stderr=subprocess.STDOUT,
        )


def fly(
    tmp: Path,
    *,
    sitl_args: list[list[str]],
    daemon_after_s: float,
    overrides: dict[str, dict[str, Any]] | None = None,
    between_s: float = 1.0,
) -> Flight:
    """Start the SITL (once per ``sitl_args`` entry, one after the other on the same link)
    and the daemon; SIGTERM the daemon ``daemon_after_s`` after the last SITL exits."""
    link = tmp / "link"
    logs = tmp / "logs"
    cfg = write_config(
        tmp / "fly.toml",
        offboard={"enable": True},
        loop={"status_period_s": 0.5},
        **(overrides or {}),
    )
    sitl_out = tmp / "sitl.out"
    sitl = _start_sitl(link, sitl_out, *sitl_args[0])
    _wait_for(link, 20)
    daemon = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "daemon",
            "--config",
            str(cfg),
            "--device",
            str(link),
            "--log-dir",
            str(logs),
        ],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        for k, args in enumerate(sitl_args):
            if k:
                time.sleep(between_s)  # the pty is gone meanwhile
                sitl = _start_sitl(link, sitl_out, *args)
            assert sitl.wait(timeout=60) == 0, sitl_out.read_text()[-3000:]
        time.sleep(daemon_after_s)
        daemon.send_signal(signal.SIGTERM)
        _, err = daemon.communicate(timeout=20)
    finally:
        for p in (sitl, daemon):
            if p.poll() is None:
                p.kill()
                p.wait()
    ticks = list(logs.glob("*.ihtl"))
    tlogs = list(logs.glob("*.tlog"))
    assert len(ticks) == 1 and len(tlogs) == 1
    return Flight(
        daemon.returncode, err.decode(), read_tick_log(ticks[0]), tlogs[0], sitl_out.read_text()
    )


def _summary(stderr: str) -> dict[str, float]:
    m = re.search(r"summary: (.*)", stderr)
    assert m, stderr[-3000:]
    toks = m.group(1).replace(" ms", "").split()
    return {toks[i]: float(toks[i + 1]) for i in range(0, len(toks) - 1, 2)}


def _runs(mask: np.ndarray[Any, Any]) -> list[tuple[int, int]]:
    """Index ranges [a, b) where mask is true."""
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


@pytest.fixture(scope="module")
def hover(tmp_path_factory: pytest.TempPathFactory) -> Flight:
    tmp = tmp_path_factory.mktemp("hover")
    return fly(
        tmp,
        sitl_args=[["--scenario", "hover", "--duration", "5", "--corrupt-rate", "0.0005"]],
        daemon_after_s=0.3,
    )


def test_hover_reaches_active_and_holds_position(hover: Flight) -> None:
    r = hover.log.records
    assert hover.rc == 0, hover.stderr[-3000:]
    assert hover.log.ignored_bytes == 0
    modes = [Mode(m) for m in r["mode"]]
    assert Mode.ACTIVE in modes
    first = modes.index(Mode.ACTIVE)
    assert set(modes[:first]) <= {Mode.WAIT_LINK, Mode.WAIT_STATE}
    active = r[(r["mode"] == Mode.ACTIVE) & (r["sent"] == 1)]
    assert len(active) > 400
    # Closed loop: the SITL applies our setpoints after OFFBOARD (≈ 1 s of streaming).
    assert "OFFBOARD" in hover.sitl_out
    late = active[-300:]
    err = late["state"][:, :3] - late["reference"][:, :3]
    rms = np.sqrt((err**2).mean(axis=0))
    assert (rms < 0.05).all(), rms
    assert np.isfinite(late["u"]).all() and (np.abs(late["actuators"]) <= 1).all()
    assert (late["certified"] == 1).mean() > 0.9


def test_setpoint_rate_is_100_hz_with_garbage_on_the_line(hover: Flight) -> None:
    r = hover.log.records
    s = _summary(hover.stderr)
    assert s["crc"] > 0 or s["garbage"] > 0  # the line was corrupted
    sent = r[r["sent"] == 1]
    (a, b) = max(_runs(r["sent"] == 1), key=lambda ab: ab[1] - ab[0])
    run = r[a:b]
    span = run["t_s"][-1] - run["t_s"][0]
    rate = (len(run) - 1) / span
    print(
        f"setpoint rate {rate:.2f} Hz over {span:.2f} s, {len(sent)} setpoints,"
        f" lateness p50 {np.median(run['lateness_s']) * 1e3:.2f} ms"
        f" p99 {np.percentile(run['lateness_s'], 99) * 1e3:.2f} ms,"
        f" latency p50 {np.nanmedian(run['latency_s']) * 1e3:.2f} ms, missed {s['missed']:.0f}"
    )
    # The grid itself is exactly 100 Hz: setpoints plus counted missed ticks (the rate, the
    # lateness and the latency are timing targets: `ihmpc fly --scenario hover --duration 10`
    # measures them, docs/flights.md; a wall-clock assert on this shared 2-core machine flakes).
    missed = int(run["missed"][1:].sum())
    assert (len(run) - 1 + missed) / span == pytest.approx(100.0, rel=0.002)
    # Never bunched: each tick has its own deadline on the grid, a late tick is followed by the
    # next deadline's (its index counts the missed ones), never by catch-up ticks.
    steps = np.diff(run["tick"].astype(np.int64))
    assert np.array_equal(steps, 1 + run["missed"][1:].astype(np.int64))
    # Group 0 then group 1, every tick, in the .tlog (mavlogdump's format).
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(hover.tlog))
    groups = []
    while (m := mlog.recv_match(type="SET_ACTUATOR_CONTROL_TARGET")) is not None:
        groups.append(m.group_mlx)
    assert len(groups) >= 2 * len(sent) - 2
    assert groups[: 2 * 50] == [0, 1] * 50


def test_sigterm_leaves_readable_log_and_exit_0(hover: Flight) -> None:
    assert hover.rc == 0
    assert "stopping: setpoint stream ends now" in hover.stderr
    assert len(hover.log.records) > 500 and hover.log.ignored_bytes == 0
    assert hover.log.header["period_s"] == pytest.approx(0.01)


@pytest.fixture(scope="module")
def dropout(tmp_path_factory: pytest.TempPathFactory) -> Flight:
    tmp = tmp_path_factory.mktemp("dropout")
    # 200 ms without state from t = 2 s; hold at most 0.1 s, so HOLD → FAILSAFE → ACTIVE.
    # Then the SITL exits (pty closed) and a new one opens the same path: reconnect.
    return fly(
        tmp,
        sitl_args=[
            ["--scenario", "link_dropout", "--duration", "3"],
            ["--scenario", "hover", "--duration", "1.5"],
        ],
        daemon_after_s=0.2,
        overrides={"supervisor": {"hold_max_s": 0.1}},
    )


def test_stale_state_hold_failsafe_active(dropout: Flight) -> None:
    r = dropout.log.records
    assert dropout.rc == 0, dropout.stderr[-3000:]
    modes = r["mode"]
    changes = [int(m) for k, m in enumerate(modes) if k == 0 or m != modes[k - 1]]
    names = [Mode(m).name for m in changes]
    # On a loaded machine a late state message can cause a short HOLD that recovers on its own
    # (HOLD → ACTIVE); the dropout must show HOLD → FAILSAFE → ACTIVE once.
    triples = [names[i : i + 3] for i in range(len(names) - 2)]
    assert ["HOLD", "FAILSAFE", "ACTIVE"] in triples, names
    # The HOLD that ended in FAILSAFE applied the prediction; FAILSAFE streamed nothing.
    holds = _runs(modes == Mode.HOLD)
    (a, b) = next((a, b) for a, b in holds if b < len(modes) and modes[b] == Mode.FAILSAFE)
    hold = r[a:b]
    assert (hold["sent"] == 1).all() and (hold["status"] == 6).all()
    assert np.isfinite(hold["u"]).all()
    fs = r[modes == Mode.FAILSAFE]
    assert len(fs) > 0 and (fs["sent"] == 0).all()
    held = r["t_s"][b] - r["t_s"][a]
    assert 0.09 <= held <= 0.13, held
    assert "ihmpcd HOLD" in dropout.stderr or "HOLD" in dropout.stderr


def test_pty_closed_and_reopened_reconnects(dropout: Flight) -> None:
    r = dropout.log.records
    s = _summary(dropout.stderr)
    assert s["connects"] >= 2
    assert "link lost" in dropout.stderr
    modes = r["mode"]
    active_runs = _runs(modes == Mode.ACTIVE)
    # ACTIVE again after the second SITL came up (after a WAIT_LINK).
    wl = np.flatnonzero(modes == Mode.WAIT_LINK)
    assert len(wl) and any(a > wl[wl > 10][0] for a, _ in active_runs if len(wl[wl > 10]))
