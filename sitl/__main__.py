"""``ihmpc-sitl`` / ``python -m sitl``: a PX4 and the Flying Platform on a pseudo-terminal.

Prints one line with the link path on startup, runs until the scenario's duration has elapsed
(counted from OFFBOARD engagement), SIGTERM or SIGINT, then flushes its logs and exits 0. Exit
status 3: OFFBOARD was not engaged within ``--engage-timeout``; 2: bad arguments or configuration.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import logging
import os
import signal
import sys
from pathlib import Path
from types import FrameType

# One BLAS thread (docs/performance.md); before numpy is imported by the model.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np

from configs import files
from configs.schema import FieldError
from configs.vehicle import build_model, load_vehicle_params
from sitl.clock import LockstepRunner, RealTimeRunner
from sitl.codec import read_signing_key
from sitl.config import SitlConfig
from sitl.link import LinkStats, PtyLink
from sitl.perturbation import (
    PERTURBATION_FILE_NAME,
    TABLE,
    Perturbation,
    PerturbationError,
    load_perturbation,
)
from sitl.scenario_file import resolve_scenario, scenario_choices
from sitl.sim import Simulation, StartCondition
from sitl.truthlog import TruthLog, truth_columns
from sitl.vehicle import SimVehicle, sim_vehicle

logger = logging.getLogger("sitl")

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_NOT_ENGAGED = 3


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    parser = argparse.ArgumentParser(
        prog="ihmpc-sitl",
        description="Emulate a PX4 (MAVLink 2 on a UART) and the Flying Platform on a pty.",
    )
    parser.add_argument("--link", type=Path, required=True, help="symlink to create to the pty")
    parser.add_argument(
        "--config", type=Path, default=None, help="vehicle TOML (default: the shipped one)"
    )
    parser.add_argument(
        "--sitl-config", type=Path, default=None, help="SITL TOML (default: the shipped one)"
    )
    parser.add_argument("--baud", type=int, default=None, help="UART baud (default: sitl.toml)")
    parser.add_argument("--lockstep", action="store_true", help="lockstep clock (docs/sitl.md)")
    parser.add_argument(
        "--scenario",
        default="hover",
        metavar="NAME|FILE.toml",
        help=f"one of {', '.join(scenario_choices())}, or a scenario file (docs/flights.md)",
    )
    parser.add_argument("--duration", type=float, default=None, help="s after OFFBOARD engages")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log-dir", type=Path, default=None, help="truth.csv and events.csv")
    parser.add_argument("--latency-ms", type=float, default=None, help="added one-way latency")
    parser.add_argument("--corrupt-rate", type=float, default=None, help="byte corruption prob.")
    parser.add_argument("--start", choices=("hover", "ground"), default="hover")
    parser.add_argument(
        "--engage-timeout", type=float, default=None, help="exit 3 if no OFFBOARD by this sim time"
    )
    parser.add_argument(
        "--can-link",
        type=Path,
        default=None,
        help="also emulate a DroneCAN bus behind an slcan adapter on a second pty (docs/can.md)",
    )
    parser.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="sign and check MAVLink 2 with this 32-byte key (raw or hex; pymavlink's signing)",
    )
    replay = parser.add_argument_group("replaying a PX4 flight log (sitl/ulog_player.py)")
    replay.add_argument(
        "--ulog",
        type=Path,
        default=None,
        metavar="FLIGHT.ulg",
        help="stream this flight's estimated state, modes and set-points instead of simulating"
        " (open loop; --duration cuts it)",
    )
    replay.add_argument(
        "--ulog-origin",
        choices=("first", "log"),
        default="first",
        help="first: the first state's north/east at 0, 0 (default); log: positions as logged",
    )
    replay.add_argument(
        "--ulog-setpoint-lag",
        type=float,
        default=2.0,
        metavar="S",
        help="without logged set-points, the set-point is the position this long before",
    )
    parser.add_argument(
        "--engage-hold",
        type=float,
        default=None,
        metavar="S",
        help="lockstep: sim time waits at S s until the companion engages (at most [lockstep]"
        " timeout_s of wall time), so that engagement is repeatable",
    )
    parser.add_argument(
        "--perturbation",
        type=Path,
        default=None,
        metavar="FILE.toml",
        help="make the plant differ from the vehicle file by this file's [perturbation] table"
        " (docs/sitl.md)",
    )
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


class _StopFlag:
    """Raised by SIGTERM and SIGINT; the runners poll it (``stop()``)."""

    def __init__(self) -> None:
        self.stopping = False
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        logger.info("signal %d: stopping", signum)
        self.stopping = True

    def __call__(self) -> bool:
        return self.stopping


def _log_dir_ok(args: argparse.Namespace) -> bool:
    """``--log-dir``, if given, created and probed before anything starts (else one line)."""
    if args.log_dir is None:
        return True
    try:
        files.writable_dir(args.log_dir)
    except files.ConfigError as exc:
        print(f"ihmpc-sitl: --log-dir {exc}", file=sys.stderr)
        return False
    return True


def _configure(args: argparse.Namespace) -> SitlConfig:
    """The SITL file with the flags applied, re-validated (``file (command line): link.baud``)."""
    path = args.sitl_config if args.sitl_config is not None else files.sitl_config_path()
    cfg = SitlConfig.from_toml(path)
    link = {"baud": args.baud, "latency_ms": args.latency_ms, "corrupt_rate": args.corrupt_rate}
    return cfg.with_overrides(path, link=link)


def _perturbation(
    args: argparse.Namespace, cfg: SitlConfig, vehicle: SimVehicle
) -> Perturbation | None:
    """``--perturbation``'s, checked against the vehicle and the sensors (None without one).

    Raises
    ------
    PerturbationError
        ``file: perturbation.key: what is wrong``.
    """
    if args.perturbation is None:
        return None
    perturbation = load_perturbation(args.perturbation)
    try:
        perturbation.sensors(cfg.sensors)
        return perturbation.for_vehicle(vehicle)
    except FieldError as exc:
        raise PerturbationError(f"{args.perturbation}: {TABLE}.{exc.key}: {exc.what}") from None


def _report_perturbation(perturbation: Perturbation | None, log_dir: Path | None) -> None:
    """The perturbation applied, in the log and (in full) as ``perturbation.toml``."""
    if perturbation is None:
        return
    logger.info("perturbation: %s", perturbation.describe())
    if log_dir is not None:
        (log_dir / PERTURBATION_FILE_NAME).write_text(perturbation.to_toml())


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ihmpc-sitl``."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    if args.ulog is not None:
        return _replay_main(args)
    try:
        cfg = _configure(args)
        model = build_model(load_vehicle_params(args.config))
        vehicle = sim_vehicle(model, cfg.actuators)
        scenario = resolve_scenario(args.scenario)
        if args.duration is not None:
            scenario = dataclasses.replace(scenario, duration_s=args.duration)
        key = None if args.signing_key is None else read_signing_key(args.signing_key)
        perturbation = _perturbation(args, cfg, vehicle)
    except (OSError, ValueError, KeyError) as exc:
        print(f"ihmpc-sitl: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if not _log_dir_ok(args):
        return EXIT_USAGE
    if args.engage_hold is not None and not args.engage_hold >= 0.0:  # NaN too
        print(f"ihmpc-sitl: --engage-hold {args.engage_hold}: must be >= 0 s", file=sys.stderr)
        return EXIT_USAGE

    stop = _StopFlag()

    try:
        columns = truth_columns(
            vehicle.input_names, vehicle.names, vehicle.layout.n_motors, vehicle.layout.n_servos
        )
        log = TruthLog(args.log_dir, columns) if args.log_dir is not None else None
        _report_perturbation(perturbation, args.log_dir)
    except OSError as exc:
        print(f"ihmpc-sitl: --log-dir {files.os_error_text(exc)}", file=sys.stderr)
        return EXIT_USAGE
    can_bus = None
    if args.can_link is not None:
        # Imported only for a CAN link: the dronecan package costs ~0.2 s to load.
        from sitl.can.nodes import CanBusEmulator, CanSitlConfig

        can_bus = CanBusEmulator(CanSitlConfig(), layout=vehicle.layout)
    sim = Simulation(
        model=model,
        config=cfg,
        scenario=scenario,
        seed=args.seed,
        start=StartCondition(airborne=args.start == "hover"),
        lockstep=args.lockstep,
        log=log,
        can=can_bus,
        signing_key=key,
        perturbation=perturbation,
        engage_hold_s=args.engage_hold,
    )
    try:
        link = PtyLink(args.link, stats=sim.link_stats)
    except OSError as exc:
        print(
            f"ihmpc-sitl: --link {args.link}: cannot create: {exc.strerror or exc}", file=sys.stderr
        )
        return EXIT_USAGE
    can_link = None
    if args.can_link is not None:
        try:
            can_link = PtyLink(args.can_link, stats=LinkStats())
        except OSError as exc:
            link.close()
            print(
                f"ihmpc-sitl: --can-link {args.can_link}: cannot create: {exc.strerror or exc}",
                file=sys.stderr,
            )
            return EXIT_USAGE
    clock = "lockstep" if args.lockstep else "realtime"
    print(
        f"ihmpc-sitl: link {link.link_path} -> {link.slave_name} "
        f"({cfg.link.baud} baud, {clock}, scenario {scenario.name}, start {args.start}"
        f"{', signed' if key is not None else ''})",
        flush=True,
    )
    runner_cls = LockstepRunner if args.lockstep else RealTimeRunner
    if can_link is not None:
        print(
            f"ihmpc-sitl: can-link {can_link.link_path} -> {can_link.slave_name} (slcan, DroneCAN"
            " ESCs 20-22, servo 30)",
            flush=True,
        )
    runner = runner_cls(sim, link, stop, can_link)
    # Everything long-lived exists now: move it out of the collector's reach, so that a full
    # collection no longer stalls the real-time loop by tens of ms (docs/sitl.md).
    gc.collect()
    gc.freeze()
    status = EXIT_OK
    try:
        runner.run(max_time_s=args.engage_timeout)
        if args.engage_timeout is not None and sim.engaged_s is None and not stop():
            logger.error("OFFBOARD (or CAN) not engaged within %.1f s", args.engage_timeout)
            status = EXIT_NOT_ENGAGED
        elif args.engage_timeout is not None and not stop() and not sim.finished:
            runner.run()
    finally:
        link.close()
        if can_link is not None:
            can_link.close()
        if log is not None:
            log.close()
        logger.info(
            "t=%.3f done: %s link %s codec %s px4 %s",
            sim.time_s,
            runner.summary(),
            sim.link_stats,
            sim.codec.stats,
            sim.px4.stats,
        )
        if can_bus is not None:
            logger.info("can %s slcan %s", can_bus.stats, can_bus.adapter.counters)
    return status


def _replay_main(args: argparse.Namespace) -> int:
    """``--ulog``: a flight log played over the link by :class:`sitl.ulog_player.LogPlayer`."""
    from sitl.ulog_flight import UlogError
    from sitl.ulog_player import LogPlayer, load_for_replay

    if args.can_link is not None:
        print("ihmpc-sitl: --ulog: a replayed log has no CAN bus (--can-link)", file=sys.stderr)
        return EXIT_USAGE
    if args.perturbation is not None:
        print("ihmpc-sitl: --ulog: a replayed log has no plant to perturb", file=sys.stderr)
        return EXIT_USAGE
    try:
        cfg = _configure(args)
        period = cfg.physics.control_period_s
        # One step is one control period: a log is played, not integrated.
        cfg = dataclasses.replace(
            cfg, physics=dataclasses.replace(cfg.physics, rate_hz=1.0 / period)
        )
        flight = load_for_replay(args.ulog, setpoint_lag_s=args.ulog_setpoint_lag)
        key = None if args.signing_key is None else read_signing_key(args.signing_key)
    except (OSError, ValueError, KeyError) as exc:  # UlogError is a ValueError: one line
        text = str(exc) if isinstance(exc, UlogError) else f"{args.ulog}: {exc}"
        print(f"ihmpc-sitl: {text}", file=sys.stderr)
        return EXIT_USAGE
    if not _log_dir_ok(args):
        return EXIT_USAGE
    shift = (0.0, 0.0, 0.0)
    finite = np.flatnonzero(np.isfinite(flight.position_ned_m[:, :2]).all(axis=1))
    if args.ulog_origin == "first" and finite.size:  # the first state with a position
        p0 = flight.position_ned_m[finite[0]]
        shift = (-float(p0[0]), -float(p0[1]), 0.0)
    for line in flight.summary().splitlines():
        logger.info("ulog: %s", line)
    stop = _StopFlag()
    player = LogPlayer(
        flight,
        config=cfg,
        lockstep=args.lockstep,
        origin_shift_ned_m=shift,
        log_dir=args.log_dir,
        signing_key=key,
    )
    try:
        link = PtyLink(args.link, stats=player.link_stats)
    except OSError as exc:
        player.close()
        print(
            f"ihmpc-sitl: --link {args.link}: cannot create: {exc.strerror or exc}", file=sys.stderr
        )
        return EXIT_USAGE
    clock = "lockstep" if args.lockstep else "realtime"
    print(
        f"ihmpc-sitl: link {link.link_path} -> {link.slave_name} ({cfg.link.baud} baud, {clock},"
        f" replaying {args.ulog.name}: {flight.duration_s():.2f} s of PX4 {flight.px4_version})",
        flush=True,
    )
    runner = (LockstepRunner if args.lockstep else RealTimeRunner)(player, link, stop)
    gc.collect()
    gc.freeze()
    try:
        runner.run(max_time_s=args.duration)
    finally:
        link.close()
        player.close()
        logger.info(
            "t=%.3f done: %s; %s link %s codec %s",
            player.time_s,
            runner.summary(),
            player.summary(),
            player.link_stats,
            player.codec.stats,
        )
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
