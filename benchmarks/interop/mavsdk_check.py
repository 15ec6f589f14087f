"""What MAVSDK sees of ``ihmpc-sitl``: connection, info, parameters, telemetry, actions.

Starts ``ihmpc-sitl`` in real time (``--scenario hover``) with its own temporary folder, puts a
:class:`MavlinkTap` between it and MAVSDK, connects MAVSDK over ``serial://<tap pty>:921600``
and runs each step under its own time limit. By default two sessions, each with a fresh SITL
and a fresh MAVSDK: ``--start hover`` (in the air, armed, AUTO_LOITER: connection, info,
parameters, telemetry, then disarm refused, hold, land, landed, disarm) and ``--start ground``
(telemetry on the ground, then set_takeoff_altitude, arm, takeoff and the same in-air
sequence). One line per step (``PASS``/``FAIL``/``TIMEOUT``/``SKIP``, the value or the error),
then what MAVSDK sent (from the tap), then a summary; exit 0 only if every step passed, 1 if
one did not, 3 when the global limit was reached (2: bad arguments). The SITL and any
``mavsdk_server`` are killed at the end whatever happened.

Two MAVSDK Python APIs are supported, chosen by ``--api``:

* ``native``: ``mavsdk`` >= 4 (``pip install mavsdk``), the C++ library through ctypes
  (``libcmavsdk.so`` inside the wheel, no ``mavsdk_server``);
* ``grpc``: MAVSDK-Python with its bundled ``mavsdk_server`` — ``mavsdk_grpc`` (PyPI
  ``mavsdk-grpc``) or ``mavsdk`` < 4; ``System(mavsdk_server_address=None)`` spawns the server.

``auto`` (default) takes the native API if ``mavsdk`` >= 4 is importable, else the gRPC one.
Usage and today's results: docs/interop.md.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import contextlib
import functools
import importlib
import importlib.metadata
import logging
import math
import os
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _harness import (  # the script's own folder, added just above
    DEFAULT_SITL,
    MavlinkTap,
    Report,
    Sitl,
    SitlError,
    SitlSource,
    Watchdog,
    kill_children,
    workdir,
)

# Every step is judged against what a PX4 v1.13 would answer, whether or not the SITL emulates
# that part yet: a step that fails today should pass once the SITL does it.


class StepTimeoutError(TimeoutError):
    """A step exceeded its own time limit."""


# --------------------------------------------------------------------------------------------
# The two MAVSDK Python APIs behind one small interface


def result_name(exc: BaseException) -> str:
    """The MAVSDK result enum name of a plugin error (``COMMAND_DENIED``...), else its type."""
    result = getattr(exc, "result", None)  # native: exc.result is the enum
    if result is not None and hasattr(result, "name"):
        return str(result.name)
    inner = getattr(exc, "_result", None)  # gRPC: exc._result.result is the enum
    if inner is not None and hasattr(inner, "result"):
        return str(inner.result.name)
    return type(exc).__name__


class NativeClient:
    """``mavsdk`` >= 4: ``Mavsdk`` + ``add_any_connection`` + ``first_autopilot``."""

    api = "native"

    def __init__(self, log_path: Path, *, verbose: bool) -> None:
        import mavsdk
        from mavsdk import log_subscribe

        self._mavsdk_module = mavsdk
        self.version = f"mavsdk {importlib.metadata.version('mavsdk')} (native, libcmavsdk)"
        self._log = log_path.open("w")
        self._verbose = verbose
        self.log_lines: list[str] = []

        def on_log(level: Any, message: str, _file: str | None, _line: int) -> bool:
            line = f"{time.monotonic():.3f} [{level.name}] {message}"
            self.log_lines.append(line)
            self._log.write(line + "\n")
            self._log.flush()
            if verbose:
                print(f"        mavsdk: {line}", flush=True)
            return True  # do not also print to stdout

        log_subscribe(on_log)
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self._mavsdk = Mavsdk(config)
        self.system: Any = None
        # The plugins, set once the autopilot is there (the two APIs' objects, untyped).
        self.info: Any = None
        self.param: Any = None
        self.telemetry: Any = None
        self.action: Any = None

    async def add_connection(self, url: str) -> str:
        handle = await self._mavsdk.add_any_connection(url)
        return f"handle {handle}; {await self._mavsdk.version()}"

    async def discover(self, timeout_s: float) -> str:
        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise StepTimeoutError(f"no autopilot within {timeout_s:.0f} s")
        self.system = system
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.info import InfoAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self.info = InfoAsync(system)
        self.param = ParamAsync(system)
        self.telemetry = TelemetryAsync(system)
        self.action = ActionAsync(system)
        return (
            f"system id {await system.get_system_id()}, autopilot "
            f"{name_of(await system.autopilot_type())}, vehicle "
            f"{name_of(await system.vehicle_type())}, "
            f"components {await system.component_ids()}"
        )

    async def _states(self) -> AsyncIterator[bool]:
        # The native subscription reports changes only: start with the current state.
        yield bool(await self.system.is_connected())
        async for connected in self.system.is_connected_state():
            yield bool(connected)

    def connection_states(self) -> AsyncIterator[bool]:
        return self._states()

    def stream(self, name: str) -> AsyncIterator[Any]:
        return getattr(self.telemetry, f"subscribe_{name}")()  # type: ignore[no-any-return]

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._mavsdk.destroy()
        with contextlib.suppress(Exception):
            self._mavsdk_module.log_unsubscribe()
        with contextlib.suppress(Exception):
            self._log.close()


class GrpcClient:
    """MAVSDK-Python with ``mavsdk_server`` (``mavsdk_grpc``, or ``mavsdk`` < 4)."""

    api = "grpc"

    def __init__(self, log_path: Path, *, verbose: bool) -> None:
        try:
            module = importlib.import_module("mavsdk_grpc")
            dist = "mavsdk-grpc"
        except ImportError:
            module = importlib.import_module("mavsdk")
            dist = "mavsdk"
        self._module = module
        self.version = f"{dist} {importlib.metadata.version(dist)} (gRPC, bundled mavsdk_server)"
        self.log_lines: list[str] = []
        client = self

        class _Capture(logging.Handler):
            def emit(self, record: logging.LogRecord) -> None:
                line = f"{time.monotonic():.3f} [{record.levelname}] {record.getMessage()}"
                client.log_lines.append(line)
                with contextlib.suppress(ValueError, OSError):
                    client._log.write(line + "\n")
                    client._log.flush()
                if verbose:
                    print(f"        mavsdk_server: {line}", flush=True)

        self._log = log_path.open("w")
        # MAVSDK-Python logs the server's output to the "mavsdk_server" logger from its own
        # thread; an exception in a handler would end that thread, so the handler is removed
        # again in close() (a second session must not write to this one's closed file).
        self._server_logger = logging.getLogger("mavsdk_server")
        self._server_logger.setLevel(logging.DEBUG)
        self._handler = _Capture()
        self._server_logger.addHandler(self._handler)
        self._server_logger.propagate = False
        with socket.socket() as s:  # a free port for this run's mavsdk_server
            s.bind(("127.0.0.1", 0))
            self._port = s.getsockname()[1]
        self.drone: Any = module.System(mavsdk_server_address=None, port=self._port)
        # The plugins, set once the autopilot is there (the two APIs' objects, untyped).
        self.info: Any = None
        self.param: Any = None
        self.telemetry: Any = None
        self.action: Any = None

    async def add_connection(self, url: str) -> str:
        await self.drone.connect(system_address=url)
        return f"mavsdk_server on port {self._port}"

    async def discover(self, timeout_s: float) -> str:
        async for state in self.drone.core.connection_state():
            if state.is_connected:
                break
        self.info = self.drone.info
        self.param = self.drone.param
        self.telemetry = self.drone.telemetry
        self.action = self.drone.action
        return "core.connection_state: connected"

    async def _states(self) -> AsyncIterator[bool]:
        async for state in self.drone.core.connection_state():
            yield bool(state.is_connected)

    def connection_states(self) -> AsyncIterator[bool]:
        return self._states()

    def stream(self, name: str) -> AsyncIterator[Any]:
        return getattr(self.telemetry, name)()  # type: ignore[no-any-return]

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.drone._stop_mavsdk_server()
        self._server_logger.removeHandler(self._handler)
        with contextlib.suppress(Exception):
            self._log.close()


def kill_mavsdk_server() -> None:
    kill_children(["mavsdk_server"])


def make_client(api: str, log_path: Path, *, verbose: bool) -> NativeClient | GrpcClient:
    if api == "auto":
        try:
            major = int(importlib.metadata.version("mavsdk").split(".")[0])
        except importlib.metadata.PackageNotFoundError:
            major = 0
        api = "native" if major >= 4 else "grpc"
    return (
        NativeClient(log_path, verbose=verbose)
        if api == "native"
        else GrpcClient(log_path, verbose=verbose)
    )


# --------------------------------------------------------------------------------------------
# Step helpers


async def first(stream: AsyncIterator[Any]) -> Any:
    """The first value of a subscription; the subscription is closed afterwards."""
    try:
        return await stream.__anext__()
    finally:
        with contextlib.suppress(Exception):
            await stream.aclose()  # type: ignore[attr-defined]


async def until(
    stream: AsyncIterator[Any], predicate: Callable[[Any], bool], seen: list[Any]
) -> Any:
    """Values of a subscription until one satisfies ``predicate``; ``seen[-1]`` is the last."""
    try:
        async for value in stream:
            seen.append(value)
            if predicate(value):
                return value
        raise StepTimeoutError("subscription ended")
    finally:
        with contextlib.suppress(Exception):
            await stream.aclose()  # type: ignore[attr-defined]


def name_of(value: Any) -> str:
    """An enum's name (``HOLD``, ``IN_AIR``), anything else as ``str``."""
    return str(value.name) if isinstance(getattr(value, "name", None), str) else str(value)


