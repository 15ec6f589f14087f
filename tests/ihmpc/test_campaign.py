"""``ihmpc campaign``: the spec's checks, reproducible draws, and short real campaigns — the same
rows with one worker, two workers, after an interruption (SIGINT, SIGKILL) and resume, and on a
Dask LocalCluster; a flight re-flown alone; a failed flight is a row."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from ihmpc.campaign import JOURNAL_FILE, read_journal
from ihmpc.campaign_report import compare_rows, read_table, summarize, write_table
from ihmpc.campaign_spec import CampaignSpec, draw, load_spec
from ihmpc.cli import main

REPO = Path(__file__).resolve().parents[2]
SPEC = """\
name = "t"
seed = 7
flights = 3
scenarios = ["hover", "gust", "setpoint_shift"]
duration_s = 2.0

[perturbation]
mass_scale = { uniform = [0.95, 1.05] }
inertia_scale = { uniform = [0.7, 1.3], shared = true }
motor_lag_scale = { uniform = [0.5, 2.0] }
servo_offset_rad = { normal = [0.0, 0.005], clip = [-0.0175, 0.0175] }
"""


def _spec_file(folder: Path, text: str = SPEC, name: str = "spec.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------ the spec
@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("flight = 3\n", "spec.toml: flight: unknown key (known: config, description, duration_s"),
        ("[perturbation]\nmass = 1.0\n", "spec.toml: perturbation.mass: unknown key (known: com"),
        (
            "[perturbation]\nmass_scale = { uniform = [1.2, 0.8] }\n",
            "perturbation.mass_scale.uniform: low 1.2 > high 0.8",
        ),
        (
            "[perturbation]\nmass_scale = { normal = [1.0, -0.1] }\n",
            "perturbation.mass_scale.normal: std must be >= 0, got -0.1",
        ),
        (
            "[perturbation]\nmass_scale = { uniform = [0.0, 1.2] }\n",
            "perturbation.mass_scale.uniform: 0.0 is outside mass_scale's range: must be > 0",
        ),
        (
            "[perturbation]\nmass_scale = -1.0\n",
            "spec.toml: perturbation.mass_scale: must be > 0, got -1.0",
        ),
        (
            "[perturbation]\nmass_scale = { uniform = [nan, 1.2] }\n",
            "perturbation.mass_scale.uniform: expected a finite number, got nan",
        ),
        (
            "[perturbation]\nmass_scale = { normal = [1.0, 0.3] }\n",
            "mean ± 6 σ reaches -0.8, outside mass_scale's range (add clip = [low, high])",
        ),
        (
            "[perturbation]\nmass_scale = { uniform = [0.9, 1.1], shared = true }\n",
            "perturbation.mass_scale.shared: only for a key with several values",
        ),
        (
            "[perturbation]\nmass_scale = { uniform = [0.9, 1.1], spread = 2 }\n",
            "perturbation.mass_scale.spread: unknown key (known: uniform, normal, clip, shared)",
        ),
        (
            "[perturbation]\nmotor_lag_scale = [1.0, 2.0]\n",
            "perturbation.motor_lag_scale: expected one value or 3 (one per motor",
        ),
    ],
)
def test_bad_specs_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], change: str, message: str
) -> None:
    base = SPEC.split("[perturbation]")[0]
    text = change + base if not change.startswith("[") else base + change
    spec = _spec_file(tmp_path, text)
    assert main(["campaign", str(spec), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_more_bad_specs_and_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cases = [
        (SPEC.replace("seed = 7\n", ""), [], "spec.toml: seed: missing (required)"),
        (SPEC.replace('"hover"', '"hovr"'), [], "spec.toml: scenarios[0]: unknown scenario 'hovr'"),
        (
            'config = "' + str(REPO / "configs" / "x500.toml") + '"\n' + SPEC,
            [],
            "perturbation.servo_offset_rad: a multirotor has no servos",
        ),
        (SPEC, ["--flights", "0"], "--flights 0: must be >= 1"),
        (SPEC, ["--reflight", "3"], "--reflight 3: not a flight of 0 … 2"),
    ]
    for text, flags, message in cases:
        spec = _spec_file(tmp_path, text)
        assert main(["campaign", str(spec), "--out", str(tmp_path / "out"), *flags]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["campaign", str(_spec_file(tmp_path)), "--out", str(blocker / "out")]) == 2
    assert "--out " in capsys.readouterr().err


def test_the_shipped_example_is_the_acceptance_campaign() -> None:
    spec = load_spec("example")
    assert spec.flights == 200 and spec.scenarios == ("hover", "setpoint_shift", "gust")
    d = spec.distributions
    assert (d["mass_scale"].low, d["mass_scale"].high) == (0.8, 1.2)
    assert (d["inertia_scale"].low, d["inertia_scale"].high) == (0.7, 1.3)
    assert (d["motor_lag_scale"].low, d["motor_lag_scale"].high) == (0.5, 2.0)
    assert d["servo_offset_rad"].high == pytest.approx(0.0174533, rel=1e-5)


def _spec(tmp_path: Path, text: str = SPEC) -> CampaignSpec:
    return load_spec(str(_spec_file(tmp_path, text)))


def test_draws_depend_on_the_seed_and_the_index_alone(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    forward = [draw(spec, i) for i in range(3)]
    assert [draw(spec, i) for i in (2, 1, 0)][::-1] == forward
    assert [d.scenario for d in forward] == ["hover", "gust", "setpoint_shift"]
    assert len({d.noise_seed for d in forward}) == 3
    for d in forward:
        p = d.perturbation
        assert 0.95 <= p.mass_scale <= 1.05
        assert len(set(p.inertia_scale)) == 1  # shared: one draw for the three axes
        assert len(p.motor_lag_scale) == 3 and all(0.5 <= v <= 2.0 for v in p.motor_lag_scale)
        assert all(abs(v) <= 0.0175 for v in p.servo_offset_rad) and len(p.servo_offset_rad) == 6
    # A key added to the spec does not change the others' draws (each key its own stream).
    more = _spec(tmp_path / "more", SPEC + "com_offset_m = { uniform = [-0.01, 0.01] }\n")
    assert draw(more, 1).perturbation.mass_scale == forward[1].perturbation.mass_scale
    assert draw(more, 1).noise_seed == forward[1].noise_seed
    other_seed = _spec(tmp_path / "seed", SPEC.replace("seed = 7", "seed = 8"))
    assert draw(other_seed, 1).perturbation.mass_scale != forward[1].perturbation.mass_scale


def test_the_table_without_pyarrow_is_csv(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rows: list[dict[str, Any]] = [
        {"index": 0, "scenario": "hover", "rms_position_error_m": 0.1 / 3.0, "lockstep": True,
         "recovery_time_s": None, "error": None},
        {"index": 1, "scenario": "gust", "rms_position_error_m": 0.25, "lockstep": True,
         "recovery_time_s": 0.7, "error": None},
    ]  # fmt: skip
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow -> ImportError
    path = write_table(rows, tmp_path)
    assert path.name == "flights.csv"
    assert read_table(tmp_path) == rows  # floats exact: written with repr
    monkeypatch.undo()
    pytest.importorskip("pyarrow", reason="the Parquet table needs pyarrow (campaign extra)")
    assert write_table(rows, tmp_path).name == "flights.parquet"
    assert read_table(tmp_path) == rows and not (tmp_path / "flights.csv").exists()


def test_the_summary_names_the_worst_flights() -> None:
    rows: list[dict[str, Any]] = [
        {"index": i, "scenario": "hover", "noise_seed": 10 + i, "rms_position_error_m": v,
         "certified_fraction": 1.0 - i / 100, "recovery_time_s": None, "error": None,
         "command": f"ihmpc fly {i}"}
        for i, v in enumerate([0.01, 0.5, 0.02, 0.03])
    ]  # fmt: skip
    rows.append({"index": 4, "scenario": "hover", "noise_seed": 1, "error": "timed out"})
    s = summarize(rows, spec_path="spec.toml")
    assert s["flights"] == 5 and s["flown"] == 4
    assert s["failed"] == [{"index": 4, "error": "timed out"}]
    rms = s["figures"]["rms_position_error_m"]
    assert rms["worst"] == 0.5 and rms["worst_index"] == 1 and rms["count"] == 4
    assert s["figures"]["certified_fraction"]["worst_index"] == 3  # smaller is worse
    assert s["figures"]["recovery_time_s"]["missing"] == 4
    assert s["worst_by_rms"][0]["reflight"] == "ihmpc campaign spec.toml --reflight 1"
    # With the campaign's folder: the command finds that folder's journal.
    s = summarize(rows, spec_path="my spec.toml", out=Path("runs/a b"))
    assert s["worst_by_rms"][0]["reflight"] == (
        "ihmpc campaign 'my spec.toml' --out 'runs/a b' --reflight 1"
    )


# ------------------------------------------------------------------------------ campaigns
def _rows(out: Path) -> list[dict[str, Any]]:
    return read_table(out)


def _campaign(spec: Path, out: Path, *flags: str) -> int:
    return main(["campaign", str(spec), "--out", str(out), *flags])


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The spec's three flights, one worker: (spec file, output folder)."""
    tmp = tmp_path_factory.mktemp("campaign")
    spec = _spec_file(tmp)
    out = tmp / "one_worker"
    assert _campaign(spec, out, "--workers", "1") == 0
    return spec, out


