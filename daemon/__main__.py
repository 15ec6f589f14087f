"""``ihmpcd`` / ``python -m daemon``: the command line.

Exit status: 0 after a clean stop (SIGTERM, SIGINT), 2 for a configuration error (a bad
flag, an unreadable or invalid file, a log folder that cannot be created or written), 1 for
any other failure at start-up. Each failure is one line on stderr naming the file, the key or
the flag (``ihmpcd: flying_platform.toml (command line): recording.log_dir = /var/log/x:
cannot create: Permission denied``), never a traceback.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys
from collections.abc import Sequence
from types import FrameType
from typing import Any, NoReturn

# One BLAS thread: OpenBLAS's pool turns microsecond LAPACK calls into millisecond stalls on
# busy cores (docs/performance.md). Must happen before numpy is imported (by daemon.config).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


# A SIGTERM during the start-up (imports, config, the controller's build: about half a second)
# would otherwise kill the process by the signal's default action: a stop that is not clean
# (exit -15, no summary). It is noted here, before anything heavy is imported, and honoured as
# soon as the daemon can act on it.
_stop_requested = False


def _note_stop(signum: int, _frame: FrameType | None) -> None:
    global _stop_requested
    _stop_requested = True


if __name__ == "__main__":  # python -m daemon; the console script installs it in main()
    for _sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(_sig, _note_stop)

from configs import files  # after the start-up signal handler
from daemon.config import DaemonConfig, load_config
from daemon.errors import ConfigError, DaemonError

logger = logging.getLogger("daemon")

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_CONFIG = 2


class _Parser(argparse.ArgumentParser):
    """A usage error is one line, as every other start-up error (``--help`` shows the usage)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_CONFIG, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (flags override the config file)."""
    p = _Parser(
        prog="ihmpcd",
        description="Companion-computer MPC daemon: state from the PX4 over serial MAVLink, "
        "infinite-horizon MPC every tick, actuator setpoints back.",
    )
    p.add_argument("--config", required=True, help="TOML file ([vehicle], [controller], ...)")
    p.add_argument("--device", help="serial device (overrides [link] device)")
    p.add_argument("--baud", type=int, help="baud rate (overrides [link] baud)")
    p.add_argument("--log-dir", help="record tick log and .tlog here ([recording] log_dir)")
    p.add_argument(
        "--lockstep",
        action="store_true",
        default=None,
        help="tick on each new state instead of the clock (ihmpc-sitl --lockstep)",
    )
    p.add_argument(
        "--output",
        choices=["mavlink", "can"],
        help="actuator output backend (overrides [output] backend)",
    )
    p.add_argument(
        "--can-interface",
        choices=["socketcan", "slcan", "virtual"],
        help="python-can interface (overrides [can] interface)",
    )
    p.add_argument("--can-channel", help="CAN channel or slcan device (overrides [can] channel)")
    p.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="log level (default INFO)",
    )
    p.add_argument("--check-config", action="store_true", help="validate the config and exit")
    return p


def configure(args: argparse.Namespace) -> DaemonConfig:
    """Load the config, apply the flags and check the log folder (:func:`check_log_dir`)."""
    cfg = load_config(args.config)
    cfg = cfg.with_overrides(
        link={"device": args.device, "baud": args.baud},
        recording={"log_dir": args.log_dir},
        loop={"lockstep": args.lockstep},
        output={"backend": args.output},
        can={"interface": args.can_interface, "channel": args.can_channel},
    )
    source = f"{cfg.path} (command line)" if args.log_dir is not None else f"{cfg.path}"
    check_log_dir(cfg, source=source)
    return cfg


def check_log_dir(cfg: DaemonConfig, *, source: str) -> None:
    """Create ``[recording] log_dir`` if needed and probe it with a file, before anything starts.

    A folder that cannot be created or written is a configuration error found now, not a
    recorder's traceback once the link is up. Not checked with ``log_dir = ""`` (no recording).

    Raises
    ------
    ConfigError
        ``source: recording.log_dir = PATH: cannot create: REASON`` (or ``cannot write``).
    """
    log_dir = cfg.recording.log_dir
    if not log_dir:
        return
    try:
        files.writable_dir(log_dir, error=ConfigError)
    except ConfigError as exc:
        raise ConfigError(f"{source}: recording.log_dir = {exc}") from None


async def _amain(cfg: DaemonConfig, controller: Any) -> None:
    from daemon.actuators import ActuatorMap
    from daemon.app import Daemon

    daemon = Daemon(cfg, controller=controller, actuators=ActuatorMap.for_model(controller.model))
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, daemon.stop)
    if _stop_requested:  # a signal came while it was being built: start and stop at once
        daemon.stop()
    await daemon.run()


def load_controller(cfg: DaemonConfig) -> Any:
    """Build ``mpc.Controller`` from the config's ``[vehicle]`` and ``[controller]``.

    The tables were read with the rest of the file (:func:`daemon.config.load_config`);
    :mod:`configs.vehicle` validates them into the model's and the controller's dataclasses.

    Raises
    ------
    ConfigError
        With the controller's own ``file: table.key: what is wrong`` message.
    """
    from configs.vehicle import build_controller, parse_vehicle

    document = {"vehicle": cfg.vehicle, "controller": cfg.controller}
    try:
        return build_controller(*parse_vehicle(document, source=cfg.path))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ihmpcd``."""
    for sig in (signal.SIGTERM, signal.SIGINT):
        if signal.getsignal(sig) is not _note_stop:
            signal.signal(sig, _note_stop)
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level,
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        cfg = configure(args)
        controller = load_controller(cfg)
        if cfg.output.backend == "can":  # the [can] tables against the vehicle's actuators
            from daemon.actuators import ActuatorMap
            from daemon.can.backend import check_can_layout

            check_can_layout(
                cfg.can, ActuatorMap.for_model(controller.model).layout, source=str(cfg.path)
            )
    except DaemonError as exc:
        print(f"ihmpcd: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    if args.check_config:
        print(f"{cfg.path}: OK")
        return EXIT_OK
    if _stop_requested:
        logger.info("stopped during start-up (signal before the loop ran)")
        return EXIT_OK
    try:
        asyncio.run(_amain(cfg, controller))
    except KeyboardInterrupt:
        return EXIT_OK
    except (DaemonError, OSError) as exc:
        # The recorder's files, opened when the daemon is built (the folder was probed, but a
        # disk fills, a file is refused): one line, worded by the daemon (a RecorderError is
        # both) or as PATH: REASON; the trace for debugging.
        logger.debug("ihmpcd stopped at start-up", exc_info=True)
        text = str(exc) if isinstance(exc, DaemonError) else files.os_error_text(exc)
        print(f"ihmpcd: {text}", file=sys.stderr)
        return EXIT_FAILURE
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
