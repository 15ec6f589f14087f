"""Command line of ``ihmpc``.

``ihmpc bench mpc``, the controller in a nominal linear simulation; ``ihmpc fly``, a loopback
flight of ``ihmpcd`` against ``ihmpc-sitl``; ``ihmpc replay``, a recorded flight fed back through
the controller; ``ihmpc plot``, a flight's figure. docs/flights.md describes the last three;
``ihmpc campaign``, many flights against perturbed plants, docs/campaign.md.

A usage error, an unreadable or invalid file and a file or folder that cannot be written are
each one line on stderr naming the flag, the file or the key, and exit status 2, found before
anything runs; a flight that fails is exit status 1.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn, TextIO

if TYPE_CHECKING:
    from .campaign_spec import CampaignSpec
    from .fly import Progress

# One BLAS thread: OpenBLAS's pool turns microsecond LAPACK calls into millisecond stalls on
# busy cores (docs/performance.md). Must happen before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

__all__ = ["main"]

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """A usage error is one line, as every other error here (``--help`` shows the usage)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _UsageError(Exception):
    """A bad flag or file found before anything runs: :func:`main` prints it, exit status 2."""


def _output_path(target: str, flag: str) -> Path:
    """The file ``target`` that ``flag`` names, checked (its folder created and probed) and
    absolute, so that a flight or a replay does not run only to fail writing its result.

    Raises
    ------
    _UsageError
        ``FLAG PATH: cannot write: REASON``.
    """
    from configs.files import ConfigError, writable_file

    try:
        return writable_file(target)
    except ConfigError as exc:
        raise _UsageError(f"{flag} {exc}") from None