@pytest.mark.slow
def test_a_campaign_leaves_rows_logs_summary_and_plots(reference: tuple[Path, Path]) -> None:
    spec, out = reference
    rows = _rows(out)
    assert [r["index"] for r in rows] == [0, 1, 2]
    assert all(r["error"] is None for r in rows), [r["error"] for r in rows]
    for r in rows:
        d = draw(load_spec(str(spec)), r["index"])
        assert r["noise_seed"] == d.noise_seed and r["p_mass_scale"] == d.perturbation.mass_scale
        assert r["p_servo_offset_rad_5"] == d.perturbation.servo_offset_rad[5]
        assert r["certified_fraction"] == 1.0 and r["ticks"] > 150
        assert r["ticks_without_plan"] == 0 and r["supervisor_transitions"] == 0
        assert (Path(r["log_dir"]) / "truth.csv").exists()
        assert r["command"].startswith("ihmpc fly --scenario ")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["flown"] == 3 and summary["figures"]["final_position_error_m"]["count"] == 3
    # 2 s of setpoint_shift have no settled part (its shift is at 2 s): no RMS for it.
    assert summary["figures"]["rms_position_error_m"]["missing"] == 1
    assert (out / "summary.txt").exists() and (out / "distributions.png").stat().st_size > 0
    assert len((out / JOURNAL_FILE).read_text().splitlines()) == 3


