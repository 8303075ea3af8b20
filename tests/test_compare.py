"""``thmas-hil compare``: the sweep's metrics are the single-run Trajectory's on the same scenario,
and the command writes its table, CSV and PNG."""

import csv
import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import yaml

from thmas_hil import config
from thmas_hil.cli.main import main
from thmas_hil.results.rerun_recorder import read_recording
from thmas_hil.simulation.simulator import measure, simulate
from thmas_hil.simulation.sweep import Case, grid, sweep, with_case
from thmas_hil.system import resolve


def test_metrics_are_the_single_runs() -> None:
    cfg = config.load("config/mmc.yaml")
    cases = grid(["paper", "sorted"], ["ring"], [None], [None])
    result = sweep(cfg, cases, 3)
    assert len(result.rows) == 6
    for row in result.rows:
        case = next(c for c in cases if c.label() == row["case"])
        traj = simulate(resolve(with_case(cfg, case, row["seed"])), kernel="numpy")
        ts = cfg.system.Ts
        settle = traj.settling_step(cfg.metrics.tolerance)
        if settle is None:
            assert math.isnan(row["settling_s"])
        else:
            assert row["settling_s"] == settle * ts
        assert row["limit_cycle"] == traj.limit_cycle_amplitude()
        tail = traj.deviation()[traj.tail()]
        assert row["rms_error"] == pytest.approx(float(np.sqrt(np.mean(tail**2))), rel=1e-12)
        sw = traj.switches()
        assert row["switch_rate"] == pytest.approx(sw.sum() / cfg.system.N / (traj.steps * ts))
        assert row["worst_module"] == int(np.argmax(sw)) + 1
        duty = traj.duty()
        assert row["duty_spread"] == pytest.approx(duty.max() - duty.min())
    # seed 0 is the config itself; the others differ
    assert with_case(cfg, cases[0], 0).initial.x == cfg.initial.x
    assert with_case(cfg, cases[0], 1).initial.x != cfg.initial.x


def test_overrides_reach_the_run() -> None:
    cfg = config.load("config/pumps.yaml")
    run = with_case(cfg, Case("rotating", "star", 2, 0.001), 0)
    assert (run.control.scheduler, run.control.topology, run.control.k_fb) == (
        "rotating",
        "star",
        0.001,
    )
    assert all(e.sigma in (None, 2) for e in run.supervisor.profile)
    assert all(e.k_fb is None for e in run.supervisor.profile)


def test_compare_cli_writes_table_csv_and_png(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    stem = tmp_path / "cmp"
    args = ["compare", "config/pumps.yaml", "--scheduler", "paper,rotating", "--seeds", "4"]
    assert main([*args, "--out", str(stem)]) == 0
    out = capsys.readouterr().out
    assert "paper ring" in out and "rotating ring" in out and "over 4 seeds" in out
    rows = list(csv.DictReader((tmp_path / "cmp.csv").open()))
    assert len(rows) == 8 and {r["seed"] for r in rows} == {"0", "1", "2", "3"}
    assert (tmp_path / "cmp.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main([*args, "--out", str(stem)]) == 2  # not overwritten without --force
    assert main([*args, "--scheduler", "nope", "--out", str(tmp_path / "x")]) == 2


def test_a_sweep_section_sets_the_grid_and_options_override_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = yaml.safe_load(Path("config/pumps.yaml").read_text())
    data["sweep"] = {"scheduler": ["paper", "sorted"], "sigma": [1, 3], "seeds": 2}
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["compare", str(path), "--out", str(tmp_path / "a")]) == 0
    rows = list(csv.DictReader((tmp_path / "a.csv").open()))
    assert sorted({r["case"] for r in rows}) == [
        "paper ring sigma=1", "paper ring sigma=3", "sorted ring sigma=1", "sorted ring sigma=3"
    ]  # fmt: skip
    assert len(rows) == 8
    assert main(["compare", str(path), "--scheduler", "rotating", "--seeds", "3",
                 "--out", str(tmp_path / "b")]) == 0  # fmt: skip
    rows = list(csv.DictReader((tmp_path / "b.csv").open()))
    assert {r["case"] for r in rows} == {"rotating ring sigma=1", "rotating ring sigma=3"}
    assert len(rows) == 6
    data["sweep"]["sigma"] = [1, 9]
    path.write_text(yaml.safe_dump(data))
    capsys.readouterr()
    assert main(["compare", str(path), "--out", str(tmp_path / "c")]) == 2
    assert "sweep.sigma[1] = 9 exceeds N = 4" in capsys.readouterr().err


def test_compare_rrd_holds_each_case_under_its_own_path(tmp_path: Path) -> None:
    rrd = tmp_path / "cases.rrd"
    args = ["compare", "config/mmc.yaml", "--scheduler", "paper,sorted", "--seeds", "2"]
    assert main([*args, "--out", str(tmp_path / "c"), "--rrd", str(rrd)]) == 0
    got = read_recording(rrd)
    cfg = config.load("config/mmc.yaml")
    for case in (Case("paper", "ring", None, None), Case("sorted", "ring", None, None)):
        traj = simulate(resolve(with_case(cfg, case, 0)))
        x = got[f"/{case.path()}/x"]
        for k in (0, 100, traj.steps):
            assert x[k] == [*traj.followers[k].tolist(), float(traj.x_leader[k])]


def test_metrics_without_the_trajectory_need_no_k_by_n_memory() -> None:
    """N = 400 over 100k steps: the kept trajectory would take 100k x 401 x 8 B twice (x and
    u, 640 MB); measured on the fly the run allocates its O(K) context arrays and O(N) state."""
    rng = np.random.default_rng(0)
    cfg = config.parse({
        "system": {"name": "long", "N": 400, "Ts": 1e-6, "M": 10**9, "steps": 100_000},
        "plant": {"kind": "integrator", "w": 0.01},
        "control": {"k_fb": 0.2, "quantised": True, "scheduler": "rotating"},
        "initial": {"x": list(rng.normal(100.0, 5.0, 400))},
        "supervisor": {"profile": [{"m": 0, "sigma": 200, "x_L": 100.0}]},
    })  # fmt: skip
    system = resolve(cfg)
    tracemalloc.start()
    try:
        traj, got = measure(system)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert traj is None and got.steps == 100_000 and got.switches.shape == (400,)
    assert peak < 20e6, peak  # the per-step context: sigma, x_L, k_fb, |w| (~3.6 MB)
