"""What MAVProxy sees of ``ihmpc-sitl``: parameters, version, modes, arming, status, battery.

Starts ``ihmpc-sitl`` in real time (``--scenario hover --start hover``: in the air, armed,
AUTO_LOITER) with its own temporary folder, puts a :class:`MavlinkTap` between it and MAVProxy
and drives ``mavproxy.py`` through its standard input, as a user at its prompt would: each
command is written to its stdin and its output is read until an expected line (a regular
expression) or the step's time limit. One line per step (``PASS``/``FAIL``/``TIMEOUT``/``SKIP``/
``CLIENT``, with the figures parsed from MAVProxy's output), what MAVProxy sent (from the tap),
a summary; exit 0 only if every step passed (``CLIENT`` steps aside), 1 if one did not, 3 when
the global limit was reached. MAVProxy and the SITL are stopped at the end whatever happened.

Headless: ``--daemon`` and ``--non-interactive`` make MAVProxy ignore its stdin (only ``--cmd``
at start-up, no way to wait for an answer), so the check keeps the interactive shell and feeds
it through a pipe (``input()`` reads a pipe as well as a terminal; end of file stops MAVProxy).
``--state-basedir`` and ``--aircraft`` put its logs (``flight.tlog``) and state in the check's
folder, and so does ``HOME`` (MAVProxy's ``~/.mavproxy`` with its start-up script, and the
``~/.config`` and ``~/.tilecache`` it makes). Usage and today's results: docs/interop.md.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _harness import (  # the script's own folder, added just above
    DEFAULT_SITL,
    MavlinkTap,
    Report,
    Sitl,
    SitlError,
    SitlSource,
    Watchdog,
    which,
    workdir,
)

# MAVProxy's prompt is the mode name followed by "> "; it prefixes whatever is printed next.
_PROMPT = re.compile(r"^(?:(?:[A-Z][A-Z0-9_]*|MAV)> )+")
_ACK = r"Got COMMAND_ACK: {cmd}: (\w+)"
_REFUSALS = ("TEMPORARILY_REJECTED", "DENIED", "FAILED")
PX4_MODES = {"LOITER": (4, 3), "LAND": (4, 6)}  # AUTO_LOITER ("Hold"), AUTO_LAND
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
LANDED_STATES = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}


class Mavproxy:
    """``mavproxy.py`` as a child process with a pipe on its stdin and its output collected.

    Parameters
    ----------
    master
        The pty to open (``--master``).
    work
        Its ``--state-basedir`` and current folder.
    """

    def __init__(self, master: str, *, work: Path, baud: int, exe: str) -> None:
        self.command = [
            exe, f"--master={master}", f"--baudrate={baud}", f"--state-basedir={work}",
            "--aircraft=mavproxy",
        ]  # fmt: skip
        env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}  # no GUI modules
        env["MPLBACKEND"] = "Agg"
        # MAVProxy makes ~/.mavproxy and runs ~/.mavproxy/mavinit.scr whatever --state-basedir
        # says: a HOME of its own keeps it out of the user's and a user's script out of the check.
        env["HOME"] = str(work)
        self.proc = subprocess.Popen(
            self.command,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            cwd=work,
            env=env,
            start_new_session=True,
        )
        self.lines: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        self._log = (work / "mavproxy.out").open("w")
        self._t0 = time.monotonic()
        self._reader = threading.Thread(target=self._read, name="mavproxy-out", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            text = raw.decode(errors="replace").rstrip("\r\n")
            line = _PROMPT.sub("", text)
            t_s = time.monotonic() - self._t0
            with self._cond:
                self.lines.append((t_s, line))
                self._log.write(f"{t_s:8.3f} {text}\n")
                self._log.flush()
                self._cond.notify_all()

    def mark(self) -> int:
        with self._cond:
            return len(self.lines)

    def send(self, command: str) -> int:
        """Write one command line; returns the output mark to search from."""
        mark = self.mark()
        with self._cond:
            self._log.write(f"{time.monotonic() - self._t0:8.3f} >>> {command}\n")
        assert self.proc.stdin is not None
        with contextlib.suppress(BrokenPipeError, OSError):
            self.proc.stdin.write((command + "\n").encode())
            self.proc.stdin.flush()
        return mark

    def expect(self, pattern: str, timeout_s: float, since: int = 0) -> re.Match[str] | None:
        """The first output line from ``since`` on matching ``pattern``, waited for."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        i = since
        with self._cond:
            while True:
                while i < len(self.lines):
                    m = regex.search(self.lines[i][1])
                    if m is not None:
                        return m
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    return None
                self._cond.wait(min(left, 0.2))

    def output(self, since: int, limit: int = 6) -> str:
        """Up to ``limit`` output lines from ``since`` on, joined (for a step's detail)."""
        with self._cond:
            lines = [line for _, line in self.lines[since:] if line.strip()]
        return " | ".join(lines[:limit]) if lines else "(no output)"

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """End of file on its stdin (its own way out), then SIGTERM, then SIGKILL, by pid."""
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            if sig is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, sig)  # its own session: MAVProxy and its helpers
            try:
                self.proc.wait(timeout_s)
                break
            except subprocess.TimeoutExpired:
                continue
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # helpers left in its session
        self._reader.join(2.0)
        with contextlib.suppress(Exception):
            self._log.close()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL its session and reap it (the watchdog's clean-up)."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(2.0)


class Steps:
    """The steps, in order, each a command and the line expected from MAVProxy."""

    def __init__(
        self, args: argparse.Namespace, report: Report, mp: Mavproxy, sitl: Sitl, tap: MavlinkTap
    ) -> None:
        self.args = args
        self.report = report
        self.mp = mp
        self.sitl = sitl
        self.tap = tap
        self.tmo = args.step_timeout
        self._death_reported = False

    # -- helpers

    def add(self, name: str, verdict: str, detail: str, t0: float) -> bool:
        ok = self.report.add(name, verdict, detail, time.monotonic() - t0)
        if not self.sitl.alive() and not self._death_reported:
            self._death_reported = True
            errors = self.sitl.stderr_grep(r"^\w*(Error|Exception)\b")
            self.report.add(
                f"sitl: still running after '{name}'",
                "FAIL",
                f"exit status {self.sitl.proc.returncode}" + (f": {errors[-1]}" if errors else ""),
            )
        return ok

    def dead(self, name: str) -> bool:
        if self.sitl.alive() and self.mp.proc.poll() is None:
            return False
        who = "the SITL" if not self.sitl.alive() else "MAVProxy"
        self.report.add(name, "SKIP", f"{who} is not running")
        return True

    def command(
        self, name: str, command: str, pattern: str, *, timeout_s: float | None = None
    ) -> tuple[re.Match[str] | None, int, float]:
        """Send ``command``, wait for ``pattern``; returns (match, output mark, start time)."""
        t0 = time.monotonic()
        mark = self.mp.send(command)
        match = self.mp.expect(pattern, self.tmo if timeout_s is None else timeout_s, mark)
        return match, mark, t0

    def ack_step(
        self, name: str, command: str, cmd_name: str, *, want: tuple[str, ...] = ("ACCEPTED",)
    ) -> str | None:
        """A command answered by COMMAND_ACK; PASS if the result is one of ``want``."""
        if self.dead(name):
            return None
        match, mark, t0 = self.command(name, command, _ACK.format(cmd=cmd_name))
        if match is None:
            self.add(name, "TIMEOUT", f"no COMMAND_ACK; MAVProxy: {self.mp.output(mark)}", t0)
            return None
        result = match.group(1)
        text = f"COMMAND_ACK {cmd_name}: {result}; MAVProxy: {self.mp.output(mark)}"
        self.add(name, "PASS" if result in want else "FAIL", text, t0)
        return result

    def last_message(self, msg_type: str) -> str | None:
        """``status TYPE``: the last message of that type MAVProxy has, as it prints it."""
        match, _, _ = self.command(
            "", f"status {msg_type}", rf"\d+: {msg_type} \{{(.*)\}}", timeout_s=3
        )
        return match.group(1) if match is not None else None

    @staticmethod
    def field(body: str, name: str) -> float | None:
        m = re.search(rf"\b{name} : (-?[\d.eE+-]+|nan)", body)
        return float(m.group(1)) if m is not None else None

    def armed(self) -> bool | None:
        body = self.last_message("HEARTBEAT")
        base = self.field(body, "base_mode") if body else None
        return None if base is None else bool(int(base) & MAV_MODE_FLAG_SAFETY_ARMED)

    def set_mode(self, name: str, mode: str) -> bool:
        """DO_SET_MODE with PX4's custom main/sub mode through MAVProxy's ``long`` command."""
        main, sub = PX4_MODES[mode]
        command = f"long DO_SET_MODE {MAV_MODE_FLAG_CUSTOM_MODE_ENABLED} {main} {sub}"
        result = self.ack_step(f"{name} ({command})", command, "DO_SET_MODE")
        return result == "ACCEPTED"

    # -- the sequence

    def run(self) -> None:
        if not self.connect():
            return
        self.version()
        self.params()
        self.telemetry()
        self.modes()
        self.arming()

    def connect(self) -> bool:
        t0 = time.monotonic()
        name = "connect: Detected vehicle"
        m = self.mp.expect(r"Detected vehicle (\d+):(\d+) on link", self.args.connect_timeout)
        if m is None:
            self.add(name, "TIMEOUT", f"MAVProxy: {self.mp.output(0, 10)}", t0)
            return False
        self.add(name, "PASS", f"system {m.group(1)} component {m.group(2)}", t0)
        t0 = time.monotonic()
        mode = self.mp.expect(r"^Mode (\w+)", 5)
        armed = self.mp.expect(r"^(ARMED|DISARMED)$", 5)
        got = f"mode {mode.group(1) if mode else '?'}, {armed.group(1) if armed else '?'}"
        ok = mode is not None and mode.group(1) == "LOITER" and armed is not None
        ok = ok and armed.group(1) == "ARMED"  # type: ignore[union-attr]
        self.add("connect: mode and arming (HEARTBEAT)", "PASS" if ok else "FAIL", got, t0)
        return True

    def version(self) -> None:
        name = "version (REQUEST_MESSAGE AUTOPILOT_VERSION)"
        if self.dead(name):
            return
        t0 = time.monotonic()
        mark = self.mp.send("version")
        deadline = time.monotonic() + self.tmo
        while time.monotonic() < deadline and not self.tap.select("<", "AUTOPILOT_VERSION"):
            time.sleep(0.2)
        body = self.last_message("AUTOPILOT_VERSION")
        acks = [
            r.text.split(": ", 1)[1] for r in self.tap.select("<", "COMMAND_ACK", "REQUEST_MESSAGE")
        ]
        if body is None:
            self.add(
                name,
                "FAIL",
                f"no AUTOPILOT_VERSION; SITL acks: {acks[-3:]}; MAVProxy: {self.mp.output(mark)}",
                t0,
            )
            return
        sw = self.field(body, "flight_sw_version")
        detail = body
        if sw is not None:
            v = int(sw)
            detail = (
                f"flight_sw_version {v >> 24}.{(v >> 16) & 255}.{(v >> 8) & 255} ({v:#x}); {body}"
            )
        self.add(name, "PASS", detail, t0)

    def params(self) -> None:
        tmo = self.tmo
        name = "param fetch (Received N parameters)"
        if not self.dead(name):
            m, mark, t0 = self.command(
                name, "param fetch", r"Received (\d+) parameters", timeout_s=self.args.param_timeout
            )
            if m is None:
                self.add(name, "TIMEOUT", f"MAVProxy: {self.mp.output(mark, 8)}", t0)
            else:
                self.add(name, "PASS" if int(m.group(1)) > 0 else "FAIL", m.group(0), t0)
        name = "param status (Have N/N params)"
        if not self.dead(name):
            m, mark, t0 = self.command(name, "param status", r"Have (\d+)/(\d+) params")
            if m is None:
                self.add(name, "TIMEOUT", self.mp.output(mark), t0)
            else:
                have, count = int(m.group(1)), int(m.group(2))
                ok = count > 0 and have == count
                self.add(name, "PASS" if ok else "FAIL", m.group(0), t0)

        def fetch_one(param: str) -> float | None:
            name = f"param fetch {param}"
            if self.dead(name):
                return None
            m, mark, t0 = self.command(name, f"param fetch {param}", rf"^{param} = (\S+)")
            if m is None:
                self.add(name, "TIMEOUT", f"no PARAM_VALUE; MAVProxy: {self.mp.output(mark)}", t0)
                return None
            self.add(name, "PASS", m.group(0), t0)
            return float(m.group(1))

        loss_t = fetch_one("COM_OF_LOSS_T")
        name = "param show COM_OF_LOSS_T"
        if not self.dead(name):
            m, mark, t0 = self.command(
                name, "param show COM_OF_LOSS_T", r"^COM_OF_LOSS_T\s+(\S+)", timeout_s=3
            )
            if m is None:
                self.add(
                    name, "FAIL", f"not in MAVProxy's table; MAVProxy: {self.mp.output(mark)}", t0
                )
            else:
                self.add(name, "PASS", m.group(0), t0)
        name = "param set COM_OF_LOSS_T, fetch back, restore"
        if loss_t is None:
            self.report.add(name, "SKIP", "COM_OF_LOSS_T not read")
        elif not self.dead(name):
            new = 1.5 if abs(loss_t - 1.5) > 1e-3 else 1.25
            t0 = time.monotonic()
            mark = self.mp.send(f"param set COM_OF_LOSS_T {new}")
            refused = self.mp.expect(r"Unable to find parameter|Failed to set", 2, mark)
            time.sleep(1.0)
            m, _, _ = self.command(name, "param fetch COM_OF_LOSS_T", r"^COM_OF_LOSS_T = (\S+)")
            self.mp.send(f"param set COM_OF_LOSS_T {loss_t}")
            if m is None:
                self.add(f"{name} ({loss_t:g} -> {new:g})", "TIMEOUT", self.mp.output(mark), t0)
            else:
                got = float(m.group(1))
                ok = abs(got - new) < 1e-4 and refused is None
                self.add(
                    f"{name} ({loss_t:g} -> {new:g})",
                    "PASS" if ok else "FAIL",
                    f"read back {got}; {self.mp.output(mark)}",
                    t0,
                )
        fetch_one("MIS_TAKEOFF_ALT")
        fetch_one("SYS_AUTOSTART")
        del tmo

    def telemetry(self) -> None:
        name = "status (messages MAVProxy has received)"
        if not self.dead(name):
            m, mark, t0 = self.command(
                name, "status", r"Counters: MasterIn:\[(\d+)\] MasterOut:(\d+)"
            )
            time.sleep(0.5)
            types = sorted(
                {
                    mm.group(1)
                    for _, line in self.mp.lines[mark:]
                    if (mm := re.match(r"\d+: ([A-Z0-9_]+) \{", line))
                }
            )
            if m is None:
                self.add(name, "TIMEOUT", self.mp.output(mark), t0)
            else:
                ok = {"HEARTBEAT", "SYS_STATUS"} <= set(types)
                self.add(
                    name,
                    "PASS" if ok else "FAIL",
                    f"in {m.group(1)} out {m.group(2)}; types: {' '.join(types)}",
                    t0,
                )
        name = "bat (battery)"
        if not self.dead(name):
            m, mark, t0 = self.command(
                name, "bat", r"Flight battery:\s+(\d+)%|No battery information"
            )
            if m is None:
                self.add(name, "TIMEOUT", self.mp.output(mark), t0)
            else:
                ok = m.group(1) is not None
                self.add(name, "PASS" if ok else "FAIL", f"{m.group(0)} (from BATTERY_STATUS)", t0)
        for msg_type, why in (
            ("EXTENDED_SYS_STATE", "landed_state"),
            ("BATTERY_STATUS", "battery"),
            ("LOCAL_POSITION_NED", "position"),
            ("GLOBAL_POSITION_INT", "global position"),
        ):
            name = f"status {msg_type} ({why})"
            if self.dead(name):
                continue
            t0 = time.monotonic()
            body = self.last_message(msg_type)
            if body is None:
                self.add(name, "FAIL", f"MAVProxy has no {msg_type}", t0)
                continue
            detail = body
            if msg_type == "EXTENDED_SYS_STATE":
                state = self.field(body, "landed_state")
                label = LANDED_STATES.get(int(state)) if state is not None else None
                detail = f"landed_state {label}; {body}"
                if label != "IN_AIR":
                    self.add(name, "FAIL", detail + " (expected IN_AIR)", t0)
                    continue
            self.add(name, "PASS", detail, t0)

    def modes(self) -> None:
        name = "mode (list)"
        if not self.dead(name):
            m, mark, t0 = self.command(name, "mode", r"Available modes:\s+(.*)")
            if m is None:
                self.add(name, "TIMEOUT", self.mp.output(mark), t0)
            else:
                self.add(name, "PASS", m.group(1), t0)
        name = "mode LOITER (MAVProxy's own mode command)"
        if not self.dead(name):
            m, mark, t0 = self.command(
                name, "mode LOITER", _ACK.format(cmd="DO_SET_MODE") + r"|ERROR in command .*"
            )
            if m is None:
                self.add(name, "TIMEOUT", self.mp.output(mark), t0)
            elif m.group(0).startswith("ERROR"):
                self.add(
                    name,
                    "CLIENT",
                    f"{m.group(0)} (MAVProxy sent nothing: for a PX4, pymavlink's mode_mapping()"
                    " gives (base, main, sub) tuples, which its set_mode() passes as param1)",
                    t0,
                )
            else:
                self.add(name, "PASS" if m.group(1) == "ACCEPTED" else "FAIL", m.group(0), t0)
        self.set_mode("hold", "LOITER")

    def arming(self) -> None:
        land_tmo = self.args.land_timeout
        self.ack_step(
            "disarm in the air is refused", "disarm", "COMPONENT_ARM_DISARM", want=_REFUSALS
        )
        name = "still armed after the refused disarm (HEARTBEAT)"
        if not self.dead(name):
            t0 = time.monotonic()
            armed = self.armed()
            self.add(name, "PASS" if armed else "FAIL", f"armed {armed}", t0)
        landing = self.set_mode("land", "LAND")
        name = "landed and disarmed by the autopilot (DISARMED)"
        if landing and not self.dead(name):
            t0 = time.monotonic()
            m = self.mp.expect(r"^DISARMED$", land_tmo, self.mp.mark())
            if m is None and self.armed() is False:
                m = re.match(".*", "DISARMED (HEARTBEAT)")
            self.add(
                name,
                "PASS" if m else "TIMEOUT",
                m.group(0) if m else f"still armed after {land_tmo:.0f} s",
                t0,
            )
            on_ground = m is not None
        else:
            if not landing:
                self.report.add(name, "SKIP", "land refused")
            on_ground = False
        if not on_ground:
            for what in ("arm throttle (on the ground)", "takeoff 1.5", "disarm"):
                self.report.add(what, "SKIP", "not on the ground")
            return
        result = self.ack_step(
            "arm throttle (on the ground)", "arm throttle", "COMPONENT_ARM_DISARM"
        )
        if result != "ACCEPTED":
            self.report.add("takeoff", "SKIP", "not armed")
            self.ack_step("disarm (on the ground)", "disarm", "COMPONENT_ARM_DISARM")
            return
        alt = self.args.takeoff_alt
        result = self.ack_step(f"takeoff {alt}", f"takeoff {alt}", "NAV_TAKEOFF")
        airborne = False
        if result == "ACCEPTED":
            name = "climbing after takeoff (LOCAL_POSITION_NED z)"
            t0 = time.monotonic()
            deadline = t0 + land_tmo
            z = None
            while time.monotonic() < deadline and not self.dead(name):
                body = self.last_message("LOCAL_POSITION_NED")
                z = self.field(body, "z") if body else None
                if z is not None and z < -0.5 * alt:
                    airborne = True
                    break
                time.sleep(0.5)
            self.add(name, "PASS" if airborne else "TIMEOUT", f"z {z} m (NED)", t0)
        if airborne:
            self.ack_step(
                "disarm in the air (after takeoff) is refused",
                "disarm",
                "COMPONENT_ARM_DISARM",
                want=_REFUSALS,
            )
            if self.set_mode("land after takeoff", "LAND"):
                name = "landed and disarmed after takeoff (DISARMED)"
                t0 = time.monotonic()
                m = self.mp.expect(r"^DISARMED$", land_tmo, self.mp.mark())
                self.add(name, "PASS" if m else "TIMEOUT", m.group(0) if m else "still armed", t0)
        else:
            self.ack_step("disarm (on the ground)", "disarm", "COMPONENT_ARM_DISARM")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sitl", default=str(DEFAULT_SITL), help="ihmpc-sitl executable")
    parser.add_argument("--sitl-rev", metavar="REV", help="run the SITL of this git revision")
    parser.add_argument("--mavproxy", default=which("mavproxy.py"), help="mavproxy.py to run")
    parser.add_argument("--baud", type=int, default=921600)
    parser.add_argument("--duration", type=float, default=3600.0, help="SITL --duration, s")
    parser.add_argument("--step-timeout", type=float, default=10.0, help="s per step")
    parser.add_argument("--connect-timeout", type=float, default=20.0, help="s")
    parser.add_argument("--param-timeout", type=float, default=45.0, help="s for param fetch")
    parser.add_argument("--land-timeout", type=float, default=20.0, help="s to land / climb")
    parser.add_argument("--takeoff-alt", type=float, default=1.5, help="m")
    parser.add_argument("--timeout", type=float, default=420.0, help="s for the whole check")
    parser.add_argument("--keep", metavar="DIR", help="keep the logs (SITL, tap, MAVProxy)")
    args = parser.parse_args(argv)

    report = Report("mavproxy_check")
    watchdog = Watchdog(args.timeout, report)
    with workdir(args.keep, "interop-mavproxy-", watchdog) as work:
        run(args, report, watchdog, work)
    watchdog.cancel()
    print(report.summary(), flush=True)
    return report.exit_status()


def run(args: argparse.Namespace, report: Report, watchdog: Watchdog, work: Path) -> None:
    try:
        source = SitlSource.from_args(args.sitl_rev, args.sitl, work)
        sitl = Sitl(
            ["--scenario", "hover", "--start", "hover", "--duration", str(args.duration),
             "--baud", str(args.baud)],
            workdir=work,
            source=source,
        )  # fmt: skip
    except (SitlError, OSError, subprocess.CalledProcessError) as exc:
        report.add("sitl: start", "FAIL", str(exc))
        return
    watchdog.on_expiry(sitl.kill)
    report.note(f"SITL code: {source.label}")
    report.note(f"SITL: {' '.join(sitl.command)}")
    report.note(f"SITL says: {sitl.banner}")
    tap = MavlinkTap(sitl.pty, transcript=work / "tap.log")
    watchdog.on_expiry(tap.close)
    mp: Mavproxy | None = None
    try:
        version = importlib.metadata.version("MAVProxy")
        report.note(
            f"client: MAVProxy {version}, pymavlink {importlib.metadata.version('pymavlink')}"
        )
        mp = Mavproxy(tap.client_path, work=work, baud=args.baud, exe=args.mavproxy)
        watchdog.on_expiry(mp.kill)
        report.note(f"MAVProxy: {' '.join(mp.command)}")
        Steps(args, report, mp, sitl, tap).run()
    finally:
        if mp is not None:
            rc = mp.stop()
            report.note(f"MAVProxy exit status {rc} (it exits 1 on end of input)")
        alive = sitl.alive()
        rc = sitl.stop()
        report.add(
            "sitl: still alive at the end, clean stop",
            "PASS" if alive and rc == 0 else "FAIL",
            f"alive {alive}, exit status after SIGTERM {rc}; {sitl.stderr_tail()}",
        )
        for line in sitl.stderr_grep(r"STATUSTEXT|mode .* -> |Traceback"):
            report.note(f"SITL log: {line}")
        for line in tap.summary_lines():
            report.note(f"tap: {line}")
        tap.close()
        tlogs = sorted(work.glob("mavproxy/logs/*/*/flight.tlog"))
        if tlogs:
            report.note(f"MAVProxy's tlog: {tlogs[-1]} ({tlogs[-1].stat().st_size} bytes)")
        report.note(f"files: {work}")


if __name__ == "__main__":
    sys.exit(main())
