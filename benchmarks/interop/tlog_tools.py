"""pymavlink's ``mavloss.py`` and ``mavflightmodes.py`` on the daemon's .tlog of a lockstep flight.

Flies ``ihmpc fly --scenario hover --lockstep --duration 5 --log-dir DIR`` (``ihmpc-sitl`` and
``ihmpcd`` on a pty; the daemon records the link both ways in ``DIR/ihmpcd-*.tlog``), runs the
two tools on that .tlog, prints their output, and judges it:

* ``mavloss.py``: the ``Total: N packets, L lost P%`` line must say 0 lost (MAVLink 2 sequence
  numbers per system/component; a lockstep flight at 921600 baud drops nothing);
* ``mavflightmodes.py``: OFFBOARD must be among its modes, and its time in OFFBOARD must be the
  flight's ``--duration``. It prints whole seconds and extrapolates the last mode's time from the
  file size, so the check also measures OFFBOARD itself from the .tlog (first HEARTBEAT of the
  autopilot in OFFBOARD to the last frame; the daemon stamps a lockstep .tlog on the simulation's
  clock, docs/daemon.md) and compares it with the SITL's own ``offboard_engaged`` event. The
  autopilot's HEARTBEAT is 1 Hz, so the .tlog sees the switch up to 1 s late: the tolerance is
  one heartbeat period below, 0.1 s above.

``--tlog FILE`` runs the tools on given files instead of flying (e.g. MAVProxy's
``flight.tlog`` from ``mavproxy_check.py --keep DIR``); the OFFBOARD checks are then skipped.
Exit status: 0 when every step passed, 1 otherwise, 3 at the global time limit.
Usage and today's results: docs/interop.md.
"""

from __future__ import annotations

import argparse
import csv
import re
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _harness import DEFAULT_SITL, Report, SitlSource, Watchdog, which, workdir

HEARTBEAT_PERIOD_S = 1.0  # the SITL's HEARTBEAT stream (docs/sitl.md)


def run_tool(report: Report, name: str, command: list[str], timeout_s: float) -> str | None:
    """Run one tool; its output is printed indented; returns it, or None (step failed)."""
    t0 = time.monotonic()
    report.note(f"$ {' '.join(command)}")
    try:
        proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        report.add(name, "TIMEOUT", f"no end within {timeout_s:.0f} s", time.monotonic() - t0)
        return None
    except OSError as exc:
        report.add(name, "FAIL", str(exc), time.monotonic() - t0)
        return None
    for line in (proc.stdout + proc.stderr).splitlines():
        report.note(f"  {line}")
    if proc.returncode != 0:
        report.add(name, "FAIL", f"exit status {proc.returncode}", time.monotonic() - t0)
        return None
    return proc.stdout


def offboard_from_tlog(path: Path) -> tuple[float | None, float, list[tuple[float, str]]]:
    """(OFFBOARD seconds from the first OFFBOARD HEARTBEAT of system 1 component 1 to the last
    frame, or None; the .tlog's span in seconds; the mode changes as (s from start, mode))."""
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path))
    first_s = last_s = None
    changes: list[tuple[float, str]] = []
    offboard_s = None
    mode = None
    while True:
        msg = mlog.recv_match()
        if msg is None:
            break
        ts = msg._timestamp
        first_s = ts if first_s is None else first_s
        last_s = ts
        if msg.get_type() != "HEARTBEAT" or (msg.get_srcSystem(), msg.get_srcComponent()) != (1, 1):
            continue
        new = mavutil.interpret_px4_mode(msg.base_mode, msg.custom_mode)
        if new != mode:
            mode = new
            changes.append((ts - first_s, new))
            if new == "OFFBOARD" and offboard_s is None:
                offboard_s = ts
    if first_s is None or last_s is None:
        return None, 0.0, changes
    span = last_s - first_s
    return (last_s - offboard_s if offboard_s is not None else None), span, changes


def engaged_from_events(path: Path) -> tuple[float | None, float | None]:
    """(sim time OFFBOARD engaged, sim time of the last truth row) from the SITL's logs."""
    engaged = None
    try:
        with path.open() as f:
            for row in csv.DictReader(f):
                if row["event"] == "offboard_engaged":
                    engaged = float(row["t_s"])
                    break
    except (OSError, KeyError, ValueError):
        return None, None
    end = None
    try:
        with (path.parent / "truth.csv").open() as f:
            for row in csv.DictReader(f):
                end = float(row["t_s"])
    except (OSError, KeyError, ValueError):
        pass
    return engaged, end


def fly(args: argparse.Namespace, report: Report, work: Path) -> Path | None:
    """``ihmpc fly``; returns the daemon's .tlog."""
    source = SitlSource.from_args(args.sitl_rev, args.sitl, work)
    log_dir = work / "flight"
    command = [
        *source.ihmpc_command(), "fly", "--scenario", args.scenario, "--lockstep",
        "--duration", str(args.duration), "--log-dir", str(log_dir),
    ]  # fmt: skip
    report.note(f"code: {source.label}")
    report.note(
        f"$ {' '.join(command)}"
        + (f"   (PYTHONPATH={source.pythonpath})" if source.pythonpath else "")
    )
    name = f"fly: ihmpc fly --scenario {args.scenario} --lockstep --duration {args.duration:g}"
    t0 = time.monotonic()
    try:
        proc = subprocess.run(
            command,
            capture_output=True,
            text=True,
            timeout=args.fly_timeout,
            env=source.env(),
            cwd=source.cwd,
        )
    except subprocess.TimeoutExpired:
        report.add(
            name, "TIMEOUT", f"no end within {args.fly_timeout:.0f} s", time.monotonic() - t0
        )
        return None
    for line in proc.stdout.splitlines():
        report.note(f"  {line}")
    if proc.returncode != 0:
        tail = " | ".join(proc.stderr.strip().splitlines()[-3:])
        report.add(name, "FAIL", f"exit status {proc.returncode}: {tail}", time.monotonic() - t0)
        return None
    tlogs = sorted(log_dir.glob("ihmpcd-*.tlog"))
    if not tlogs:
        report.add(name, "FAIL", f"no ihmpcd-*.tlog in {log_dir}", time.monotonic() - t0)
        return None
    report.add(
        name, "PASS", f"{tlogs[-1].name}, {tlogs[-1].stat().st_size} bytes", time.monotonic() - t0
    )
    return tlogs[-1]


