"""``ihmpc plot``: one flight's figure, in the manner of the paper's Fig. 4.

Five panels on the scenario's time axis (s since OFFBOARD engaged): the position error (true
position − set-point, per NED axis, from the SITL's truth), the nine inputs grouped by axis —
``T_i1`` (forward), ``T_i2`` (right), ``T_i3`` (up) of the three fans, as realized by the
actuators (solid) and as commanded (thin) — with the controller's bounds (21)–(23) dashed,
and the execution time per tick (solve and tick-start → setpoint-written) with the ticks whose
solution was not certified marked. Without a truth log the error comes from the daemon's state
estimate; without the .tlog the ticks are placed on their own clock.

Drawn with matplotlib's Agg canvas directly (no pyplot, no global backend change); needs the
``plot`` extra.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from .flightlog import load_flight
from .metrics import RECOVERY_THRESHOLD_M, Bounds, flight_ticks

logger = logging.getLogger(__name__)

__all__ = ["plot_flight"]

_AXES = ("x", "y", "z")
_FAN_COLOURS = ("tab:blue", "tab:orange", "tab:green")


def plot_flight(log_dir: Path, output: Path, *, dpi: int = 110) -> Path:
    """Draw the figure of the flight in ``log_dir`` into ``output`` (PNG).

    Parameters
    ----------
    log_dir : Path
        A log folder (``ihmpc fly --log-dir``).
    output : Path
        The PNG to write (its folder is created).
    dpi : int
        Resolution, dots per inch.

    Raises
    ------
    FileNotFoundError
        ``log_dir`` holds no logs.
    ImportError
        matplotlib is not installed (the ``plot`` extra).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    flight = load_flight(log_dir)
    cfg = flight.folder / "ihmpcd.toml"
    bounds = Bounds.from_config(cfg if cfg.exists() else None)
    fig = Figure(figsize=(9.0, 11.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax_err, ax_t1, ax_t2, ax_t3, ax_time = fig.subplots(5, 1, sharex=True)
    clock = ""
    if flight.ticks is not None and "lockstep" in flight.ticks.header:
        clock = " (lockstep)" if flight.ticks.header["lockstep"] else " (real time)"
    fig.suptitle(f"ihmpc fly {flight.scenario}{clock}")

    # Ticks on the scenario clock (or their own).
    tick_t = None
    r = None
    if flight.ticks is not None and len(flight.ticks.records):
        mask = flight_ticks(flight)
        r = flight.ticks.records[mask]
        st = flight.tick_scenario_s
        tick_t = st[mask] if st is not None else r["t_s"] - r["t_s"][0]

    # 1. position error.
    truth = flight.truth
    flown: Any = None
    t: Any = None
    if truth is not None and len(truth):
        st = truth["scenario_t_s"]
        flown = np.isfinite(st) & ((truth.mode == "OFFBOARD") | (flight.output == "can"))
        t = st[flown]
        for i, a in enumerate(_AXES):
            e = truth[f"{a}_ned_m"][flown] - truth[f"sp_{a}_ned_m"][flown]
            ax_err.plot(t, e, label=f"{a} (NED)", lw=1.0, color=_FAN_COLOURS[i])
        ax_err.set_title("position error, true − set-point", fontsize=9)
    elif r is not None and tick_t is not None:
        for i, a in enumerate(_AXES):
            e = r["state"][:, i] - r["reference"][:, i]
            ax_err.plot(tick_t, e, label=f"{a} (NED)", lw=1.0, color=_FAN_COLOURS[i])
        ax_err.set_title("position error, estimate − set-point (no truth log)", fontsize=9)
    if r is not None and tick_t is not None and "effective_reference" in (r.dtype.names or ()):
        # The reference governor's effective reference (docs/algorithm.md §7), where it differs
        # from the requested one: the vehicle chases it toward a far set-point.
        gap = r["effective_reference"][:, :3] - r["reference"][:, :3]
        if np.nanmax(np.abs(gap), initial=0.0) > 1e-6:
            for i, a in enumerate(_AXES):
                ax_err.plot(tick_t, gap[:, i], ls="--", lw=0.8, color=_FAN_COLOURS[i],
                            label=f"{a} effective reference")  # fmt: skip
    for sign in (1, -1):
        ax_err.axhline(sign * RECOVERY_THRESHOLD_M, ls=":", lw=0.8, color="grey")
    ax_err.set_ylabel("m")
    ax_err.legend(loc="upper right", fontsize=8, ncol=3)

    # 2–4. inputs.
    draw = _fan_inputs if len(bounds.input_names) == 9 else _rotor_inputs
    draw((ax_t1, ax_t2, ax_t3), truth, flown, r, tick_t, bounds, t)

    # 5. execution time and certificates.
    if r is not None and tick_t is not None:
        ax_time.plot(tick_t, r["compute_s"] * 1e3, lw=0.6, color="tab:grey",
                     label="tick start → setpoint written")  # fmt: skip
        ax_time.plot(tick_t, r["solve_time_s"] * 1e3, lw=0.8, color="tab:purple",
                     label="solve")  # fmt: skip
        bad = (r["certified"] == 0) & (r["status"] != 255)
        none = r["status"] == 255
        top = float(np.nanmax(r["compute_s"])) * 1e3 if len(r) else 1.0
        top = top if math.isfinite(top) and top > 0 else 1.0
        if bad.any():
            ax_time.plot(tick_t[bad], np.full(bad.sum(), 1.05 * top), "|", color="red",
                         ms=8, label=f"not certified ({int(bad.sum())})")  # fmt: skip
        if none.any():
            ax_time.plot(tick_t[none], np.full(none.sum(), 1.12 * top), "|", color="k",
                         ms=8, label=f"no output ({int(none.sum())})")  # fmt: skip
        period = float(flight.ticks.header.get("period_s", 0.01)) if flight.ticks else 0.01
        ax_time.set_title(f"execution time per tick (period {period * 1e3:.0f} ms)", fontsize=9)
        ax_time.legend(loc="upper right", fontsize=7, ncol=2)
    ax_time.set_ylabel("ms")
    ax_time.set_xlabel(
        "scenario time, s (0: OFFBOARD engaged)"
        if flight.tick_scenario_s is not None or truth is not None
        else "time since the first tick, s"
    )
    for ax in (ax_err, ax_t1, ax_t2, ax_t3, ax_time):
        ax.grid(True, lw=0.3)
        ax.tick_params(labelsize=8)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=dpi)
    logger.info("plot written to %s", output)
    return output


def _fan_inputs(
    axes: Any, truth: Any, flown: Any, r: Any, tick_t: Any, bounds: Any, t: Any
) -> None:
    """The Flying Platform's 9 inputs, by axis: T_i1, T_i2, T_i3 of fans 1–3."""
    names = ("T_i1, forward", "T_i2, right", "T_i3, up")
    for j, ax in enumerate(axes):
        for i in range(3):
            col = _FAN_COLOURS[i]
            k = 3 * i + j
            if t is not None:
                ax.plot(t, truth[f"T{i + 1}{_AXES[j]}_n"][flown], lw=1.2, color=col,
                        label=f"fan {i + 1} realized")  # fmt: skip
            if r is not None and tick_t is not None:
                ax.plot(tick_t, r["u"][:, k], lw=0.6, color=col, alpha=0.6,
                        label=f"fan {i + 1} commanded")  # fmt: skip
        ax.axhline(bounds.thrust_lower_n[j], ls="--", lw=0.9, color="k")
        ax.axhline(bounds.thrust_upper_n[j], ls="--", lw=0.9, color="k")
        ax.set_ylabel("N")
        ax.set_title(f"{names[j]} (bounds dashed)", fontsize=9)
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)


def _rotor_inputs(
    axes: Any, truth: Any, flown: Any, r: Any, tick_t: Any, bounds: Any, t: Any
) -> None:
    """A multirotor's rotor thrusts: realized (truth) and commanded (tick log); third panel
    unused."""
    n = len(bounds.input_names)
    colours = [f"C{i}" for i in range(n)]
    for i in range(n):
        if t is not None:
            axes[0].plot(t, truth[bounds.input_names[i]][flown], lw=1.0, color=colours[i],
                         label=f"rotor {i + 1}")  # fmt: skip
        if r is not None and tick_t is not None:
            axes[1].plot(tick_t, r["u"][:, i], lw=0.8, color=colours[i], label=f"rotor {i + 1}")
    for ax, what in ((axes[0], "realized"), (axes[1], "commanded")):
        ax.axhline(float(np.min(bounds.thrust_lower_n)), ls="--", lw=0.9, color="k")
        ax.axhline(float(np.max(bounds.thrust_upper_n)), ls="--", lw=0.9, color="k")
        ax.set_ylabel("N")
        ax.set_title(f"rotor thrust, {what} (bounds dashed)", fontsize=9)
        ax.legend(loc="upper right", fontsize=7, ncol=min(n, 6))
    axes[2].set_visible(False)
