"""The gateway with emulated modules over a virtual bus: HIL equals simulation, faults,
supervisor input checks."""

import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np
import pytest
import yaml

from thmas_hil import config
from thmas_hil.algorithm.topology import topology
from thmas_hil.apps.clock import RealTime
from thmas_hil.apps.commands import HORIZON, MAX_PENDING, CommandDesk, Limits
from thmas_hil.apps.pacing import PHASES
from thmas_hil.assembly import hil_rig
from thmas_hil.cli.main import main
from thmas_hil.config import BusSpec
from thmas_hil.link.messages import Command, Level
from thmas_hil.protocol.frames import NmtState, State
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import resolve
from thmas_hil.testing.campaign import FlakyBus, emulated_rig


class ListSource:
    """Commands by period m, as a supervisor would send them."""

    def __init__(self, by_m: dict[int, list[Command]]) -> None:
        self.by_m = by_m

    def take(self, m: int) -> list[Command]:
        return self.by_m.pop(m, [])

    def silent_for(self) -> float | None:
        return None


@pytest.mark.parametrize(
    ("example", "steps", "fd"),
    [("mmc", 3200, False), ("pumps", 1500, False), ("mmc", 800, True), ("pumps", 800, True)],
)
def test_hil_equals_simulation_in_lockstep(
    example: str, steps: int, fd: bool, request: pytest.FixtureRequest
) -> None:
    """Both configs include a sigma change and a reference change at m boundaries; on classic
    CAN and on CAN FD (``can.fd``: a frame of the other format would be dropped, none is)."""
    data = request.getfixturevalue(f"{example}_data")
    data["gateway"] = {"step_timeout": 5.0}  # lockstep never waits this long unless stalled
    data["can"] = {"fd": fd}
    cfg = config.parse(data)
    system = resolve(cfg, steps)
    sim = simulate(system, heard="float32")
    with emulated_rig(cfg, system.steps) as r:
        got = r.gateway.run(steps)
    np.testing.assert_array_equal(got.x.astype(np.float32), sim.x.astype(np.float32))
    np.testing.assert_array_equal(got.active, sim.active)
    np.testing.assert_array_equal(got.sigma, sim.sigma)
    if cfg.control.quantised:
        np.testing.assert_array_equal(got.u, sim.u)
    else:  # the same quantity, derived from the float32 states the frames carry
        np.testing.assert_allclose(got.u, sim.u, rtol=0, atol=1e-5 * np.abs(sim.u).max())
    np.testing.assert_array_equal(got.switches(), sim.switches())
    kinds = [e.kind for e in r.gateway.events]
    assert r.codec.is_fd(State) is fd
    assert "module_lost" not in kinds and r.gateway.guard.rejected == 0
    assert r.gateway.counters.late_steps == 0 and r.gateway.counters.tx_failed == 0


def test_allow_unstable_gain_holds_for_the_gateway_as_for_the_simulator(
    pumps_data: dict[str, Any], capsys: pytest.CaptureFixture[str], tmp_path: Any
) -> None:
    """k_fb past Theorem 1 with allow_unstable_gain: the gateway applies the profile's later
    decisions as the simulator does (it used to refuse them), with the warning, and ``run``
    prints the warning as ``simulate`` does."""
    pumps_data["control"] |= {"k_fb": 0.00255, "allow_unstable_gain": True}
    pumps_data["gateway"] = {"step_timeout": 5.0}
    cfg = config.parse(pumps_data)
    system = resolve(cfg, 1200)
    assert system.warnings and "Theorem 1" in system.warnings[0]
    sim = simulate(system, heard="float32")
    with emulated_rig(cfg, system.steps) as r:
        got = r.gateway.run(system.steps)
    np.testing.assert_array_equal(got.x.astype(np.float32), sim.x.astype(np.float32))
    kinds = [e.kind for e in r.gateway.events]
    assert "command_refused" not in kinds and kinds.count("command_applied") == 2
    path = tmp_path / "unstable.yaml"
    path.write_text(yaml.safe_dump(pumps_data))
    assert main(["run", str(path), "--steps", "20", "--out", str(tmp_path / "run")]) == 0
    assert "WARNING: k_fb = 0.00255 is outside Theorem 1" in capsys.readouterr().err