def check(args: argparse.Namespace, report: Report, work: Path) -> None:
    if args.tlog:
        tlogs = [Path(t).resolve() for t in args.tlog]
        flown = False
    else:
        tlog = fly(args, report, work)
        if tlog is None:
            return
        tlogs = [tlog]
        flown = True
    for tlog in tlogs:
        label = tlog.name
        out = run_tool(
            report, f"mavloss.py {label}", [which("mavloss.py"), str(tlog)], args.tool_timeout
        )
        if out is not None:
            m = re.search(r"Total: (\d+) packets, (\d+) lost ([\d.]+)%", out)
            if m is None:
                report.add(f"mavloss.py {label}: 0 % loss", "FAIL", "no 'Total:' line")
            else:
                ok = int(m.group(2)) == 0 and int(m.group(1)) > 0
                report.add(f"mavloss.py {label}: 0 % loss", "PASS" if ok else "FAIL", m.group(0))
        out = run_tool(
            report,
            f"mavflightmodes.py {label}",
            [which("mavflightmodes.py"), str(tlog)],
            args.tool_timeout,
        )
        if not flown:
            if out is not None:
                # A ground station's own HEARTBEATs are in its tlog too: keep the changes only.
                modes: list[str] = []
                for mode in re.findall(r"MAV\.flightmode=(\S+)", out):
                    if not modes or modes[-1] != mode:
                        modes.append(mode)
                report.add(
                    f"mavflightmodes.py {label}: modes",
                    "PASS" if modes else "FAIL",
                    " -> ".join(modes),
                )
            continue
        want = args.duration
        low, high = want - HEARTBEAT_PERIOD_S - 0.1, want + 0.1
        if out is not None:
            m = re.search(r"^OFFBOARD\s+(\d+):(\d+):(\d+)\s+([\d.]+)%", out, re.MULTILINE)
            name = f"mavflightmodes.py {label}: OFFBOARD about {want:g} s"
            if m is None:
                report.add(name, "FAIL", "no OFFBOARD in 'Time per mode'")
            else:
                secs = int(m.group(1)) * 3600 + int(m.group(2)) * 60 + int(m.group(3))
                # whole seconds, truncated: [secs, secs + 1) must meet [low, high]
                ok = secs <= high and secs + 1 > low
                report.add(
                    name,
                    "PASS" if ok else "FAIL",
                    f"OFFBOARD {m.group(1)}:{m.group(2)}:{m.group(3)} ({m.group(4)} % of the log)",
                )
        offboard, span, changes = offboard_from_tlog(tlog)
        engaged, end = engaged_from_events(tlog.parent / "events.csv")
        sitl = ""
        if engaged is not None and end is not None:
            sitl = (
                f"; SITL (sim time): OFFBOARD engaged at {engaged:.3f} s, last row {end:.3f} s,"
                f" {end - engaged:.3f} s in OFFBOARD"
            )
        name = f"tlog {label}: OFFBOARD from the HEARTBEATs, within [{low:.1f}, {high:.1f}] s"
        changes_text = ", ".join(f"{mode} at {t:.2f} s" for t, mode in changes)
        if offboard is None:
            report.add(name, "FAIL", f"no OFFBOARD HEARTBEAT; modes: {changes_text}{sitl}")
        else:
            ok = low <= offboard <= high
            report.add(
                name,
                "PASS" if ok else "FAIL",
                f"{offboard:.3f} s of a {span:.3f} s log; modes: {changes_text}{sitl}",
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="hover")
    parser.add_argument("--duration", type=float, default=5.0, help="s in OFFBOARD")
    parser.add_argument("--sitl", default=str(DEFAULT_SITL), help=argparse.SUPPRESS)
    parser.add_argument("--sitl-rev", metavar="REV", help="fly the code of this git revision")
    parser.add_argument("--tlog", nargs="+", metavar="FILE", help="analyse these instead of flying")
    parser.add_argument("--keep", metavar="DIR", help="keep the flight's logs here")
    parser.add_argument("--fly-timeout", type=float, default=120.0, help="s")
    parser.add_argument("--tool-timeout", type=float, default=60.0, help="s per tool")
    parser.add_argument("--timeout", type=float, default=300.0, help="s for the whole check")
    args = parser.parse_args(argv)

    report = Report("tlog_tools")
    watchdog = Watchdog(args.timeout, report)
    with workdir(args.keep, "interop-tlog-", watchdog) as work:
        check(args, report, work)
        report.note(f"files: {work}")
    watchdog.cancel()
    print(report.summary(), flush=True)
    return report.exit_status()


if __name__ == "__main__":
    sys.exit(main())
