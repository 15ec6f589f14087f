"""``ihmpc bench mpc``: the figures it reports are computed from real ticks (not timed here)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ihmpc.bench import qp_backend_times, run_mpc_bench
from ihmpc.cli import main


def test_bench_scenarios_fly_and_certify() -> None:
    backend, results = run_mpc_bench(
        hover_ticks=200, shift_ticks=200, repeats=1, goto_hold_ticks=30
    )
    assert backend == "daqp"
    hover, shift = results["hover"], results["setpoint_shift"]
    assert hover.solve_ms.size == 200 and shift.solve_ms.size == 200
    # Hover: constraints inactive, one pass of Algorithm 1, every tick certified.
    assert hover.iterations.max() == 1 and hover.certified.all()
    assert hover.max_position_error_m < 0.05
    # Set-point shift: constraints become active (more than one iteration somewhere), the
    # realised inputs never leave their bounds, and the vehicle comes back.
    assert shift.iterations.max() >= 2
    assert shift.max_bound_violation == 0.0
    assert shift.certified.mean() >= 0.99
    summary = shift.summary()
    assert summary["ticks"] == 200
    ms = summary["solve_ms"]
    assert isinstance(ms, dict) and 0 < ms["p50"] <= ms["p99"] <= ms["max"]


def test_bench_json_schema(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--hover-ticks", "60", "--repeats", "1", "--goto-hold-ticks", "40"]
    assert main(["bench", "mpc", "--json", *args]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"backend", "hover", "setpoint_shift", "goto"}
    goto = out.pop("goto")
    assert goto["ticks"] == 16 * 40 + 6 * 50 - 50 + 40
    assert goto["planless_ticks"] == 0 and goto["max_bound_violation"] == 0.0
    assert len(goto["reach_s"]) == 22
    assert 0 <= goto["cost_rises"] <= goto["cost_comparisons"] <= goto["ticks"]
    for name in ("hover", "setpoint_shift"):
        r = out[name]
        assert set(r) == {"ticks", "solve_ms", "iterations", "certified_fraction"}
        assert set(r["solve_ms"]) == {"p50", "p99", "max"}
        assert set(r["iterations"]) == {"mean", "max"}
        assert 0.0 <= r["certified_fraction"] <= 1.0
        assert all(np.isfinite(v) for v in r["solve_ms"].values())


def test_bench_with_piqp(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "mpc", "--json", "--backend", "piqp", "--hover-ticks", "30",
                 "--repeats", "1", "--goto-hold-ticks", "20"]) == 0  # fmt: skip
    assert json.loads(capsys.readouterr().out)["backend"] == "piqp"


def test_qp_times_without_piqp(monkeypatch: pytest.MonkeyPatch) -> None:
    """piqp is an extra (no armv7 wheel): the QP timings leave out a backend not installed
    instead of failing the bench."""
    import mpc.qp

    real = mpc.qp.make_backend

    def without_piqp(name: str, *args: object, **kwargs: object) -> object:
        if name == "piqp":
            raise ImportError("QP backend needs the 'piqp' package")
        return real(name, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(mpc.qp, "make_backend", without_piqp)
    times = qp_backend_times(repeats=3)
    assert times["piqp"] == {}
    assert set(times["daqp"]) == {"inactive", "active"}
    assert all(v > 0 for v in times["daqp"].values())
