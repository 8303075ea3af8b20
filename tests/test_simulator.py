"""The vectorised simulator: equal to the dense reference (eqs. 24-25), the leader's timing
(eqs. 3-6), the two example configs, and the CLI."""

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import small_system
from thmas_hil import config
from thmas_hil.cli.main import main
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.simulation.reference import simulate_dense
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import resolve


@pytest.mark.parametrize("topology", ["ring", "bidirectional-ring", "star"])
@pytest.mark.parametrize("scheduler", ["paper", "rotating", "sorted"])
def test_vectorised_equals_dense_continuous(topology: str, scheduler: str) -> None:
    rng = np.random.default_rng(1)
    cfg = small_system(
        7,
        3,
        list(rng.normal(size=7) * 10),
        2.0,
        0.1,
        w=1.0,
        M=50,
        steps=400,
        topology=topology,
        scheduler=scheduler,
    )
    system = resolve(cfg)
    np.testing.assert_allclose(simulate(system).x, simulate_dense(system), atol=1e-9)


def test_vectorised_equals_dense_quantised_exactly_on_an_integer_lattice() -> None:
    cfg = small_system(
        6, 2, [3.0, -7.0, 12.0, 0.0, 5.0, 9.0], 4.0, 0.2, w=1.0, M=30, steps=300, quantised=True
    )
    system = resolve(cfg)
    traj = simulate(system)
    np.testing.assert_array_equal(traj.x, simulate_dense(system))
    assert set(np.unique(traj.u)) <= {-1.0, 0.0, 1.0}


def test_sigma_holds_from_mM_and_reference_from_mM_plus_1(mmc_data: dict[str, Any]) -> None:
    cfg = config.parse(mmc_data)
    system = resolve(cfg)
    traj = simulate(system)
    M = cfg.system.M
    m_ref = cfg.period_of(cfg.supervisor.profile[1])
    m_sig = cfg.period_of(cfg.supervisor.profile[2])
    assert (m_ref, m_sig) == (37, 74)
    xl = traj.x_leader
    assert xl[m_ref * M] == 100.0 and xl[m_ref * M + 1] == 104.0
    assert traj.sigma[m_sig * M - 1] == 2 and traj.sigma[m_sig * M] == 1
    assert traj.active[m_sig * M].sum() == 1
    # the cycle restarts at the first set of Phi(m) when sigma changes
    assert list(np.nonzero(traj.active[m_sig * M])[0]) == [0]
    assert list(np.nonzero(traj.active[0])[0]) == [0, 1]


def test_mmc_example_holds_a_limit_cycle_of_about_w(mmc_data: dict[str, Any]) -> None:
    """Checked: w = i N Ts / C = 2 V; the last window's max |x_i - x_L| is within
    (0.5 w, 1.5 w]; the inputs are in {-1, 0, 1}; the duty follows sigma/N."""
    traj = simulate(resolve(config.parse(mmc_data)))
    assert traj.w == pytest.approx(2.0)
    amplitude = traj.limit_cycle_amplitude()
    assert 0.5 * traj.w < amplitude <= 1.5 * traj.w
    assert traj.settling_step() is not None
    assert set(np.unique(traj.u)) <= {-1.0, 0.0, 1.0}
    expected_duty = (0.5 * 2960 + 0.25 * 1840) / 4800
    np.testing.assert_allclose(traj.duty(), expected_duty, atol=2e-3)


def test_pumps_example_converges_in_every_phase(pumps_data: dict[str, Any]) -> None:
    """Checked: at the end of each of the three 5 s phases (sigma 4, 3, 2) every pump's flow is
    within 1e-6 L/s of that phase's reference."""
    traj = simulate(resolve(config.parse(pumps_data)))
    for k_end, ref in [(500, 10.0), (1000, 14.0), (1500, 12.0)]:
        assert traj.x_leader[k_end] == ref
        assert traj.consensus_error()[k_end] < 1e-6
    assert list(traj.sigma[[0, 499, 500, 999, 1000, 1499]]) == [4, 4, 3, 3, 2, 2]


def test_warns_when_phi_is_not_traversed_once_per_period() -> None:
    cfg = small_system(10, 5, [0.0] * 10, 1.0, 0.1, M=100, steps=200)
    warnings = resolve(cfg).warnings
    assert any("p(m) = C(10, 5) = 252 > M = 100" in w for w in warnings)


def test_metrics_on_a_known_trajectory() -> None:
    x = np.array([[0.0, 1.0], [0.5, 1.0], [1.0, 1.0], [1.0, 1.0]])
    active = np.array([[True], [True], [False]])
    u = np.array([[1.0], [1.0], [0.0]])
    t = Trajectory(x=x, active=active, u=u, sigma=np.array([1, 1, 1]), w=0.5, quantised=True, M=1)
    np.testing.assert_allclose(t.consensus_error(), [1.0, 0.5, 0.0, 0.0])
    assert t.settling_step(0.1) == 2
    assert t.settling_step(0.6) == 1
    assert list(t.duty()) == [pytest.approx(2 / 3)]
    assert list(t.activations()) == [1]
    assert list(t.switches()) == [1]


def test_cli_simulate_writes_the_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.npz"
    assert (
        main(
            [
                "simulate",
                "config/mmc.yaml",
                "--out",
                str(out),
                "--steps",
                "800",
                "--scheduler",
                "rotating",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "scheduler rotating" in text and "settling step" in text
    with np.load(out) as z:
        assert z["x"].shape == (801, 5)
        assert z["active"].shape == (800, 4) and z["active"].dtype == bool
        assert z["u"].shape == (800, 4) and z["sigma"].shape == (800,)
    back = Trajectory.load(out)
    assert back.config["system"]["name"] == "mmc" and back.steps == 800


def test_cli_reports_a_bad_config_and_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("system: [1, 2]\n")
    assert main(["simulate", str(bad)]) == 2
    assert f"{bad}: system" in capsys.readouterr().err
