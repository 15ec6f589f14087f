"""Instructions per call of each kernel, compiled and pure Python, counted by callgrind.

``instructions.py`` counts whole ticks; this script counts the pieces, on fixed data, both
ways: one Algorithm-1 solve of a hover state (the unrefined hull proves its plan), the exact
check of a constrained plan (stationary points and the monotone test), the refinement of the
paper's Fig. 2 curve (a path no bench tick takes: the monotone test decides every Flying
Platform row there), the QP rows of a tick, and one Algorithm-1 solve of a 1 m step. Usage
(from the repository root)::

    .venv/bin/python benchmarks/kernel_costs.py [--json OUT]

It re-runs itself under ``valgrind --tool=callgrind`` with the markers of ``instructions.py``
(collection on only inside a marked call, the harness measured and subtracted); each case runs
3 times unmarked, then 5 times marked, and the median is reported. ~1 min here.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for folder in (HERE, ROOT):
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))

from instructions import Marker, _read_dump, build_marker  # noqa: E402

REPEATS = 5


def cases(native: bool) -> dict[str, Callable[[], Any]]:
    """The calls to count, on one kernel choice."""
    import numpy as np

    from mpc import LaguerreBasis, Problem
    from mpc.certificate import CertificateKernel
    from mpc.models.flying_platform import FlyingPlatform

    model = FlyingPlatform()
    A, B = model.linearize()
    Q, R = model.cost_matrices()
    C, lo, hi = model.input_constraints()
    basis = LaguerreBasis(5, 5.0)
    problem = Problem(A, B, Q, R, C, lo, hi, basis, native=native)
    n_c, s = problem.n_constraints, basis.size
    hover = np.full(12, 1e-3)
    step = np.zeros(12)
    step[0] = 1.0
    base = np.ascontiguousarray((problem._KF @ step).reshape(n_c, s))
    solved = problem.solve(step, max_iterations=2)
    # The plan's constraint rows as τ-coefficients, (C ⊗ I_s) η.
    coeffs = np.ascontiguousarray(
        (np.kron(problem.C, np.eye(s)) @ solved.coefficients).reshape(n_c, s)
    )
    times = np.concatenate([problem._initial_times, np.array([0.05, 0.15, 0.3])])
    fig2 = np.array([[1.898, 0.471, -0.491, -0.647, -1.778]])
    kernel = CertificateKernel(basis, native=native)
    lo2, hi2 = np.array([-1.8]), np.array([8.0])
    rows = np.array([0])
    return {
        "Algorithm 1, hover state (the hull proves it)": lambda: problem._solve(
            hover, 0, max_iterations=2
        ),
        "exact check, 1 m step's plan": lambda: problem._check(coeffs),
        "refinement, Fig. 2 curve": lambda: kernel.refine(fig2, lo2, hi2, rows),
        "QP rows, 8 instants": lambda: problem._sampled_rows(times, base),
        "Algorithm 1, 1 m step": lambda: problem._solve(step, 0, max_iterations=2),
    }


def _child(library: Path, manifest: Path) -> int:
    marker = Marker(library)
    built = {flag: cases(flag) for flag in (True, False)}
    gc.collect()
    gc.freeze()
    gc.disable()
    marker.instrument(True)
    marker.harness("kernels")
    for flag, table in built.items():
        for name, fn in table.items():
            for _ in range(3):
                fn()
            for _ in range(REPEATS):
                marker.run({"kind": "case", "case": name, "native": flag}, fn)
    marker.instrument(False)
    manifest.write_text(json.dumps(marker.segments))
    return 0


def measure() -> dict[str, dict[str, float]]:
    """``{case: {"compiled": Ir, "python": Ir}}``, harness subtracted (medians)."""
    with tempfile.TemporaryDirectory(prefix="ihmpc-kernels-") as name:
        tmp = Path(name)
        library, manifest = build_marker(tmp), tmp / "segments.json"
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}
        subprocess.run(
            ["valgrind", "--tool=callgrind", "--instr-atstart=no", "--collect-atstart=no",
             "--dump-instr=no", "--dump-line=no", f"--log-file={tmp / 'vg.log'}",
             f"--callgrind-out-file={tmp / 'cg.out'}", sys.executable, __file__,
             "--child", str(library), str(manifest)],
            env=env, check=True,
        )  # fmt: skip
        segments = json.loads(manifest.read_text())
        counts = {}
        for path in tmp.glob("cg.out.*"):
            segment, ir = _read_dump(path)
            if segment is not None:
                counts[segment] = ir
    harness = statistics.median(counts[s["id"]] for s in segments if s["kind"] == "harness")
    out: dict[str, dict[str, list[float]]] = {}
    for seg in segments:
        if seg["kind"] == "case":
            kind = "compiled" if seg["native"] else "python"
            out.setdefault(seg["case"], {}).setdefault(kind, []).append(counts[seg["id"]] - harness)
    return {case: {k: statistics.median(v) for k, v in d.items()} for case, d in out.items()}


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--child", nargs=2, type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        return _child(*args.child)
    figures = measure()
    print(f"{'case':<46}{'compiled':>12}{'python':>12}{'ratio':>8}")
    for case, d in figures.items():
        print(f"{case:<46}{d['compiled']:>12,.0f}{d['python']:>12,.0f}"
              f"{d['python'] / d['compiled']:>8.1f}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