def _bench_link(args: argparse.Namespace) -> int:
    from .bench_link import run_link_bench, run_stop_bench

    try:
        rates = [float(r) for r in args.rates.split(",")]
    except ValueError:
        raise _UsageError(f"--rates {args.rates!r}: expected Hz, comma-separated") from None
    if not rates or min(rates) <= 0 or args.duration <= 0 or args.stop_cycles < 0:
        raise _UsageError("--rates, --duration must be > 0 and --stop-cycles >= 0")
    out: dict[str, object] = {}
    links = run_link_bench(rates, duration_s=args.duration, fill=args.fill)
    out["link"] = [r.summary() for r in links]
    stop = run_stop_bench(args.stop_cycles) if args.stop_cycles else None
    if stop is not None:
        out["stop"] = stop.summary()
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"ihmpc bench link — the real ihmpcd on a pty, a pymavlink stand-in PX4"
        f"{' filling a 921600-baud UART' if args.fill else ''}, {args.duration:g} s a rate"
    )
    print(
        f"{'ODOMETRY Hz':>12}{'to daemon kB/s':>16}{'setpoints Hz':>14}{'missed':>8}"
        f"{'interval ms p1/p50/p99/max':>30}{'daemon CPU':>12}"
    )
    for r in links:
        iv = r.interval_ms
        ivs = f"{iv['p1']:.2f}/{iv['p50']:.2f}/{iv['p99']:.2f}/{iv['max']:.2f}"
        print(
            f"{r.odometry_hz:>12g}{r.bytes_in_per_s / 1e3:>16.1f}{r.setpoint_hz:>14.2f}"
            f"{r.missed_ticks:>8d}{ivs:>30}{r.daemon_cpu_pct:>11.1f}%"
        )
    if stop is not None:
        ms = stop.stop_ms
        print(
            f"SIGTERM under a 1 kHz flood, {stop.cycles} cycles: stop ms p50 {ms['p50']:.0f}"
            f" p99 {ms['p99']:.0f} max {ms['max']:.0f}, over 1 s {stop.over_1_s},"
            f" bad exits {stop.bad_exits}, unreadable logs {stop.unreadable_logs},"
            f" killed before its handler {stop.killed_before_handler}"
        )
        for line in stop.bad_exit_details:
            print(f"  bad exit: {line}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from configs.files import ConfigError, read_toml
    from mpc import ControllerConfig

    from .bench import qp_backend_times, run_mpc_bench

    try:
        table = read_toml(args.config).get("controller", {})
        config = ControllerConfig.from_table(table, source=str(args.config))
    except ConfigError as exc:
        print(f"ihmpc bench: {exc}", file=sys.stderr)
        return EXIT_USAGE
    overrides = {
        k: v
        for k, v in (("backend", args.backend), ("max_iterations", args.max_iterations))
        if v is not None
    }
    config = dataclasses.replace(config, **overrides)
    try:
        backend, results = run_mpc_bench(
            config=config,
            vehicle=args.config,
            hover_ticks=args.hover_ticks,
            repeats=args.repeats,
            goto_hold_ticks=args.goto_hold_ticks,
        )
    except ConfigError as exc:  # the [vehicle] table (its rotors) read by the bench itself
        print(f"ihmpc bench: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.json:
        out = {"backend": backend, **{name: r.summary() for name, r in results.items()}}
        print(json.dumps(out))
        return 0
    print(
        f"ihmpc bench mpc — {Path(args.config).name}, backend {backend}, MAXITER"
        f" {config.max_iterations}, margin {config.margin}, s = {config.basis_size},"
        f" λ = {config.decay_per_s} 1/s"
    )
    header = f"{'scenario':<16}{'ticks':>7}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}"
    header += f"{'iter mean':>11}{'iter max':>10}{'certified':>11}"
    print(header)
    for name, r in results.items():
        s = r.summary()
        ms, it = s["solve_ms"], s["iterations"]
        assert isinstance(ms, dict) and isinstance(it, dict)
        print(
            f"{name:<16}{s['ticks']:>7}{ms['p50']:>9.3f}{ms['p99']:>9.3f}{ms['max']:>9.3f}"
            f"{it['mean']:>11.2f}{it['max']:>10d}{s['certified_fraction']:>10.2%} "
        )
    for name, r in results.items():
        print(
            f"{name}: statuses {r.statuses}, max |position error| "
            f"{r.max_position_error_m:.3f} m, max bound violation {r.max_bound_violation:.2e}"
        )
    goto = results["goto"]
    reached = [t for t in goto.reach_s if t is not None]
    print(
        f"goto: {goto.planless} ticks without a plan, {goto.statuses.get('fallback', 0)} on the "
        f"shifted plan; cost above the shifted plan's on {goto.cost_rises} of "
        f"{goto.cost_comparisons} ticks (at most {goto.max_cost_rise:.2%}); {len(reached)} of "
        f"{len(goto.reach_s)} set-points reached (< 5 cm)"
    )
    print(
        "goto: time to 5 cm, s: " + " ".join("-" if t is None else f"{t:.2f}" for t in goto.reach_s)
    )
    qp = qp_backend_times(vehicle=args.config)
    print("one condensed QP (9), median µs:")
    for backend_name, cases in qp.items():
        timed = ", ".join(f"{c} {v:.1f}" for c, v in cases.items())
        print(
            f"  {backend_name:<6} "
            + (timed or f"not installed (pip install 'ihmpc[{backend_name}]')")
        )
    return 0


def _progress_printer(stream: TextIO) -> Callable[[Progress], None]:
    """A progress line: rewritten in place on a terminal, one line per second otherwise."""
    tty = stream.isatty()
    last = {"second": -2.0}

    def show(p: Progress) -> None:
        if math.isnan(p.scenario_t_s):
            text = f"fly: {p.mode}, waiting for OFFBOARD (or CAN) engagement"
            second = -1.0
        else:
            text = (
                f"fly: {p.mode} t = {p.scenario_t_s:5.2f} / {p.duration_s:.2f} s,"
                f" position error {p.position_error_m:.3f} m"
            )
            second = math.floor(p.scenario_t_s)
        if tty:
            stream.write("\r" + text.ljust(72))
            stream.flush()
        elif second != last["second"]:
            stream.write(text + "\n")
            stream.flush()
        last["second"] = second

    return show


def _write_json(target: Path | None, obj: object) -> None:
    """Write ``obj`` as JSON to the file ``target`` (None: stdout)."""
    text = json.dumps(obj, indent=2) + "\n"
    if target is None:
        sys.stdout.write(text)
    else:
        target.write_text(text)  # checked by _output_path: an OSError now is main's to word


def _fly_paths(args: argparse.Namespace) -> tuple[Path | None, Path | None, Path | None]:
    """``--log-dir``, ``--json`` (unless ``-``) and ``--plot``, checked (created and probed)
    and made absolute against this process's folder before the children start in theirs.

    Raises
    ------
    _UsageError
        ``--log-dir PATH: cannot create: REASON`` and the like; ``--plot`` without matplotlib.
    """
    from configs.files import ConfigError, writable_dir

    log_dir = summary_json = plot = None
    if args.log_dir is not None:
        try:
            log_dir = writable_dir(args.log_dir).resolve()
        except ConfigError as exc:
            raise _UsageError(f"--log-dir {exc}") from None
    if args.json not in (None, "-"):
        summary_json = _output_path(args.json, "--json")
    if getattr(args, "plot", None) is not None:
        plot = _output_path(args.plot, "--plot")
        try:
            from . import plot as _  # noqa: F401 (matplotlib is an extra: say so before flying)
        except ImportError as exc:
            message = f"--plot: {exc}; install the plot extra: pip install -e '.[plot]'"
            raise _UsageError(message) from None
    return log_dir, summary_json, plot


def _fly_ulog(args: argparse.Namespace, ulog: Path, *, lockstep: bool) -> int:
    """A PX4 flight log replayed through the real daemon, and its report (ihmpc.ulog_report)."""
    import tempfile

    from configs.files import vehicle_config_path

    from .fly import FlightError, FlightSpec, check_spec, fly
    from .ulog_report import UlogReportError, format_report, report

    if getattr(args, "plot", None) is not None:
        raise _UsageError("--plot: not for a replayed log (plot the exported ULog instead)")
    spec = FlightSpec(
        scenario="hover",
        lockstep=lockstep,
        duration_s=args.duration,
        config=Path(args.config) if args.config else vehicle_config_path(),
        signing=getattr(args, "signing", False),
        ulog=ulog,
        ulog_origin=args.ulog_origin,
    )
    try:  # the log and the config before anything starts: a bad one is one line
        duration = check_spec(spec)
    except FlightError as exc:
        raise _UsageError(str(exc)) from None
    kept_log_dir, report_json, _ = _fly_paths(args)
    spec = dataclasses.replace(spec, config=spec.config.resolve())
    command = f"ihmpc {args.command}"
    with contextlib.ExitStack() as stack:
        if kept_log_dir is None:
            log_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ihmpc-")))
        else:
            log_dir = kept_log_dir
        clock = "lockstep" if lockstep else "real time"
        print(
            f"{command}: {ulog} ({duration:.1f} s of states, {clock}), logs in {log_dir}",
            file=sys.stderr,
        )
        try:
            fly(spec, log_dir)
        except FlightError as exc:
            print(f"{command}: {exc}", file=sys.stderr)
            return 1
        try:
            r = report(log_dir)
        except (UlogReportError, OSError, ValueError) as exc:
            print(f"{command}: no report: {exc} (logs in {log_dir})", file=sys.stderr)
            return 1
        out = sys.stderr if args.json == "-" else sys.stdout
        print(format_report(r), file=out)
        if args.json is not None:
            _write_json(report_json, r.to_json())
    return 0


def _fly(args: argparse.Namespace) -> int:
    import tempfile

    from .flightlog import load_flight
    from .fly import FlightError, FlightSpec, applied_perturbation, check_spec, fly
    from .metrics import format_summary, summarize

    if args.ulog is not None:
        if args.perturbation is not None:
            raise _UsageError("--perturbation: a replayed log has no plant to perturb")
        return _fly_ulog(args, Path(args.ulog), lockstep=args.lockstep)
    spec = FlightSpec(
        scenario=args.scenario,
        lockstep=args.lockstep,
        duration_s=args.duration,
        seed=args.seed,
        config=Path(args.config),
        engage_timeout_s=args.engage_timeout,
        tick_on_state=True if args.tick_on_state else None,
        output=args.output,
        signing=args.signing,
        perturbation=Path(args.perturbation) if args.perturbation is not None else None,
    )
    try:  # the files before the banner, as given: a bad one is one line
        check_spec(spec)
    except FlightError as exc:
        raise _UsageError(str(exc)) from None
    kept_log_dir, summary_json, plot = _fly_paths(args)
    spec = dataclasses.replace(spec, config=spec.config.resolve())
    with contextlib.ExitStack() as stack:
        if kept_log_dir is None:
            log_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ihmpc-")))
        else:
            log_dir = kept_log_dir
        clock = "lockstep" if args.lockstep else "real time"
        signed = ", signed" if args.signing else ""
        print(
            f"ihmpc fly: {args.scenario} ({clock}, output {args.output}{signed}), logs in"
            f" {log_dir}",
            file=sys.stderr,
        )
        show = _progress_printer(sys.stderr)
        try:
            result = fly(spec, log_dir, progress=show)
        except FlightError as exc:
            failure: FlightError | None = exc
        else:
            failure = None
        finally:
            if sys.stderr.isatty():  # end the progress line
                sys.stderr.write("\n")
        if failure is not None:
            print(f"ihmpc fly: {failure}", file=sys.stderr)
            return 1
        summary = summarize(load_flight(log_dir))
        perturbation = applied_perturbation(log_dir)
        out = sys.stderr if args.json == "-" else sys.stdout
        print(f"flown in {result.wall_s:.1f} s of wall time", file=out)
        print(format_summary(summary), file=out)
        if perturbation is not None:
            print(f"plant perturbation      {_describe_perturbation(perturbation)}", file=out)
        if args.json is not None:
            _write_json(summary_json, {**summary.to_json(), "perturbation": perturbation})
        if plot is not None:
            from .plot import plot_flight

            plot_flight(log_dir, plot)
            print(f"plot: {plot}", file=out)
    return 0


def _describe_perturbation(table: dict[str, object]) -> str:
    """The applied perturbation's keys that are not identity, as the SITL logs them."""
    from sitl.perturbation import Perturbation, parse_perturbation

    try:
        return parse_perturbation({"perturbation": table}).describe()
    except ValueError:  # written by the SITL itself: only a hand-edited log gets here
        return str(table) if table != Perturbation().to_table() else "none"


def _campaign(args: argparse.Namespace) -> int:
    """``ihmpc campaign``: fly a campaign (or resume it), re-fly one flight, or compare two."""
    from configs.files import ConfigError, writable_dir

    from .campaign import CampaignInterruptedError, read_journal, run_campaign
    from .campaign_report import (
        compare_rows,
        plot_distributions,
        read_table,
        write_summary,
        write_table,
    )
    from .campaign_spec import SpecError, load_spec

    try:
        spec = load_spec(args.spec)
    except SpecError as exc:
        raise _UsageError(str(exc)) from None
    flights = spec.flights if args.flights is None else args.flights
    for flag, value in (("--flights", args.flights), ("--workers", args.workers)):
        if value is not None and value < 1:
            raise _UsageError(f"{flag} {value}: must be >= 1")
    if args.timeout is not None and not args.timeout > 0:
        raise _UsageError(f"--timeout {args.timeout}: must be > 0 s")
    if args.reflight is not None and not 0 <= args.reflight < flights:
        raise _UsageError(f"--reflight {args.reflight}: not a flight of 0 … {flights - 1}")
    try:
        out = writable_dir(args.out or f"campaign-{spec.name}").resolve()
    except ConfigError as exc:
        raise _UsageError(f"--out {exc}") from None
    if args.cluster is not None:
        try:
            import distributed  # noqa: F401 (an extra: say so before anything runs)
        except ImportError as exc:
            raise _UsageError(
                f"--cluster: {exc}; install the campaign extra: pip install -e '.[campaign]'"
            ) from None
    if args.compare is not None:
        other = Path(args.compare)
        try:
            differences = compare_rows(read_table(out), read_table(other))
        except (OSError, ValueError) as exc:
            raise _UsageError(f"--compare: {exc}") from None
        for line in differences[:50]:
            print(line)
        print(f"{out} and {other}: " + ("the same rows" if not differences else
              f"{len(differences)} differences"))  # fmt: skip
        return 0 if not differences else 1
    if args.reflight is not None:
        return _reflight(spec, out, args.reflight, args.timeout, read_journal(out))
    where = (
        f"cluster {args.cluster}" if args.cluster else f"{args.workers or os.cpu_count()} workers"
    )
    print(
        f"ihmpc campaign: {spec.name}, {flights} flights of {', '.join(spec.scenarios)},"
        f" {where}, results in {out}",
        file=sys.stderr,
    )
    status = 0
    try:
        result = run_campaign(
            spec, out, flights=flights, workers=args.workers, cluster=args.cluster,
            timeout_s=args.timeout, progress=sys.stderr,
            notice=lambda text: print(f"ihmpc campaign: {text}", file=sys.stderr),
        )  # fmt: skip
        rows = result.rows
        print(
            f"flown {result.flown} flights in {result.wall_s:.1f} s of wall time", file=sys.stderr
        )
    except CampaignInterruptedError as exc:
        rows = sorted(read_journal(out).values(), key=lambda r: int(r["index"]))
        print(
            f"\nihmpc campaign: interrupted ({exc}): {len(rows)} of {flights} flights finished;"
            " the same command resumes it",
            file=sys.stderr,
        )
        status = 130
    except SpecError as exc:
        raise _UsageError(str(exc)) from None
    table = write_table(rows, out)
    print(write_summary(rows, out, spec_path=args.spec))
    plot = plot_distributions(rows, out / "distributions.png")
    print(f"table {table}, summary {out / 'summary.txt'}" + (f", plots {plot}" if plot else ""))
    if status == 0 and any(r.get("error") for r in rows):
        status = 1
    return status


def _reflight(
    spec: CampaignSpec,
    out: Path,
    index: int,
    timeout: float | None,
    journal: dict[int, dict[str, object]],
) -> int:
    """One flight of a campaign flown again alone, compared with the campaign's row."""
    from .campaign import default_timeout_s, make_task, run_flight
    from .campaign_report import compare_rows

    task = make_task(
        spec, index, out / "reflight",
        timeout_s=default_timeout_s(spec) if timeout is None else timeout,
    )  # fmt: skip
    print(f"ihmpc campaign: flight {index} alone: {task.command()}", file=sys.stderr)
    row = run_flight(task)
    if row["error"]:
        print(f"ihmpc campaign: flight {index}: {row['error']}", file=sys.stderr)
        return 1
    shown = (
        "scenario", "noise_seed", "rms_position_error_m", "max_position_error_m",
        "recovery_time_s", "input_bound_violation", "certified_fraction",
        "final_position_error_m", "ticks_without_plan", "supervisor_transitions",
    )  # fmt: skip
    for key in shown:
        print(f"{key:<24}{row[key]}")
    if index not in journal:
        print(f"flight {index} is not in {out}'s journal yet: nothing to compare with")
        return 0
    differences = compare_rows([journal[index]], [row])
    for line in differences:
        print(line)
    print(
        f"the same figures as the campaign's flight {index}"
        if not differences
        else f"{len(differences)} figures differ from the campaign's flight {index}"
    )
    return 0 if not differences else 1


def _replay(args: argparse.Namespace) -> int:
    from .replay import ReplayError, format_report, replay

    if args.log.endswith(".ulg"):  # a PX4 flight: through the real daemon, in lockstep
        if args.against is not None:
            raise _UsageError("--against: not for a PX4 flight log")
        return _fly_ulog(args, Path(args.log), lockstep=True)

    report_json = _output_path(args.json, "--json") if args.json not in (None, "-") else None
    try:
        report = replay(
            Path(args.log),
            against=Path(args.against) if args.against else None,
            config=Path(args.config) if args.config else None,
            tolerance=args.tolerance,
            can_tolerance=args.can_tolerance,
        )
    except (ReplayError, FileNotFoundError, ValueError) as exc:
        print(f"ihmpc replay: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(format_report(report))
    if args.json is not None:
        _write_json(report_json, report.to_json())
    return 0 if report.ok else 1


def _plot(args: argparse.Namespace) -> int:
    try:
        from .plot import plot_flight
    except ImportError as exc:
        print(
            f"ihmpc plot: {exc}; install the plot extra: pip install -e '.[plot]'", file=sys.stderr
        )
        return EXIT_USAGE
    output = _output_path(args.output, "-o")
    try:
        plot_flight(Path(args.log_dir), output)
    except (FileNotFoundError, ValueError) as exc:
        print(f"ihmpc plot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(args.output)
    return 0


def _export(args: argparse.Namespace) -> int:
    from .ulog_export import ExportError, export_ulog, find_tick_log, format_summary

    try:  # the input before the output: a missing log creates no folder for the result
        log = find_tick_log(args.log)
    except ExportError as exc:
        raise _UsageError(str(exc)) from None
    output = _output_path(args.ulog, "--ulog")
    try:
        summary = export_ulog(log, output, config=args.config)
    except ExportError as exc:
        raise _UsageError(str(exc)) from None
    print(format_summary(summary))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ihmpc`` console script."""
    from configs.files import vehicle_config_path

    from .replay import DEFAULT_CAN_TOLERANCE, DEFAULT_TOLERANCE_N

    default_config = str(vehicle_config_path())  # the shipped file, wherever installed

    parser = _Parser(prog="ihmpc", description=__doc__)
    parser.add_argument("--log-level", default="WARNING")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="target", required=True)
    mpc_bench = bench_sub.add_parser("mpc", help="the controller in a nominal linear simulation")
    mpc_bench.add_argument("--json", action="store_true", help="print one JSON object")
    mpc_bench.add_argument("--config", default=default_config, help="vehicle TOML")
    mpc_bench.add_argument("--backend", choices=("daqp", "piqp"), default=None)
    mpc_bench.add_argument("--max-iterations", type=int, default=None)
    mpc_bench.add_argument("--hover-ticks", type=int, default=2000)
    mpc_bench.add_argument("--repeats", type=int, default=5)
    mpc_bench.add_argument(
        "--goto-hold-ticks", type=int, default=2000, help="ticks each goto set-point is held"
    )
    mpc_bench.set_defaults(func=_bench)
    link_bench = bench_sub.add_parser(
        "link", help="the real daemon under a flood of ODOMETRY (and SIGTERM under it)"
    )
    link_bench.add_argument("--rates", default="100,500,1000", help="ODOMETRY rates, Hz")
    link_bench.add_argument("--duration", type=float, default=10.0, help="s measured a rate")
    link_bench.add_argument(
        "--fill", action="store_true", help="fill the rest of a 921600-baud UART with telemetry"
    )
    link_bench.add_argument(
        "--stop-cycles", type=int, default=0, help="then time this many SIGTERM stops"
    )
    link_bench.add_argument("--json", action="store_true", help="print one JSON object")
    link_bench.set_defaults(func=_bench_link)

    from sitl.scenario_file import ScenarioError, resolve_scenario, scenario_choices

    def scenario_arg(spec: str) -> str:
        """A scenario name or a valid scenario file (checked now, for a usage error)."""
        try:
            resolve_scenario(spec)
        except ScenarioError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return spec

    fly = sub.add_parser(
        "fly",
        help="a loopback flight: ihmpc-sitl and ihmpcd on a pty",
        description="Start ihmpc-sitl and ihmpcd on a pty, fly a scenario, print a summary.",
    )
    fly.add_argument(
        "--scenario",
        default="hover",
        type=scenario_arg,
        metavar="NAME|FILE.toml",
        help=f"one of {', '.join(scenario_choices())}, or a scenario file (docs/flights.md)",
    )
    fly.add_argument("--lockstep", action="store_true", help="lockstep clock (else real time)")
    fly.add_argument("--duration", type=float, default=None, help="s after OFFBOARD engages")
    fly.add_argument(
        "--output",
        default="mavlink",
        choices=("mavlink", "can"),
        help="daemon output: SET_ACTUATOR_CONTROL_TARGET (mavlink) or DroneCAN over slcan (can)",
    )
    fly.add_argument("--log-dir", default=None, help="keep the logs here (default: discarded)")
    fly.add_argument("--json", default=None, metavar="FILE", help="summary as JSON ('-': stdout)")
    fly.add_argument("--plot", default=None, metavar="FILE.png", help="write the flight's plot")
    fly.add_argument("--seed", type=int, default=0, help="SITL noise seed")
    fly.add_argument("--config", default=default_config, help="vehicle and daemon TOML")
    fly.add_argument("--engage-timeout", type=float, default=10.0, help="sim s to OFFBOARD")
    fly.add_argument(
        "--tick-on-state",
        action="store_true",
        help="the daemon ticks on each state message (its --lockstep) even in real time",
    )
    fly.add_argument(
        "--signing",
        action="store_true",
        help="MAVLink 2 signing on the link (a fresh key; the SITL signs with pymavlink's code)",
    )
    fly.add_argument(
        "--perturbation",
        default=None,
        metavar="FILE.toml",
        help="perturb the SITL's plant (mass, inertia, actuators, sensors; docs/sitl.md); the"
        " controller keeps its model",
    )
    fly.add_argument(
        "--ulog",
        default=None,
        metavar="FLIGHT.ulg",
        help="replay a PX4 flight log open loop instead of a scenario (docs/ulog.md)",
    )
    fly.add_argument(
        "--ulog-origin",
        choices=("first", "log"),
        default="first",
        help="--ulog: the first state's north/east at 0, 0 (first) or as logged (log)",
    )
    fly.set_defaults(func=_fly)

    campaign = sub.add_parser(
        "campaign",
        help="many lockstep flights with perturbed plants, in parallel (docs/campaign.md)",
        description="Fly a campaign: scenarios x seeds x perturbation distributions, N lockstep"
        " flights on a local pool or a Dask cluster; resumes an interrupted one.",
    )
    campaign.add_argument("spec", metavar="SPEC.toml", help="campaign file, or a shipped name")
    campaign.add_argument("--flights", type=int, default=None, help="N (default: the spec's)")
    campaign.add_argument(
        "--workers", type=int, default=None, help="flights at a time (default: the core count)"
    )
    campaign.add_argument(
        "--out", default=None, metavar="DIR", help="results (default: ./campaign-NAME)"
    )
    campaign.add_argument(
        "--cluster", default=None, metavar="ADDRESS", help="a Dask scheduler (tcp://host:port)"
    )
    campaign.add_argument(
        "--timeout", type=float, default=None, metavar="S", help="wall-time limit of a flight"
    )
    campaign.add_argument(
        "--reflight", type=int, default=None, metavar="INDEX",
        help="fly flight INDEX alone and compare it with the campaign's row",
    )  # fmt: skip
    campaign.add_argument(
        "--compare", default=None, metavar="DIR",
        help="compare --out's rows with DIR's (the flights' figures, not the timings)",
    )  # fmt: skip
    campaign.set_defaults(func=_campaign)

    replay = sub.add_parser(
        "replay",
        help="feed a recorded flight to the controller and compare the inputs",
        description="Replay a log folder, tick log (.ihtl) or .tlog through a fresh controller;"
        " or a PX4 flight log (.ulg) through ihmpc-sitl and ihmpcd in lockstep (docs/ulog.md).",
    )
    replay.add_argument("log", help="log folder, .ihtl, .tlog, or a PX4 flight log .ulg")
    replay.add_argument("--against", default=None, help="compare with this log's inputs instead")
    replay.add_argument(
        "--tolerance", type=float, default=DEFAULT_TOLERANCE_N, help="largest deviation, N"
    )
    replay.add_argument(
        "--can-tolerance",
        type=float,
        default=DEFAULT_CAN_TOLERANCE,
        help="largest CAN command deviation, quanta (1 RawCommand count, 1 float16 flap step)",
    )
    replay.add_argument("--config", default=None, help="controller TOML (default: see docs)")
    replay.add_argument("--json", default=None, metavar="FILE", help="report as JSON")
    ulog_group = replay.add_argument_group(
        "a PX4 flight log (FLIGHT.ulg): streamed through ihmpc-sitl into ihmpcd in lockstep"
    )
    ulog_group.add_argument("--log-dir", default=None, help="keep the logs here")
    ulog_group.add_argument("--duration", type=float, default=None, help="s of the log to play")
    ulog_group.add_argument(
        "--ulog-origin", choices=("first", "log"), default="first", help="as ihmpc fly's"
    )
    replay.set_defaults(func=_replay)

    plot = sub.add_parser("plot", help="a flight's figure (paper Fig. 4 style)")
    plot.add_argument("log_dir", help="log folder (ihmpc fly --log-dir)")
    plot.add_argument("-o", "--output", required=True, help="PNG file")
    plot.set_defaults(func=_plot)

    export = sub.add_parser(
        "export",
        help="a tick log as a ULog file for PX4's tools (docs/ulog.md)",
        description="Export a tick log (.ihtl, or a log folder holding one) as a ULog file.",
    )
    export.add_argument("log", help="tick log (.ihtl) or log folder (ihmpc fly --log-dir)")
    export.add_argument("--ulog", required=True, metavar="OUT.ulg", help="the ULog file")
    export.add_argument(
        "--config", default=None, help="daemon TOML, if the tick log does not carry its text"
    )
    export.set_defaults(func=_export)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    from configs.files import os_error_text

    command = f"ihmpc {args.command}"
    try:
        result: int = args.func(args)
    except _UsageError as exc:
        print(f"{command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # `ihmpc bench mpc | head`: the reader left; not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes stdout
        return 0
    except OSError as exc:  # a file checked before, but gone or full since: one line too
        logging.getLogger(__name__).debug("%s stopped by an OSError", command, exc_info=True)
        print(f"{command}: {os_error_text(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # Ctrl-C: a flight has stopped its children (ihmpc.fly)
        print(f"\n{command}: interrupted", file=sys.stderr)
        return 130
    return result


if __name__ == "__main__":
    sys.exit(main())