@pytest.mark.slow
def test_two_workers_give_the_same_rows(reference: tuple[Path, Path], tmp_path: Path) -> None:
    spec, out = reference
    assert _campaign(spec, tmp_path / "two", "--workers", "2") == 0
    assert compare_rows(_rows(out), _rows(tmp_path / "two")) == []
    assert _campaign(spec, out, "--compare", str(tmp_path / "two")) == 0


def _flight_processes(out: Path) -> list[int]:
    """``ihmpc fly`` processes of this campaign still running."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            argv = cmdline.read_bytes().split(b"\0")
        except OSError:
            continue
        if b"ihmpc.cli" in argv and b"fly" in argv and any(str(out).encode() in a for a in argv):
            found.append(int(cmdline.parent.name))
    return found


@pytest.mark.slow
@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGKILL])
def test_an_interrupted_campaign_resumes_and_flies_each_flight_once(
    reference: tuple[Path, Path], tmp_path: Path, how: signal.Signals
) -> None:
    spec, ref = reference
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ihmpc.cli", "campaign", str(spec), "--out", str(out),
         "--workers", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    deadline = time.monotonic() + 120.0
    while not (out / JOURNAL_FILE).exists() or not (out / JOURNAL_FILE).read_text():
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(how)
    _, err = proc.communicate(timeout=60)
    finished = read_journal(out)
    assert 1 <= len(finished) < 3, "interrupted after the last flight: nothing to resume"
    if how == signal.SIGINT:
        assert proc.returncode == 130 and b"the same command resumes it" in err
        assert _flight_processes(out) == []  # the running flight was stopped
    else:
        assert proc.returncode == -signal.SIGKILL
    # Resumed: waits (SIGKILL) for the orphaned flight, flies only what is not finished.
    assert _campaign(spec, out, "--workers", "2") == 0
    lines = [json.loads(line) for line in (out / JOURNAL_FILE).read_text().splitlines()]
    assert sorted(r["index"] for r in lines) == [0, 1, 2]  # every flight once
    assert compare_rows(_rows(ref), _rows(out)) == []
    assert _flight_processes(out) == []


# A LocalCluster in its own process: started in the test's, its processes (and multiprocessing's
# resource tracker) would outlive the test as children of pytest.
CLUSTER = """
import sys
from distributed import LocalCluster
cluster = LocalCluster(
    n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
)
print(cluster.scheduler_address, flush=True)
sys.stdin.read()
cluster.close()
"""


@pytest.mark.slow
def test_a_local_dask_cluster_gives_the_same_rows(
    reference: tuple[Path, Path], tmp_path: Path
) -> None:
    pytest.importorskip(
        "distributed", reason="the cluster engine needs dask[distributed] (campaign extra)"
    )
    spec, ref = reference
    cluster = subprocess.Popen(
        [sys.executable, "-c", CLUSTER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    assert cluster.stdin is not None and cluster.stdout is not None
    try:
        address = cluster.stdout.readline().strip()
        assert address.startswith("tcp://127.0.0.1:"), address
        assert _campaign(spec, tmp_path / "dask", "--cluster", address) == 0
    finally:
        cluster.stdin.close()
        cluster.wait(timeout=60)
    assert compare_rows(_rows(ref), _rows(tmp_path / "dask")) == []


@pytest.mark.slow
def test_a_flight_re_flown_alone_has_the_same_figures(
    reference: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    spec, out = reference
    capsys.readouterr()
    assert _campaign(spec, out, "--reflight", "2") == 0
    captured = capsys.readouterr()
    assert "the same figures as the campaign's flight 2" in captured.out
    assert "ihmpc fly --scenario setpoint_shift --lockstep --seed" in captured.err


@pytest.mark.slow
def test_a_failed_flight_is_a_row_with_its_error(tmp_path: Path) -> None:
    spec = _spec_file(tmp_path, SPEC.replace("flights = 3", "flights = 1"))
    assert _campaign(spec, tmp_path / "out", "--timeout", "0.5") == 1
    (row,) = _rows(tmp_path / "out")
    assert row["error"].startswith("timed out after 0.5 s of wall time")
    assert row["rms_position_error_m"] is None and row["p_mass_scale"] is not None
    assert "failed: #0: timed out" in (tmp_path / "out" / "summary.txt").read_text()
    assert _flight_processes(tmp_path / "out") == []


def test_another_spec_is_not_resumed_into_the_same_folder(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "campaign.json").write_text(json.dumps({"digest": "0" * 64, "spec": "other.toml"}))
    from ihmpc.campaign import run_campaign
    from ihmpc.campaign_spec import SpecError

    with pytest.raises(SpecError, match="holds the flights of another campaign"):
        run_campaign(dataclasses.replace(spec, flights=1), out)
    assert not (out / JOURNAL_FILE).exists()
    assert set(os.listdir(out)) == {"campaign.json", "campaign.lock"}