class Runner:
    """Runs steps with a per-step limit and records them in the report."""

    def __init__(
        self,
        report: Report,
        step_timeout_s: float,
        sitl_dead: Callable[[], str | None],
        *,
        prefix: str = "",
    ) -> None:
        self.prefix = prefix
        self.report = report
        self.step_timeout_s = step_timeout_s
        self._sitl_dead = sitl_dead
        self._death_reported = False

    async def run(
        self, name: str, call: Callable[[], Awaitable[Any]], **kw: Any
    ) -> tuple[bool, Any]:
        """:meth:`_run`, then a check that the SITL survived it."""
        name = self.prefix + name
        result = await self._run(name, call, **kw)
        await asyncio.sleep(0.1)  # a crash on the last command shows in the exit status
        self.after(name)
        return result

    async def _run(
        self,
        name: str,
        call: Callable[[], Awaitable[Any]],
        *,
        check: Callable[[Any], str | None] | None = None,
        describe: Callable[[Any], str] = name_of,
        timeout_s: float | None = None,
        expect_error: Callable[[BaseException], str | None] | None = None,
    ) -> tuple[bool, Any]:
        """One step. ``check(value)`` returns a reason to FAIL, or None; with ``expect_error``,
        the call must raise, and ``expect_error(exc)`` returns a reason to FAIL or None."""
        dead = self._sitl_dead()
        if dead is not None:
            self.skip(name, f"the SITL is not running ({dead})")
            return False, None
        limit = self.step_timeout_s if timeout_s is None else timeout_s
        t0 = time.monotonic()
        try:
            value = await asyncio.wait_for(call(), limit)
        except (TimeoutError, StepTimeoutError) as exc:
            why = str(exc) or f"no answer within {limit:.0f} s"
            self.report.add(name, "TIMEOUT", why, time.monotonic() - t0)
            return False, None
        except Exception as exc:
            took = time.monotonic() - t0
            if expect_error is not None:
                reason = expect_error(exc)
                detail = f"raised {result_name(exc)}: {exc}"
                ok = reason is None
                self.report.add(
                    name, "PASS" if ok else "FAIL", detail + ("" if ok else f" ({reason})"), took
                )
                return ok, exc
            self.report.add(name, "FAIL", f"{result_name(exc)}: {exc}", took)
            return False, exc
        took = time.monotonic() - t0
        if expect_error is not None:
            self.report.add(
                name, "FAIL", f"expected a refusal, got success: {describe(value)}", took
            )
            return False, value
        reason = check(value) if check is not None else None
        if reason is not None:
            self.report.add(name, "FAIL", f"{describe(value)} ({reason})", took)
            return False, value
        self.report.add(name, "PASS", describe(value), took)
        return True, value

    def skip(self, name: str, why: str) -> None:
        self.report.add(name if name.startswith(self.prefix) else self.prefix + name, "SKIP", why)

    def after(self, name: str) -> None:
        """If the SITL died during step ``name``, say so once as a failed step of its own."""
        dead = self._sitl_dead()
        if dead is not None and not self._death_reported:
            self._death_reported = True
            step = name.removeprefix(self.prefix)
            self.report.add(f"{self.prefix}sitl: still running after '{step}'", "FAIL", dead)


