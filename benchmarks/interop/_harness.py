"""Shared pieces of the interoperability checks (docs/interop.md).

What ``mavsdk_check.py``, ``mavproxy_check.py`` and ``tlog_tools.py`` have in common:

* :class:`Sitl`: ``ihmpc-sitl`` as a child process in its own session, with its own folder for
  ``--link`` and ``--log-dir``; stopped with SIGTERM (then SIGKILL) by its pid, never by name.
* :class:`MavlinkTap`: a second pseudo-terminal between the client and the SITL that forwards
  the bytes unchanged and decodes a copy of each direction with pymavlink, so the report can say
  what the client asked for (commands and their retries, parameter requests, stream requests)
  and what the SITL answered. The client opens the tap's pty instead of the SITL's.
* :class:`Report`: one line per step (``PASS``, ``FAIL``, ``TIMEOUT``, ``SKIP``, ``CLIENT``) as
  it happens, a summary at the end and the exit status (0 only if every step passed, ``CLIENT``
  steps aside: those where the client failed on its own before the SITL had a say).
* :class:`Watchdog`: the global time limit of a check. When it expires it reports a
  ``TIMEOUT``, runs the clean-ups (kill the SITL, the client's helper processes) and leaves with
  ``os._exit`` so that a client thread stuck in a blocking call cannot keep the script alive.

These scripts are not part of the package (they run third-party clients); they import nothing
from ``sitl/`` or ``daemon/`` and talk to the SITL only through its command line and its pty.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import errno
import functools
import math
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TextIO

REPO = Path(__file__).resolve().parents[2]
DEFAULT_SITL = REPO / ".venv" / "bin" / "ihmpc-sitl"
DEFAULT_BIN = REPO / ".venv" / "bin"

VERDICTS = ("PASS", "FAIL", "TIMEOUT", "SKIP", "CLIENT")
"""``PASS``: as a PX4 would answer; ``FAIL``: a wrong or refused answer; ``TIMEOUT``: no answer in
time; ``SKIP``: not run (a step it needs did not pass, or the SITL died); ``CLIENT``: not a
verdict on the SITL, the client failed by itself (its own bug), said in the detail."""


# --------------------------------------------------------------------------------------------
# Results


@dataclasses.dataclass(frozen=True)
class StepResult:
    """One check: its name, ``PASS``/``FAIL``/``TIMEOUT``/``SKIP``, what was seen, how long."""

    name: str
    verdict: str
    detail: str
    duration_s: float


class Report:
    """Collects :class:`StepResult` rows and prints each as it is added.

    Parameters
    ----------
    title
        Name of the check, first word of the summary line.
    out
        Where the lines go (stdout by default).
    """

    def __init__(self, title: str, *, out: TextIO | None = None) -> None:
        self.title = title
        self.steps: list[StepResult] = []
        self._out = out if out is not None else sys.stdout
        self._lock = threading.Lock()

    def add(self, name: str, verdict: str, detail: str = "", duration_s: float = 0.0) -> bool:
        """Record and print one step; returns whether it passed."""
        if verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {VERDICTS}, got {verdict!r}")
        detail = " ".join(str(detail).split())  # one line, whatever the client's repr
        if len(detail) > 400:
            detail = detail[:397] + "..."
        step = StepResult(name, verdict, detail, duration_s)
        with self._lock:
            self.steps.append(step)
            print(f"{verdict:<7} {name} ({duration_s:.1f} s): {detail}", file=self._out, flush=True)
        return verdict == "PASS"

    def note(self, text: str) -> None:
        """A line that is not a step (context: versions, paths, the tap's summary)."""
        with self._lock:
            print(f"        {text}", file=self._out, flush=True)

    def counts(self) -> dict[str, int]:
        """Steps by verdict, every verdict present."""
        counts = dict.fromkeys(VERDICTS, 0)
        for step in self.steps:
            counts[step.verdict] += 1
        return counts

    def summary(self) -> str:
        """``TITLE: N PASS, N FAIL, ... of N steps``, then the names of those not passed."""
        counts = self.counts()
        text = f"{self.title}: " + ", ".join(f"{counts[v]} {v}" for v in VERDICTS)
        text += f" of {len(self.steps)} steps"
        bad = [s.name for s in self.steps if s.verdict not in ("PASS", "CLIENT")]
        if bad:
            text += "; not passed: " + ", ".join(bad)
        client = [s.name for s in self.steps if s.verdict == "CLIENT"]
        if client:
            text += "; client-side failures: " + ", ".join(client)
        return text

    def exit_status(self) -> int:
        """0 if there were steps and every one passed (``CLIENT`` ones aside), else 1."""
        ok = all(s.verdict in ("PASS", "CLIENT") for s in self.steps)
        return 0 if self.steps and ok else 1


# --------------------------------------------------------------------------------------------
# Global time limit


class Watchdog:
    """Ends the process after ``limit_s`` of wall time (monotonic clock) whatever is running.

    On expiry: a ``TIMEOUT`` line for the whole check, the clean-ups in reverse order of
    registration (each one guarded), the summary, then ``os._exit(status)``.
    """

    def __init__(self, limit_s: float, report: Report, *, status: int = 3) -> None:
        self.limit_s = limit_s
        self._report = report
        self._status = status
        self._cleanups: list[Callable[[], None]] = []
        self._done = threading.Event()
        self._started_s = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)
        self._thread.start()

    @property
    def remaining_s(self) -> float:
        """Seconds left before the watchdog fires."""
        return self.limit_s - (time.monotonic() - self._started_s)

    def on_expiry(self, cleanup: Callable[[], None]) -> None:
        """Register a clean-up to run if the limit is reached."""
        self._cleanups.append(cleanup)

    def cancel(self) -> None:
        self._done.set()

    def _run(self) -> None:
        if self._done.wait(self.limit_s):
            return
        self._report.add("global time limit", "TIMEOUT", f"the check exceeded {self.limit_s:.0f} s")
        for cleanup in reversed(self._cleanups):
            with contextlib.suppress(Exception):
                cleanup()
        print(self._report.summary(), flush=True)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(self._status)


