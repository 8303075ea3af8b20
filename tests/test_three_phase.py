"""A three-phase MMC: six arms, each its own bus and gateway, one supervisor doing nearest-level
modulation over a Zenoh router. In lockstep every arm's HIL trajectory equals a simulation of
that arm driven by the same decisions, bit for bit; sigma per arm follows the nearest-level
rule, recomputed here from the references."""

import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import example
from thmas_hil import config
from thmas_hil.apps.commands import ProfileSource
from thmas_hil.assembly import arm_buses
from thmas_hil.config import BusSpec, MmcPlant
from thmas_hil.errors import ConfigError
from thmas_hil.link.messages import Event
from thmas_hil.protocol.frames import Frame, Nmt, NmtCommand, Safe
from thmas_hil.results.rerun_recorder import blueprint, read_recording
from thmas_hil.runner import RunResult, run_system
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import arm_config, resolve, resolve_arms
from thmas_hil.testing.campaign import emulated_rig

STEPS = 600


@pytest.fixture(scope="module")
def three_phase(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunResult]:
    cfg = config.load("config/mmc-3phase.yaml")
    folder = tmp_path_factory.mktemp("mmc3")
    return run_system(cfg, folder, bus=BusSpec("virtual", "three-phase"), steps=STEPS)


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


def test_without_its_supervisor_an_arm_holds_in_safe_state_and_resumes(
    pumps_data: dict[str, Any],
) -> None:
    """gateway.supervisor_timeout: the supervisor gone past it before a step, every module to
    safe state and (lockstep) the step held until it is back; then START and on. The states do
    not move meanwhile, so the run is still the simulation's bit for bit."""
    pumps_data["gateway"] = {"supervisor_timeout": 0.2}
    cfg = config.parse(pumps_data)
    steps = 450
    gone: dict[str, float | None] = {"since": None}

    class Supervised(ProfileSource):
        """The config's decisions, from a supervisor that goes away and comes back."""

        def silent_for(self) -> float | None:
            since = gone["since"]
            return None if since is None else time.monotonic() - since

    def back_soon(e: Event) -> None:
        if e.kind == "supervisor_lost":  # back 0.3 s after the gateway said so
            threading.Timer(0.3, gone.__setitem__, ("since", None)).start()

    with emulated_rig(cfg, steps, source=Supervised(resolve(cfg, steps).decisions)) as r:
        gw = r.gateway
        gw.event_hooks.append(back_soon)
        gw.hooks.append(lambda t: gone.__setitem__("since", time.monotonic() - 1.0)
                        if t.k == 150 else None)  # fmt: skip
        nmt: list[tuple[int, NmtCommand | str]] = []
        sender = gw.out.sender
        sent = sender.send

        def spy(frame: Frame) -> bool:
            if isinstance(frame, Nmt):
                nmt.append((gw.k, frame.command))
            elif isinstance(frame, Safe):
                nmt.append((gw.k, "SAFE"))
            return sent(frame)

        sender.send = spy  # type: ignore[method-assign]
        traj = gw.run(steps)
    said = [(e.kind, e.k) for e in gw.events if e.kind.startswith("supervisor")]
    assert said == [("supervisor_lost", 151), ("supervisor_back", 151)]
    assert "step k = 151 held" in next(e.text for e in gw.events if e.kind == "supervisor_lost")
    assert (151, "SAFE") in nmt and (151, NmtCommand.START) in nmt
    assert nmt.index((151, "SAFE")) < nmt.index((151, NmtCommand.START))
    assert not [e for e in gw.events if e.kind == "module_lost"]
    sim = simulate(resolve(cfg, steps), heard="float32")
    np.testing.assert_array_equal(traj.x.astype(np.float32), sim.x.astype(np.float32))
    np.testing.assert_array_equal(traj.active, sim.active)


def test_the_recording_shows_the_arms_side_by_side_with_modulation_and_currents(
    three_phase: dict[str, RunResult],
) -> None:
    """Its blueprint: the six arms' states side by side, sigma of every arm in one plot, the
    currents; the currents are each arm's plant's, and a leg's phase current is upper minus
    lower (the AC current, twice the arms' AC amplitude)."""
    cfg = config.load("config/mmc-3phase.yaml")
    names = [a.name for a in cfg.arms]
    root = blueprint(cfg.system.N, names).root_container
    states, middle = list(root.contents)[:2]
    assert [v.origin for v in states.contents] == [f"/{n}" for n in names]  # type: ignore[union-attr]
    assert [v.name for v in middle.contents] == ["sigma", "currents"]  # type: ignore[union-attr]
    data = read_recording(next(iter(three_phase.values())).recording)
    k = np.arange(STEPS + 1)
    for arm in cfg.arms:
        want = resolve(arm_config(cfg, arm, STEPS), STEPS).plant.current(k)
        got = data[f"/currents/i_arm/{arm.name}"]
        assert [got[i] for i in (0, 300, STEPS)] == [want[i] for i in (0, 300, STEPS)]
    plant = cfg.plant
    assert isinstance(plant, MmcPlant)
    for leg in (-120, 0, 120):
        phase = data[f"/currents/phase/leg{leg}"]
        for i in (0, 77, STEPS):
            theta = 2 * math.pi * plant.f_ac * i * cfg.system.Ts + math.radians(leg)
            assert phase[i] == pytest.approx(2 * plant.i_ac * math.sin(theta), abs=1e-9)


def test_arms_sharing_a_bus_need_id_ranges_apart() -> None:
    """On the virtual default each arm has a channel of its own; on one real bus the arms
    share it and must keep their frame IDs apart (``arms[i].id_offset``), else refused
    before anything opens; ``arms[i].bus`` gives an arm a bus of its own."""
    data = example("mmc-3phase")
    cfg = config.parse(data)
    systems = resolve_arms(cfg, 40)
    virtual = arm_buses(BusSpec("virtual", "run-x"), systems)
    assert virtual == {a.name: BusSpec("virtual", f"run-x-{a.name}") for a in cfg.arms}
    with pytest.raises(ConfigError) as e:
        arm_buses(BusSpec("socketcan", "vcan0"), systems)
    assert e.value.key == "arms[1].id_offset"
    assert "arms a-upper and a-lower share bus socketcan:vcan0" in str(e.value)
    for i, arm in enumerate(data["arms"]):
        arm["id_offset"] = 16 * i
    data["arms"][5]["bus"] = "socketcan:vcan5"
    cfg = config.parse(data)
    systems = resolve_arms(cfg, 40)
    shared = arm_buses(BusSpec("socketcan", "vcan0"), systems)
    assert [str(b) for b in shared.values()] == ["socketcan:vcan0"] * 5 + ["socketcan:vcan5"]
    assert systems["b-upper"].config.can.id_offset == 32
    assert systems["c-lower"].config.can.interface == "socketcan"