# --------------------------------------------------------------------------------------------
# The check: one SITL session per start state


async def check(args: argparse.Namespace, report: Report, watchdog: Watchdog, work: Path) -> None:
    loop = asyncio.get_running_loop()
    # The native API runs each blocking C call in the default executor; a call that outlives
    # its step keeps its thread, so leave room for many.
    loop.set_default_executor(concurrent.futures.ThreadPoolExecutor(max_workers=64))
    try:
        source = SitlSource.from_args(args.sitl_rev, args.sitl, work)
    except (SitlError, OSError, subprocess.CalledProcessError) as exc:
        report.add("sitl: source", "FAIL", str(exc))
        return
    report.note(f"SITL code: {source.label}")
    starts = ["hover", "ground"] if args.start == "both" else [args.start]
    for n, start in enumerate(starts):
        await session(args, report, watchdog, work / start, source, start, first_session=n == 0)


async def session(
    args: argparse.Namespace,
    report: Report,
    watchdog: Watchdog,
    work: Path,
    source: SitlSource,
    start: str,
    *,
    first_session: bool,
) -> None:
    """One SITL (``--start START``), one tap, one MAVSDK instance, the steps for that start."""
    work.mkdir(parents=True, exist_ok=True)
    sitl_args = [
        "--scenario", "hover", "--start", start, "--duration", str(args.duration),
        "--baud", str(args.baud),
    ]  # fmt: skip
    tag = f"[{start}] "
    report.note(f"--- session {tag}: ihmpc-sitl --start {start}")
    try:
        sitl = Sitl(sitl_args, workdir=work, source=source)
    except (SitlError, OSError) as exc:
        report.add(f"{tag}sitl: start", "FAIL", str(exc))
        return
    watchdog.on_expiry(sitl.kill)
    report.note(f"SITL: {' '.join(sitl.command)}")
    report.note(f"SITL says: {sitl.banner}")
    tap: MavlinkTap | None = None
    client: NativeClient | GrpcClient | None = None
    try:
        port = sitl.pty
        if not args.no_tap:
            tap = MavlinkTap(
                sitl.pty, transcript=work / "tap.log", nan_to_zero=args.tap_nan_to_zero
            )
            watchdog.on_expiry(tap.close)
            port = tap.client_path
            report.note(f"tap: MAVSDK opens {port}, the tap forwards to {sitl.pty}")
        client = make_client(args.api, work / "mavsdk.log", verbose=args.verbose)
        watchdog.on_expiry(kill_mavsdk_server)
        report.note(f"client: {client.version}")
        url = f"serial://{port}:{args.baud}"

        def sitl_dead() -> str | None:
            if sitl.alive():
                return None
            errors = sitl.stderr_grep(r"^\w*(Error|Exception)\b")
            return f"exit status {sitl.proc.returncode}" + (f": {errors[-1]}" if errors else "")

        runner = Runner(report, args.step_timeout, sitl_dead, prefix=tag)
        steps = Steps(args, runner, client, tap, in_air_start=start == "hover")
        await steps.run(url, first_session=first_session)
    finally:
        if client is not None:
            client.close()
        killed = kill_children(["mavsdk_server"])
        if killed:
            report.note(f"killed {', '.join(killed)}")
        alive = sitl.alive()
        rc = sitl.stop()
        report.add(
            f"{tag}sitl: still alive at the end, clean stop",
            "PASS" if alive and rc == 0 else "FAIL",
            f"alive {alive}, exit status after SIGTERM {rc}; {sitl.stderr_tail()}",
        )
        for line in sitl.stderr_grep(r"STATUSTEXT|mode .* -> |ERROR|Traceback"):
            report.note(f"SITL log: {line}")
        if tap is not None:
            for line in tap.summary_lines():
                report.note(f"tap: {line}")
            tap.close()
        if client is not None:
            warnings = [line for line in client.log_lines if "[WARN" in line or "[ERR" in line]
            report.note(
                f"MAVSDK log: {len(client.log_lines)} lines, {len(warnings)} warnings/errors"
            )
            for line in warnings[: args.max_log_lines]:
                report.note(f"MAVSDK: {line}")
        report.note(f"files: {work}")