def test_switches_mean_something_physical(pumps_data: dict[str, Any]) -> None:
    """Continuous runs: a switching event is a reversal of the input beyond the band, so the
    float64 and the float32 (bus) runs of one config count the same; quantised runs count
    changes of the insertion state."""
    cfg = config.parse(pumps_data)
    system = resolve(cfg)
    f64, f32 = simulate(system), simulate(system, heard="float32")
    assert f64.switches().tolist() == f32.switches().tolist()
    raw = np.sign(f64.u)  # counting every sign flip of rounding noise gives far more
    assert int((np.diff(raw, axis=0) != 0).sum()) > 2 * int(f64.switches().sum())
    t = f64
    t.quantised = True
    t.u = np.array([[1.0, 0.0], [-1.0, 0.0], [-1.0, 1.0], [0.0, 1.0]])
    assert t.switches().tolist() == [2, 1]


def test_killed_module_is_lost_the_rest_converge_and_it_rejoins(pumps_data: dict[str, Any]) -> None:
    pumps_data["modules"] = {
        "faults": [{"module": 2, "kind": "dropout", "from_step": 200, "to_step": 700}]
    }
    pumps_data["gateway"] = {"lost_after": 3, "rejoin_after": 5, "step_timeout": 0.5}
    cfg = config.parse(pumps_data)
    system = resolve(cfg)
    with emulated_rig(cfg, system.steps) as r:
        traj = r.gateway.run(1500)
    events = list(r.gateway.events)
    lost = [e for e in events if e.kind == "module_lost"]
    back = [e for e in events if e.kind == "module_rejoined"]
    assert [(e.data["module"], e.k) for e in lost] == [(2, 202)]
    # the gateway does not wait for a lost module, so its first answers may come a step late
    assert [e.data["module"] for e in back] == [2] and 704 <= back[0].k <= 708
    # while it is lost, the schedule runs over modules 1, 3, 4 only
    assert not traj.active[203 : back[0].k + 1, 1].any()
    assert traj.active[203 : back[0].k + 1].sum(axis=1).max() <= 3
    # the rest reach the reference of that phase (x_L = 14 from k = 501)
    rest = traj.x[690, [0, 2, 3]]
    np.testing.assert_allclose(rest, 14.0, atol=1e-3)
    # after rejoining, everyone converges to x_L = 12 by the end
    assert traj.consensus_error()[-1] < 1e-3
    assert 2 in traj.active[back[0].k :].nonzero()[1] + 1


def test_sigma_is_clipped_to_the_live_modules(pumps_data: dict[str, Any]) -> None:
    pumps_data["modules"] = {"faults": [{"module": 4, "kind": "dropout", "from_step": 10}]}
    pumps_data["gateway"] = {"step_timeout": 0.5}
    cfg = config.parse(pumps_data)
    with emulated_rig(cfg, 60) as r:
        traj = r.gateway.run(60)
    assert traj.sigma[5] == 4 and traj.sigma[20] == 3
    assert any(e.kind == "sigma_clipped" for e in r.gateway.events)


@pytest.mark.parametrize(
    ("command", "reason"),
    [
        (Command(sigma=0, id=1), "sigma = 0 outside 1..N_alive = 4"),
        (Command(sigma=5, id=1), "sigma = 5 outside 1..N_alive = 4"),
        (Command(x_leader=float("nan"), id=1), "reference x_L = nan is not a finite number"),
        (Command(x_leader=float("inf"), id=1), "reference x_L = inf is not a finite number"),
        (Command(k_fb=0.003, id=1), "k_fb = 0.003 is outside Theorem 1's bound"),
        (Command(v_c_sum_ref=400.0, id=1), "v_C_sum_ref is for an MMC system"),
    ],
)
def test_bad_supervisor_input_is_refused_and_changes_nothing(
    pumps_data: dict[str, Any], command: Command, reason: str
) -> None:
    pumps_data["gateway"] = {"step_timeout": 5.0}
    cfg = config.parse(pumps_data)
    system = resolve(cfg, 300)
    source = ListSource({1: [command]})
    with emulated_rig(cfg, system.steps, source=source) as r:
        traj = r.gateway.run(300)
    refused = [e for e in r.gateway.events if e.kind == "command_refused"]
    assert len(refused) == 1 and reason in refused[0].text and refused[0].k == 100
    sim = simulate(resolve(cfg, 300), heard="float32")
    np.testing.assert_array_equal(traj.x.astype(np.float32), sim.x.astype(np.float32))


