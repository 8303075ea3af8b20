"""A three-phase MMC: six arms, each its own bus and gateway, one supervisor doing nearest-level
modulation over a Zenoh router. In lockstep every arm's HIL trajectory equals a simulation of
that arm driven by the same decisions, bit for bit; sigma per arm follows the nearest-level
rule, recomputed here from the references."""

import math
from pathlib import Path

import numpy as np
import pytest

from thmas_hil import config
from thmas_hil.assembly import RunResult, run_arms
from thmas_hil.results.rerun_recorder import read_recording
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import arm_config, resolve

STEPS = 600


@pytest.fixture(scope="module")
def three_phase(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunResult]:
    cfg = config.load("config/mmc-3phase.yaml")
    folder = tmp_path_factory.mktemp("mmc3")
    return run_arms(cfg, folder, bus="virtual:three-phase", steps=STEPS)


def test_every_arm_equals_its_simulation(three_phase: dict[str, RunResult]) -> None:
    cfg = config.load("config/mmc-3phase.yaml")
    assert sorted(three_phase) == sorted(a.name for a in cfg.arms)
    for arm in cfg.arms:
        result = three_phase[arm.name]
        assert result.failure is None and result.lost_by_recorder == 0
        sim = simulate(resolve(arm_config(cfg, arm, STEPS), STEPS), heard="float32")
        got = result.trajectory
        np.testing.assert_array_equal(got.x.astype(np.float32), sim.x.astype(np.float32))
        np.testing.assert_array_equal(got.active, sim.active)
        assert result.recorded_steps == STEPS + 1


def test_sigma_follows_nearest_level_modulation(three_phase: dict[str, RunResult]) -> None:
    """sigma_arm(m) = round((V_dc / 2 -+ V_ac sin(2 pi f t_m + leg)) / (V_dc / N)) in 1..N,
    applied from k = mM on."""
    cfg = config.load("config/mmc-3phase.yaml")
    nlm = cfg.supervisor.nlm
    assert nlm is not None and isinstance(cfg.plant, config.MmcPlant)
    n, m_steps, ts, f = cfg.system.N, cfg.system.M, cfg.system.Ts, cfg.plant.f_ac
    for arm in cfg.arms:
        sigma = three_phase[arm.name].trajectory.sigma
        sign = -1.0 if arm.side == "upper" else 1.0
        for k in range(0, STEPS, m_steps):
            t = k * ts
            v = nlm.V_dc / 2 + sign * nlm.V_ac * math.sin(
                2 * math.pi * f * t + math.radians(arm.leg)
            )
            want = min(max(round(v / (nlm.V_dc / n)), 1), n)
            assert sigma[k] == want, (arm.name, k)


def test_upper_and_lower_arms_share_the_dc_link(three_phase: dict[str, RunResult]) -> None:
    """v_upper + v_lower = V_dc: the two arms of a leg insert N modules together (+-1 where
    rounding or the clip at 1 splits a level)."""
    cfg = config.load("config/mmc-3phase.yaml")
    for leg in ("a", "b", "c"):
        up = three_phase[f"{leg}-upper"].trajectory.sigma
        low = three_phase[f"{leg}-lower"].trajectory.sigma
        assert np.all(np.abs(up + low - cfg.system.N) <= 1)


def test_each_arm_has_its_own_summary_and_entity_path(three_phase: dict[str, RunResult]) -> None:
    first = next(iter(three_phase.values()))
    data = read_recording(first.recording)
    for name in three_phase:
        assert (first.folder / f"summary-{name}.json").is_file()
        assert sorted(data[f"/{name}/x"]) == list(range(STEPS + 1))
    assert Path(first.folder / "config.json").is_file()