# --------------------------------------------------------------------------------------------
# Processes


def child_pids(pid: int) -> list[int]:
    """Direct children of ``pid`` (from /proc), for killing what a client library spawned."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def process_name(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"


def is_zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return True


def kill_children(names: Sequence[str] | None = None) -> list[str]:
    """SIGKILL this process's children (only those whose comm is in ``names``, if given).

    Returns ``name(pid)`` of each one killed. Used for ``mavsdk_server``, which the gRPC
    MAVSDK-Python starts itself and which would otherwise outlive a script that was stopped.
    """
    killed = []
    for pid in child_pids(os.getpid()):
        name = process_name(pid)
        if (names is not None and name not in names) or is_zombie(pid):
            continue
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
            killed.append(f"{name}({pid})")
    return killed


@dataclasses.dataclass(frozen=True)
class SitlSource:
    """Which code the SITL (and ``ihmpc fly``) runs: the working tree, or a git revision.

    A revision is exported with ``git archive`` (read-only for the repository: no checkout, no
    worktree) into a folder that goes first on ``PYTHONPATH``, ahead of the editable install,
    so a run can be pinned to a commit while the working tree is being changed. The process runs
    from that folder too (``python -m`` puts the current folder first on ``sys.path``).
    """

    label: str
    command: tuple[str, ...]
    pythonpath: str | None = None

    @classmethod
    def working_tree(cls, exe: Path = DEFAULT_SITL) -> SitlSource:
        return cls(f"working tree {describe_tree()}", (str(exe),))

    @classmethod
    def revision(cls, rev: str, into: Path) -> SitlSource:
        sha = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--verify", f"{rev}^{{commit}}"],
            check=True, capture_output=True, text=True,
        ).stdout.strip()  # fmt: skip
        into.mkdir(parents=True, exist_ok=True)
        archive = subprocess.Popen(
            ["git", "-C", str(REPO), "archive", "--format=tar", sha], stdout=subprocess.PIPE
        )
        subprocess.run(["tar", "-x", "-C", str(into)], stdin=archive.stdout, check=True)
        assert archive.stdout is not None
        archive.stdout.close()
        if archive.wait() != 0:
            raise SitlError(f"git archive {sha} failed")
        python = str(DEFAULT_BIN / "python")
        return cls(f"git {rev} = {sha[:10]}", (python, "-m", "sitl"), str(into))

    @classmethod
    def from_args(cls, rev: str | None, exe: str | None, work: Path) -> SitlSource:
        if rev:
            return cls.revision(rev, work / "src")
        return cls.working_tree(Path(exe) if exe else DEFAULT_SITL)

    def ihmpc_command(self) -> tuple[str, ...]:
        """The ``ihmpc`` command line tool of the same code (for ``ihmpc fly``)."""
        if self.pythonpath is None:
            return (str(DEFAULT_BIN / "ihmpc"),)
        return (str(DEFAULT_BIN / "python"), "-m", "ihmpc.cli")

    @property
    def cwd(self) -> str | None:
        """Run from the exported tree: ``python -m`` puts the current folder first on sys.path."""
        return self.pythonpath

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        if self.pythonpath is not None:
            env["PYTHONPATH"] = self.pythonpath + (
                os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else ""
            )
        return env


def describe_tree() -> str:
    """``HEAD sha`` and, when there are any, the uncommitted paths under sitl/."""
    try:
        sha = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short=10", "HEAD"],
            check=True, capture_output=True, text=True,
        ).stdout.strip()  # fmt: skip
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--", "sitl", "configs"],
            check=True, capture_output=True, text=True,
        ).stdout.split("\n")  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "(not a git checkout)"
    changed = [line[3:] for line in dirty if line.strip()]
    return f"(HEAD {sha}" + (f", uncommitted: {' '.join(changed)})" if changed else ", clean)")


class SitlError(RuntimeError):
    """The SITL did not start (no link line on stdout in time, or it exited)."""


_LINK_LINE = re.compile(r"-> (/dev/pts/\d+|\S+) \(")


class Sitl:
    """``ihmpc-sitl`` as a child process.

    Parameters
    ----------
    args
        Extra arguments after ``--link PATH --log-dir DIR`` (scenario, start, duration...).
    workdir
        Folder for the link symlink, ``sitl_logs/`` and ``sitl.stderr``.
    source
        Which code to run (:class:`SitlSource`; default: the working tree's ``ihmpc-sitl``).
    start_timeout_s
        How long to wait for the ``ihmpc-sitl: link ... -> /dev/pts/N`` line.
    """

    def __init__(
        self,
        args: Sequence[str],
        *,
        workdir: Path,
        source: SitlSource | None = None,
        start_timeout_s: float = 20.0,
    ) -> None:
        source = source if source is not None else SitlSource.working_tree()
        self.source = source
        self.workdir = workdir
        self.link = workdir / "sitl.link"
        self.log_dir = workdir / "sitl_logs"
        self.stderr_path = workdir / "sitl.stderr"
        self.command = [
            *source.command, "--link", str(self.link), "--log-dir", str(self.log_dir), *args,
        ]  # fmt: skip
        self._stderr = self.stderr_path.open("wb")
        self.proc = subprocess.Popen(
            self.command,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=source.env(),
            cwd=source.cwd,
        )
        self.banner = self._read_banner(start_timeout_s)
        match = _LINK_LINE.search(self.banner)
        if match is None:
            self.stop()
            raise SitlError(f"unexpected first line from ihmpc-sitl: {self.banner!r}")
        self.pty = match.group(1)
        self.returncode: int | None = None

    def _read_banner(self, timeout_s: float) -> str:
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        fd = self.proc.stdout.fileno()
        buf = b""
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0:
                self.stop()
                raise SitlError(f"no link line from ihmpc-sitl within {timeout_s:.0f} s")
            ready, _, _ = select.select([fd], [], [], min(left, 0.2))
            if ready:
                chunk = os.read(fd, 4096)
                if not chunk:
                    self.stop()
                    raise SitlError(f"ihmpc-sitl exited at start: {self.stderr_tail(5)}")
                buf += chunk
        return buf.decode(errors="replace").splitlines()[0]

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM (its clean stop), SIGKILL after ``timeout_s``; returns its exit status."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    self.proc.kill()
                self.proc.wait(timeout_s)
        self.returncode = self.proc.returncode
        with contextlib.suppress(Exception):
            self._stderr.close()
        return self.returncode

    def kill(self) -> None:
        """SIGKILL and reap (the watchdog's clean-up)."""
        with contextlib.suppress(ProcessLookupError):
            self.proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(2.0)

    def stderr_tail(self, lines: int = 1) -> str:
        """The last lines of its stderr (the last one holds all its counters)."""
        try:
            text = self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""
        return " | ".join(text.strip().splitlines()[-lines:])

    def stderr_grep(self, pattern: str) -> list[str]:
        try:
            text = self.stderr_path.read_text(errors="replace")
        except OSError:
            return []
        return [line for line in text.splitlines() if re.search(pattern, line)]


@contextlib.contextmanager
def workdir(keep: str | None, prefix: str, watchdog: Watchdog | None = None) -> Iterator[Path]:
    """A fresh temporary folder, or ``keep`` (created) when the user wants the files.

    The temporary folder is removed at the end, and by the watchdog if it fires (its clean-ups
    run in reverse order, so this one, registered first, runs after the processes are killed).
    """
    if keep:
        path = Path(keep).resolve()
        path.mkdir(parents=True, exist_ok=True)
        yield path
    else:
        with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
            if watchdog is not None:
                watchdog.on_expiry(functools.partial(shutil.rmtree, tmp, ignore_errors=True))
            yield Path(tmp)


# --------------------------------------------------------------------------------------------
# The tap


# Streams: counted, not written one by one to the transcript.
_STREAMED = frozenset(
    {
        "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "ODOMETRY", "LOCAL_POSITION_NED",
        "TIMESYNC", "ACTUATOR_OUTPUT_STATUS", "SYS_STATUS", "HEARTBEAT", "BATTERY_STATUS",
        "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT", "ALTITUDE", "VFR_HUD", "GPS_RAW_INT",
        "SET_POSITION_TARGET_LOCAL_NED", "SCALED_IMU", "RAW_IMU", "ESTIMATOR_STATUS",
    }
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class TapRecord:
    """One message through the tap: seconds since the tap started, ``>`` client to SITL or
    ``<`` SITL to client, the message type, and a one-line description."""

    t_s: float
    direction: str
    msg_type: str
    text: str


def _enum_name(mavlink: Any, enum: str, value: int) -> str:
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else str(value)


def describe(msg: Any, mavlink: Any) -> str:
    """A short description of a message with its enums named (commands, results, params)."""
    t = msg.get_type()
    if t in ("COMMAND_LONG", "COMMAND_INT"):
        params = [msg.param1, msg.param2, msg.param3, msg.param4]
        if t == "COMMAND_LONG":
            params += [msg.param5, msg.param6, msg.param7]
        else:
            params += [msg.x, msg.y, msg.z]
        p = ", ".join(f"{v:g}" for v in params)
        cmd = _enum_name(mavlink, "MAV_CMD", msg.command)
        extra = ""
        if msg.command in (511, 512) and 0 < msg.param1 < 2**24:  # message id in param1
            m = mavlink.mavlink_map.get(int(msg.param1))
            extra = f" [{m.msgname if m is not None else int(msg.param1)}]"
        conf = f" confirmation={msg.confirmation}" if t == "COMMAND_LONG" else ""
        return f"{cmd}{extra} ({p}) to {msg.target_system}/{msg.target_component}{conf}"
    if t == "COMMAND_ACK":
        return (
            f"{_enum_name(mavlink, 'MAV_CMD', msg.command)} -> "
            f"{_enum_name(mavlink, 'MAV_RESULT', msg.result)}"
        )
    if t in ("PARAM_REQUEST_READ", "PARAM_EXT_REQUEST_READ"):
        target = f"{msg.target_system}/{msg.target_component}"
        return f"{msg.param_id!r} index {msg.param_index} to {target}"
    if t in ("PARAM_SET", "PARAM_EXT_SET", "PARAM_VALUE", "PARAM_EXT_VALUE"):
        value = getattr(msg, "param_value", None)
        text = f"{msg.param_id!r} = {value!r} type {msg.param_type}"
        if t in ("PARAM_VALUE", "PARAM_EXT_VALUE"):
            text += f" ({msg.param_index}/{msg.param_count})"
        return text
    if t == "STATUSTEXT":
        return f"{_enum_name(mavlink, 'MAV_SEVERITY', msg.severity)} {msg.text!r}"
    if t == "HEARTBEAT":
        return (
            f"type {_enum_name(mavlink, 'MAV_TYPE', msg.type)} autopilot "
            f"{_enum_name(mavlink, 'MAV_AUTOPILOT', msg.autopilot)} base_mode {msg.base_mode:#x} "
            f"custom_mode {msg.custom_mode:#x} status {msg.system_status}"
        )
    if t == "REQUEST_DATA_STREAM":
        return f"stream {msg.req_stream_id} at {msg.req_message_rate} Hz start {msg.start_stop}"
    if t == "SET_MODE":
        return f"base_mode {msg.base_mode:#x} custom_mode {msg.custom_mode:#x}"
    text = str(msg)
    return text if len(text) <= 300 else text[:297] + "..."


class MavlinkTap:
    """A pty in front of the SITL's pty; forwards both ways, decodes a copy of each.

    The client opens :attr:`client_path`. The tap holds both ends of its own pty open, so the
    client may close and reopen it, as it may the SITL's. Bytes the client does not read
    (its side full) are dropped and counted, as a UART would lose them; bytes towards the SITL
    wait in a bounded queue.

    Parameters
    ----------
    upstream
        The SITL's pty (``/dev/pts/N`` or the ``--link`` symlink).
    transcript
        Where to write every non-stream message as it passes (``t > TYPE description``).
    nan_to_zero
        Diagnostic only, off by default: replace NaN parameters of the client's COMMAND_LONGs
        by 0 before they reach the SITL (the client's bytes are then re-framed message by
        message; the transcript marks each rewritten one). For looking past a SITL that
        cannot take the NaN that MAVLink allows in unused command parameters.
    """

    def __init__(
        self, upstream: str, *, transcript: Path | None = None, nan_to_zero: bool = False
    ) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink  # superset of common

        self._mavlink = mavlink
        self._up = os.open(upstream, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self._up)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.client_path = os.ttyname(self._slave)
        self._parsers = {">": self._parser(), "<": self._parser()}
        self._pending = {">": bytearray(), "<": bytearray()}
        self.records: list[TapRecord] = []
        self.counts: dict[str, collections.Counter[str]] = {
            ">": collections.Counter(),
            "<": collections.Counter(),
        }
        self.bytes = {">": 0, "<": 0}
        self.dropped_to_client_bytes = 0
        self._transcript = transcript.open("w") if transcript is not None else None
        self.nan_to_zero = nan_to_zero
        self.rewritten = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="mavlink-tap", daemon=True)
        self._thread.start()

    def _parser(self) -> Any:
        parser = self._mavlink.MAVLink(None)
        parser.robust_parsing = True
        return parser

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for fd in (self._up, self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self._transcript is not None:
            with contextlib.suppress(Exception):
                self._transcript.close()

    # -- forwarding

    def _run(self) -> None:
        ends = {self._up: "<", self._master: ">"}  # bytes read from this fd travel this way
        out = {"<": self._master, ">": self._up}
        while not self._stop.is_set():
            writers = [out[d] for d in (">", "<") if self._pending[d]]
            try:
                readable, _, _ = select.select(list(ends), writers, [], 0.05)
            except (OSError, ValueError):
                return
            for fd in readable:
                direction = ends[fd]
                try:
                    data = os.read(fd, 65536)
                except BlockingIOError:
                    continue
                except OSError as exc:
                    if exc.errno == errno.EIO:  # the other side is closed for now
                        time.sleep(0.01)
                        continue
                    return
                if not data:
                    continue
                self.bytes[direction] += len(data)
                msgs = self._decode(direction, data)
                if direction == ">" and self.nan_to_zero:
                    for msg in msgs:
                        self._pending[direction] += self._rewrite(msg)
                else:
                    self._pending[direction] += data
            for direction in (">", "<"):
                if self._pending[direction]:
                    self._flush(direction, out[direction])

    def _flush(self, direction: str, fd: int) -> None:
        pending = self._pending[direction]
        try:
            n = os.write(fd, pending)
            del pending[:n]
        except BlockingIOError:
            pass
        except OSError:
            pending.clear()
            return
        limit = 65536 if direction == ">" else 16384
        if direction == "<" and len(pending) > limit:  # client not reading: drop, as a UART
            self.dropped_to_client_bytes += len(pending)
            pending.clear()
        elif len(pending) > 1 << 20:
            pending.clear()

    def _rewrite(self, msg: Any) -> bytes:
        """The bytes to forward for ``msg``: its own, or re-packed with NaN parameters = 0."""
        if msg.get_type() == "BAD_DATA":
            return bytes(msg.data)
        raw = bytes(msg.get_msgbuf())
        if msg.get_type() != "COMMAND_LONG":
            return raw
        names = [f"param{i}" for i in range(1, 8)]
        if not any(math.isnan(getattr(msg, n)) for n in names):
            return raw
        for n in names:
            if math.isnan(getattr(msg, n)):
                setattr(msg, n, 0.0)
        encoder = self._mavlink.MAVLink(
            None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent()
        )
        encoder.seq = msg.get_seq()
        self.rewritten += 1
        if self._transcript is not None:
            self._transcript.write(f"          (rewritten: NaN parameters -> 0) {msg}\n")
        return bytes(msg.pack(encoder))

    def _decode(self, direction: str, data: bytes) -> list[Any]:
        try:
            msgs = self._parsers[direction].parse_buffer(data) or []
        except Exception:  # a parser error is the client's or the SITL's bytes, not ours
            return []
        t_s = time.monotonic() - self._t0
        with self._lock:
            for msg in msgs:
                msg_type = msg.get_type()
                if msg_type == "BAD_DATA":
                    self.counts[direction]["BAD_DATA"] += 1
                    continue
                self.counts[direction][msg_type] += 1
                if direction == "<" and msg_type in _STREAMED:
                    continue
                repeat = self.counts[direction][msg_type] > 1
                if direction == ">" and msg_type in ("HEARTBEAT", "TIMESYNC") and repeat:
                    continue  # the client's periodic ones: the first only
                src = f"{msg.get_srcSystem()}/{msg.get_srcComponent()}"
                rec = TapRecord(
                    t_s, direction, msg_type, f"from {src}: {describe(msg, self._mavlink)}"
                )
                self.records.append(rec)
                if self._transcript is not None:
                    self._transcript.write(
                        f"{rec.t_s:9.3f} {rec.direction} {rec.msg_type} {rec.text}\n"
                    )
                    self._transcript.flush()
        return list(msgs)

    # -- questions about what passed

    def select(self, direction: str, msg_type: str, contains: str = "") -> list[TapRecord]:
        with self._lock:
            return [
                r
                for r in self.records
                if r.direction == direction and r.msg_type == msg_type and contains in r.text
            ]

    def summary_lines(self, *, since_s: float = 0.0, until_s: float | None = None) -> list[str]:
        """What the client sent (types with counts, commands and parameter requests grouped
        with counts, so retries show), and what the SITL answered (acks by result)."""
        with self._lock:
            recs = [
                r
                for r in self.records
                if r.t_s >= since_s and (until_s is None or r.t_s <= until_s)
            ]
            sent = dict(self.counts[">"])
            got = dict(self.counts["<"])
        lines = [
            "client sent (message: count): "
            + ", ".join(f"{k}: {v}" for k, v in sorted(sent.items(), key=lambda kv: -kv[1])),
            "SITL sent (message: count): "
            + ", ".join(f"{k}: {v}" for k, v in sorted(got.items(), key=lambda kv: -kv[1])),
        ]
        commands: collections.Counter[str] = collections.Counter()
        acks: collections.Counter[str] = collections.Counter()
        params: collections.Counter[str] = collections.Counter()
        for r in recs:
            body = r.text.split(": ", 1)[1]
            if r.direction == ">" and r.msg_type in ("COMMAND_LONG", "COMMAND_INT"):
                commands[
                    f"{r.msg_type} " + re.sub(r" \(.*\) to", " to", body).split(" to ")[0]
                ] += 1
            elif r.direction == "<" and r.msg_type == "COMMAND_ACK":
                acks[body] += 1
            elif r.direction == ">" and r.msg_type.startswith("PARAM_"):
                params[f"{r.msg_type} {body.split(' index')[0].split(' =')[0]}"] += 1
        if commands:
            lines.append(
                "client commands (times sent, retries included): "
                + "; ".join(f"{k} x{v}" for k, v in commands.items())
            )
        if acks:
            lines.append("SITL acks: " + "; ".join(f"{k} x{v}" for k, v in acks.items()))
        if params:
            lines.append(
                "client parameter requests: " + "; ".join(f"{k} x{v}" for k, v in params.items())
            )
        lines.append(
            f"bytes client->SITL {self.bytes['>']}, SITL->client {self.bytes['<']}, "
            f"dropped (client not reading) {self.dropped_to_client_bytes}"
            + (f", COMMAND_LONGs rewritten NaN -> 0: {self.rewritten}" if self.nan_to_zero else "")
        )
        return lines

    def now_s(self) -> float:
        return time.monotonic() - self._t0


def which(name: str, bin_dir: Path = DEFAULT_BIN) -> str:
    """``bin_dir/name`` if it exists, else the name (found on PATH)."""
    path = bin_dir / name
    return str(path) if path.exists() else name
