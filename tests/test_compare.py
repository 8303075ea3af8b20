"""``thmas-hil compare``: the sweep's metrics are the single-run Trajectory's on the same scenario,
and the command writes its table, CSV and PNG."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from thmas_hil import config
from thmas_hil.cli.main import main
from thmas_hil.simulation.simulator import simulate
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