def test_good_supervisor_input_applies_at_the_boundary(pumps_data: dict[str, Any]) -> None:
    pumps_data["gateway"] = {"step_timeout": 5.0}
    cfg = config.parse(pumps_data)
    system = resolve(cfg, 300)
    source = ListSource({1: [Command(sigma=2, x_leader=11.0, id=7, source="test")]})
    with emulated_rig(cfg, system.steps, source=source) as r:
        traj = r.gateway.run(300)
    assert traj.sigma[99] == 4 and traj.sigma[100] == 2
    assert traj.x_leader[100] == 10.0 and traj.x_leader[101] == 11.0
    applied = [e for e in r.gateway.events if e.kind == "command_applied"]
    assert applied[0].data == {"id": 7, "k": 100, "source": "test"}


@pytest.mark.parametrize(
    ("fail", "retries", "failed"),
    [
        (lambda n: n % 7 == 0, True, False),  # now and then: retried, nothing lost
        (lambda n: 100 <= n < 120, True, True),  # a burst (bus-off): some frames given up
    ],
)
def test_send_failures_are_retried_counted_and_survived(
    pumps_data: dict[str, Any], fail: Callable[[int], bool], retries: bool, failed: bool
) -> None:
    # a given-up SYNC costs one step timeout; without failures nothing waits that long
    pumps_data["gateway"] = {"step_timeout": 0.5 if failed else 5.0, "send_attempts": 4}
    cfg = config.parse(pumps_data)
    system = resolve(cfg, 300)
    with emulated_rig(cfg, system.steps, wrap=lambda bus: FlakyBus(bus, fail)) as r:
        traj = r.gateway.run(300)
    c = r.gateway.counters
    assert (c.tx_retries > 0) == retries and (c.tx_failed > 0) == failed
    assert traj.steps == 300
    if failed:
        assert any(e.kind == "bus_error" and "ENOBUFS" in e.text for e in r.gateway.events)
    else:
        sim = simulate(system, heard="float32")
        np.testing.assert_array_equal(traj.x.astype(np.float32), sim.x.astype(np.float32))


def test_stop_commands_every_module_into_safe_state(pumps_data: dict[str, Any]) -> None:
    cfg = config.parse(pumps_data)
    with emulated_rig(cfg, cfg.system.steps) as r:
        traj = r.gateway.run(10**6, stop=lambda: r.gateway.k >= 50)
        deadline = time.monotonic() + 60  # (returns as soon as they are)
        while time.monotonic() < deadline and any(b.nmt != NmtState.SAFE for b in r.rack.boards):
            time.sleep(0.01)
        assert traj.steps == 50
        assert all(b.nmt == NmtState.SAFE for b in r.rack.boards)
    assert any(e.kind == "safe_state" for e in r.gateway.events)


def test_realtime_mode_keeps_the_period(pumps_data: dict[str, Any]) -> None:
    """The loop keeps its period with the boards in a process of their own, and they answer.
    (In real time a module that misses ``lost_after`` periods is lost, by the wall clock, as
    it must be on a real bus; beside a busy host's load the boards' process stalls for some
    periods now and then, which this test is not about: here a module is lost only if it
    misses all of the run's 100 steps.)"""
    pumps_data["gateway"] = {"mode": "realtime", "period": 0.002, "lost_after": 100}
    cfg = config.parse(pumps_data)
    with hil_rig(resolve(cfg, 100), BusSpec("virtual", "realtime-period")) as r:
        t0 = time.perf_counter()
        r.gateway.run(100)
        elapsed = time.perf_counter() - t0
    assert isinstance(r.gateway.clock, RealTime)
    assert elapsed >= 99 * 0.002
    timing = r.gateway.timing()
    assert timing.steps == 100 and timing.period == 0.002
    assert timing.start_error is not None and timing.loop.max > 0
    # where the loop time went: the longest step's send, collect and hand-off make it up
    assert list(timing.phases) == list(timing.worst) == list(PHASES)
    worst = timing.worst
    assert worst["send"] + worst["collect"] + worst["hand-off"] == pytest.approx(
        timing.loop.max, rel=1e-5
    )
    assert "the longest step: leader" in str(timing) and "% of the steps did not fit" in str(timing)
    assert r.rack is None and r.boards_pid is not None  # real time: boards in their own process
    assert r.gateway.answers > 0 and r.gateway.liveness.alive == [1, 2, 3, 4]