class Steps:
    """The steps of one session, in order; each one a :meth:`Runner.run`."""

    def __init__(
        self,
        args: argparse.Namespace,
        runner: Runner,
        client: NativeClient | GrpcClient,
        tap: MavlinkTap | None,
        *,
        in_air_start: bool,
    ) -> None:
        self.args = args
        self.r = runner
        self.client = client
        self.tap = tap
        self.in_air_start = in_air_start
        self.tmo = args.step_timeout

    async def run(self, url: str, *, first_session: bool) -> None:
        if not await self.core(url):
            return
        if first_session:
            await self.info()
            await self.params()
        await self.telemetry(full=first_session)
        if self.in_air_start:
            await self.in_air("hover start")
        else:
            await self.from_the_ground()

    # -- core

    async def core(self, url: str) -> bool:
        r, client, tmo = self.r, self.client, self.tmo
        ok, _ = await r.run(f"core: add connection {url}", lambda: client.add_connection(url))
        if not ok:
            return False
        ok, _ = await r.run(
            "core: autopilot discovered", lambda: client.discover(tmo), timeout_s=tmo + 2
        )
        if not ok:
            return False
        await r.run(
            "core: connection_state",
            lambda: first(client.connection_states()),
            check=lambda v: None if v else "not connected",
        )
        return True

    # -- info (AUTOPILOT_VERSION)

    async def info(self) -> None:
        info = self.client.info
        tmo = self.tmo

        async def patiently(call: Callable[[], Awaitable[Any]]) -> Any:
            # Info answers at once from what MAVSDK has; AUTOPILOT_VERSION may come a little
            # after the discovery, so ask again while it says INFORMATION_NOT_RECEIVED_YET.
            deadline = time.monotonic() + tmo - 1.0
            while True:
                try:
                    return await call()
                except Exception as exc:
                    late = time.monotonic() > deadline
                    if result_name(exc) != "INFORMATION_NOT_RECEIVED_YET" or late:
                        raise
                await asyncio.sleep(0.5)

        for what in ("get_version", "get_identification", "get_product"):
            call = getattr(info, what)
            await self.r.run(f"info: {what}", functools.partial(patiently, call))

    # -- parameters

    async def params(self) -> None:
        r, param, tmo = self.r, self.client.param, self.tmo
        # get_all_params comes last: with MAVSDK 4.1.0, once a PARAM_REQUEST_LIST went
        # unanswered, later get_param_* calls send nothing and never return (docs/interop.md).
        ok, com_of_loss_t = await r.run(
            "param: get_param_float COM_OF_LOSS_T",
            lambda: param.get_param_float("COM_OF_LOSS_T"),
            check=lambda v: None if math.isfinite(v) and v > 0 else "not a positive timeout",
        )
        name = "param: set_param_float COM_OF_LOSS_T, read back, restore"
        if ok:
            new = 1.5 if abs(com_of_loss_t - 1.5) > 1e-3 else 1.25

            async def round_trip() -> float:
                await param.set_param_float("COM_OF_LOSS_T", new)
                got = float(await param.get_param_float("COM_OF_LOSS_T"))
                await param.set_param_float("COM_OF_LOSS_T", com_of_loss_t)  # as it was
                return got

            await r.run(
                f"{name} ({com_of_loss_t:g} -> {new:g})",
                round_trip,
                check=lambda v: None if abs(v - new) < 1e-4 else f"expected {new}",
                describe=lambda v: f"read back {v}",
                timeout_s=2 * tmo,
            )
        else:
            r.skip(name, "no COM_OF_LOSS_T")
        await r.run(
            "param: get_param_float MIS_TAKEOFF_ALT",
            lambda: param.get_param_float("MIS_TAKEOFF_ALT"),
        )
        await r.run(
            "param: get_param_int SYS_AUTOSTART", lambda: param.get_param_int("SYS_AUTOSTART")
        )

        def count(v: Any) -> str:
            names = sorted([p.name for p in v.int_params] + [p.name for p in v.float_params])
            shown = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
            return (
                f"{len(v.int_params)} int + {len(v.float_params)} float + "
                f"{len(v.custom_params)} custom [{shown}]"
            )

        await r.run(
            "param: get_all_params",
            param.get_all_params,
            describe=count,
            check=lambda v: (
                None if len(v.int_params) + len(v.float_params) > 0 else "no parameters"
            ),
            timeout_s=max(tmo, self.args.param_timeout),
        )

    # -- telemetry: the first value of each subscription

    async def telemetry(self, *, full: bool) -> None:
        in_air = self.in_air_start

        def expect(wanted: Any) -> Callable[[Any], str | None]:
            def checker(v: Any) -> str | None:
                got = name_of(v) if isinstance(wanted, str) else v
                return None if got == wanted else f"expected {wanted}"

            return checker

        # Health: MAVSDK's first value comes before it has a whole SYS_STATUS (everything
        # False); a PX4 on the ground, with motion capture and no GPS, is armable with its local
        # position ok within a second or two. In the air it is the same.
        def armable(h: Any) -> bool:
            return bool(h.is_armable and h.is_local_position_ok)

        async def health() -> str:
            seen: list[Any] = []
            t0 = time.monotonic()
            try:
                h = await asyncio.wait_for(until(self.client.stream("health"), armable, seen), tmo)
            except TimeoutError:
                last = seen[-1] if seen else "nothing"
                raise StepTimeoutError(f"not armable within {tmo:.0f} s; last: {last}") from None
            return f"after {time.monotonic() - t0:.1f} s ({len(seen)} values): {h}"

        tmo = self.tmo
        await self.r.run("telemetry: health, is_armable and is_local_position_ok", health)
        rows: list[tuple[str, Callable[[Any], str | None] | None]] = [
            ("health_all_ok", None),
            ("in_air", expect(in_air)),
            ("landed_state", expect("IN_AIR" if in_air else "ON_GROUND")),
            ("armed", expect(in_air)),
            ("flight_mode", expect("HOLD")),
            ("battery", None),
        ]
        if full:
            rows += [
                ("position", None),
                ("position_velocity_ned", None),
                ("attitude_euler", None),
                ("odometry", None),
            ]
        for name, checker in rows:
            await self.r.run(
                f"telemetry: {name} (first value)",
                functools.partial(self.first_value, name),
                check=checker,
            )

    async def first_value(self, name: str) -> Any:
        return await first(self.client.stream(name))

    # -- actions

    async def wait_for(self, name: str, predicate: Callable[[Any], bool], limit_s: float) -> Any:
        seen: list[Any] = []
        try:
            return await asyncio.wait_for(until(self.client.stream(name), predicate, seen), limit_s)
        except TimeoutError:
            last = name_of(seen[-1]) if seen else "nothing"
            raise StepTimeoutError(
                f"{name} not as expected within {limit_s:.0f} s; last seen: {last}"
            ) from None

    async def in_air(self, label: str) -> None:
        """Disarm refused in the air, hold, land, wait for landed, disarm."""
        r, action, tmo = self.r, self.client.action, self.tmo

        def denied(exc: BaseException) -> str | None:
            # A refusal is an answer: DENIED, DENIED_NOT_LANDED, BUSY (TEMPORARILY_REJECTED),
            # FAILED. No answer (TIMEOUT), no system or a lost link is not one.
            if result_name(exc) in ("TIMEOUT", "NO_SYSTEM", "CONNECTION_ERROR", "UNKNOWN"):
                return "no refusal from the autopilot"
            return None

        await r.run(
            f"action: disarm in the air ({label}) is refused", action.disarm, expect_error=denied
        )
        if self.tap is not None:
            acks = self.tap.select("<", "COMMAND_ACK", "COMPONENT_ARM_DISARM")
            r.report.note(
                f"SITL's ARM_DISARM acks so far: {[a.text.split(': ', 1)[1] for a in acks]}"
            )
        await r.run(
            f"telemetry: still armed after the refused disarm ({label})",
            lambda: first(self.client.stream("armed")),
            check=lambda v: None if v else "disarmed in the air",
        )

        async def hold() -> str:
            await action.hold()
            mode = await self.wait_for("flight_mode", lambda m: name_of(m) == "HOLD", tmo)
            return f"flight_mode {name_of(mode)}"

        await r.run(f"action: hold ({label})", hold, timeout_s=2 * tmo)

        async def land() -> str:
            await action.land()
            mode = await self.wait_for("flight_mode", lambda m: name_of(m) == "LAND", tmo)
            return f"flight_mode {name_of(mode)}"

        ok_land, _ = await r.run(f"action: land ({label})", land, timeout_s=2 * tmo)
        limit = self.args.land_timeout

        async def landed() -> str:
            v = await self.wait_for("in_air", lambda x: x is False, limit)
            state = await first(self.client.stream("landed_state"))
            return f"in_air {v}, landed_state {name_of(state)}"

        ok_landed = False
        if ok_land:
            ok_landed, _ = await r.run(
                f"telemetry: landed after land ({label})", landed, timeout_s=limit + tmo
            )
        else:
            r.skip(f"telemetry: landed after land ({label})", "land failed")

        async def disarm() -> str:
            try:
                await action.disarm()
                how = "disarm accepted"
            except Exception as exc:  # already disarmed by the landing detector is fine
                how = f"disarm raised {result_name(exc)}"
                if await first(self.client.stream("armed")):
                    raise
            armed = await self.wait_for("armed", lambda x: x is False, tmo)
            return f"{how}; armed {armed}"

        if ok_landed:
            await r.run(f"action: disarm on the ground ({label})", disarm, timeout_s=3 * tmo)
        else:
            r.skip(f"action: disarm on the ground ({label})", "not landed")

    async def from_the_ground(self) -> None:
        """Set the take-off altitude, arm, take off, then the in-air sequence."""
        r, action, tmo = self.r, self.client.action, self.tmo
        alt = self.args.takeoff_alt
        # Before arming: a PX4 disarms by itself if there is no take-off soon after arming.
        await r.run(f"action: set_takeoff_altitude {alt}", lambda: action.set_takeoff_altitude(alt))

        async def arm() -> str:
            await action.arm()
            armed = await self.wait_for("armed", lambda x: x is True, tmo)
            return f"armed {armed}"

        ok_arm, _ = await r.run("action: arm on the ground", arm, timeout_s=2 * tmo)

        async def takeoff() -> str:
            t0 = time.monotonic()
            await action.takeoff()
            v = await self.wait_for("in_air", lambda x: x is True, self.args.land_timeout)
            t_air = time.monotonic() - t0

            def reached(pv: Any) -> bool:  # NED down, m; within 0.15 m of the take-off altitude
                return bool(-pv.position.down_m >= alt - 0.15)

            pv = await self.wait_for("position_velocity_ned", reached, self.args.land_timeout)
            return (
                f"in_air {v} after {t_air:.1f} s; {-pv.position.down_m:.2f} m up after "
                f"{time.monotonic() - t0:.1f} s (take-off altitude {alt} m)"
            )

        ok_takeoff = False
        name = "action: takeoff, then in_air and at the take-off altitude"
        if ok_arm:
            ok_takeoff, _ = await r.run(name, takeoff, timeout_s=self.args.land_timeout + tmo)
        else:
            r.skip(name, "not armed")
        if ok_takeoff:
            await self.in_air("after takeoff")
        else:
            for what in (
                "action: disarm in the air (after takeoff) is refused",
                "telemetry: still armed after the refused disarm (after takeoff)",
                "action: hold (after takeoff)",
                "action: land (after takeoff)",
                "telemetry: landed after land (after takeoff)",
                "action: disarm on the ground (after takeoff)",
            ):
                r.skip(what, "not in the air after takeoff")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--api", choices=["auto", "native", "grpc"], default="auto")
    parser.add_argument(
        "--start",
        choices=["both", "hover", "ground"],
        default="both",
        help="SITL sessions: in the air (hover), on the ground, or one of each (default)",
    )
    parser.add_argument("--sitl", default=str(DEFAULT_SITL), help="ihmpc-sitl executable")
    parser.add_argument(
        "--sitl-rev", metavar="REV", help="run the SITL of this git revision (git archive)"
    )
    parser.add_argument("--baud", type=int, default=921600)
    parser.add_argument("--duration", type=float, default=3600.0, help="SITL --duration, s")
    parser.add_argument("--step-timeout", type=float, default=10.0, help="s per step")
    parser.add_argument("--param-timeout", type=float, default=30.0, help="s for get_all_params")
    parser.add_argument("--land-timeout", type=float, default=20.0, help="s to land / take off")
    parser.add_argument("--takeoff-alt", type=float, default=1.5, help="m")
    parser.add_argument("--timeout", type=float, default=600.0, help="s for the whole check")
    parser.add_argument("--keep", metavar="DIR", help="keep the SITL logs, tap.log, mavsdk.log")
    parser.add_argument("--no-tap", action="store_true", help="connect MAVSDK to the SITL's pty")
    parser.add_argument(
        "--tap-nan-to-zero",
        action="store_true",
        help="diagnostic: the tap replaces NaN COMMAND_LONG parameters by 0 (docs/interop.md)",
    )
    parser.add_argument("--max-log-lines", type=int, default=15)
    parser.add_argument("-v", "--verbose", action="store_true", help="print MAVSDK's log")
    args = parser.parse_args(argv)

    report = Report("mavsdk_check")
    watchdog = Watchdog(args.timeout, report)
    with workdir(args.keep, "interop-mavsdk-", watchdog) as work:
        loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(check(args, report, watchdog, work))
        finally:
            # Not asyncio.run(): its executor shutdown would wait for a C call still blocked.
            with contextlib.suppress(Exception):
                loop.run_until_complete(loop.shutdown_asyncgens())
    watchdog.cancel()
    print(report.summary(), flush=True)
    return report.exit_status()


if __name__ == "__main__":
    status = main()
    sys.stdout.flush()
    # A MAVSDK thread still inside a blocking call must not keep the process alive.
    os._exit(status)