def test_gateway_cli_runs_and_reports(capsys: pytest.CaptureFixture[str]) -> None:
    """With no board on the bus the run is a failure, said in one line; with them, a success."""
    args = ["gateway", "--config", "config/pumps.yaml", "--bus", "virtual:gw-cli", "--steps", "12"]
    assert main(args) == 1
    out = capsys.readouterr()
    assert "pumps: 12 steps on virtual:gw-cli (lockstep); alive 0/4" in out.out
    assert "module_lost" in out.err and "no_module_alive" in out.err
    assert out.err.rstrip().splitlines()[-1] == (
        "thmas-hil gateway: error: no module answered in 12 steps "
        "(are the boards on the bus and running?)"
    )
    assert main([*args, "--with-modules"]) == 0
    assert "alive 4/4" in capsys.readouterr().out


def test_commands_for_the_past_beyond_the_horizon_or_too_many_are_refused() -> None:
    """Each command gets exactly one answer: applied at its boundary, or refused there."""
    events: list[tuple[str, Any]] = []
    incoming = [
        Command(sigma=2, m=3, id=1),
        Command(sigma=2, m=1, id=2),
        Command(sigma=2, m=2 + HORIZON + 1, id=3),
        *[Command(sigma=3, m=5, id=10 + i) for i in range(MAX_PENDING + 1)],
    ]
    source = ListSource({2: incoming})
    desk = CommandDesk(source)

    def emit(level: Level, kind: str, text: str, **d: Any) -> None:
        events.append((kind, d["id"]))

    lim = Limits(4, 4, 4, 0.001, 1.0, topology("ring"), False)
    assert desk.boundary(200, 2, lim, emit) == (None, [])
    refused = [i for kind, i in events if kind == "command_refused"]
    assert refused == [2, 3, 10 + MAX_PENDING - 1, 10 + MAX_PENDING]  # id 1 waits too
    decision, _ = desk.boundary(300, 3, lim, emit)
    assert decision is not None and decision.sigma == 2
    assert events[-1] == ("command_applied", 1)
    desk.boundary(500, 5, lim, emit)
    answered = [i for _, i in events]
    assert sorted(answered) == sorted(c.id for c in incoming)


def test_the_boards_retry_a_refused_send_as_the_gateway_does(pumps_data: dict[str, Any]) -> None:
    """Every second send of the rack refused once (ENOBUFS): each is sent on the next try
    (:func:`thmas_hil.transport.canbus.send`), none lost, and the run is the simulation's."""
    cfg = config.parse(pumps_data)
    system = resolve(cfg, 200)
    with emulated_rig(cfg, system.steps) as r:
        before, inner = r.rack.sent, r.rack.bus
        flaky = FlakyBus(inner, lambda call: call % 2 == 0)
        r.rack.bus = flaky
        traj = r.gateway.run(200)
        r.rack.bus = inner  # (the rig shuts its own handle down)
        can.BusABC.shutdown(flaky)
    assert flaky.calls > 400 and r.rack.tx_errors == 0
    # every refused try (the even calls) sent on the next: as many frames went out as tries
    # were taken (a few more through the handle itself, before it was swapped)
    assert r.rack.sent - before >= flaky.calls - flaky.calls // 2
    sim = simulate(system, heard="float32")
    np.testing.assert_array_equal(traj.x.astype(np.float32), sim.x.astype(np.float32))
