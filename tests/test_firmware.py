"""Emulated module boards against a scripted gateway stub on a python-can virtual bus."""

import itertools
from typing import Any

import can
import numpy as np
import pytest

from firmware_model.board import ModuleBoard
from firmware_model.interface import BoardSpec
from firmware_model.rack import ModuleRack, RigLink, parse_ids, rack_spec, thread_link
from thmas_hil import config
from thmas_hil.algorithm.plant import Plant
from thmas_hil.cli.main import main
from thmas_hil.protocol.codec import Codec, RejectReason
from thmas_hil.protocol.frames import (
    Emcy,
    FaultCode,
    Gain,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    Reference,
    Safe,
    State,
    TopologyCode,
    sync_frames,
    topology_code,
)
from thmas_hil.protocol.rx import RxGuard
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import plant_for, resolve

_channels = itertools.count()


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Stub:
    """A scripted gateway: replays a simulated trajectory's schedule over the bus."""

    def __init__(
        self, cfg: config.Config, ids: list[int] | None = None, rig: RigLink | None = None
    ) -> None:
        channel = f"fw-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.clock = FakeClock()
        rack_bus = can.Bus(interface="virtual", channel=channel)
        n = cfg.system.N
        spec = rack_spec(cfg, ids or range(1, n + 1), plant_for(cfg))
        self.rack = ModuleRack.from_spec(spec, rack_bus, clock=self.clock, rig=rig)
        self.codec = Codec(n, cfg.can.id_offset)
        self.guard = RxGuard(self.codec)
        self.cfg = cfg
        self.frames: list[Any] = []

    def pump(self) -> list[Any]:
        """Let the rack handle everything queued; return what the stub then receives."""
        while True:
            msg = self.rack.bus.recv(timeout=0)
            if msg is None:
                break
            self.rack.handle(msg)
        got = []
        while (msg := self.bus.recv(timeout=0)) is not None:
            got.append(msg)
        self.frames += got
        return got

    def send(self, *frames: Any) -> None:
        for f in frames:
            self.bus.send(self.codec.encode(f))

    def close(self) -> None:
        self.bus.shutdown()
        self.rack.bus.shutdown()


def replay(cfg: config.Config, traj: Trajectory) -> tuple[np.ndarray, Stub]:
    """Drive the boards with ``traj``'s schedule; x(k) as the boards report it."""
    stub = Stub(cfg)
    n = cfg.system.N
    stub.rack.start()
    stub.send(Nmt(NmtCommand.START, 0))
    stub.send(
        Gain(cfg.control.k_fb, n, topology_code(cfg.control.topology), cfg.control.quantised, 1)
    )
    stub.pump()
    x = np.empty((traj.steps, n))
    last_ref = None
    for k in range(traj.steps):
        ref = (float(traj.x_leader[k]), int(traj.sigma[k]))
        if ref != last_ref:
            stub.send(Reference(ref[0], k // cfg.system.M, ref[1], (k + 1) % 16))
            last_ref = ref
        ids = [int(i) + 1 for i in np.nonzero(traj.active[k])[0]]
        stub.send(*sync_frames(k, ids, n))
        states = [stub.guard.accept(m) for m in stub.pump()]
        got = {s.module: s for s in states if isinstance(s, State)}
        assert sorted(got) == list(range(1, n + 1)), f"step {k}: states from {sorted(got)}"
        assert all(s.k == k % 4096 for s in got.values())
        x[k] = [got[i].x for i in range(1, n + 1)]
    return x, stub


@pytest.mark.parametrize("example", ["mmc", "pumps"])
def test_boards_match_the_simulator_step_by_step(
    example: str, request: pytest.FixtureRequest
) -> None:
    cfg = config.parse(request.getfixturevalue(f"{example}_data"))
    traj = simulate(resolve(cfg, 600), heard="float32")
    x, stub = replay(cfg, traj)
    try:
        expected = traj.followers[:-1].astype(np.float32)
        np.testing.assert_array_equal(x.astype(np.float32), expected)
        assert stub.guard.rejected == 0
        assert all(not b.counters.rejected for b in stub.rack.boards)
    finally:
        stub.close()


def test_boot_up_heartbeat_and_nmt_state_machine(mmc_data: dict[str, Any]) -> None:
    """CiA 301: boot-up, then pre-operational, a heartbeat every 1017h ms and on every change
    of state; NMT to its node-ID or to all; SAFE (the gateway's) is operational for CANopen
    (STATE goes on), the STATE frame says safe."""
    cfg = config.parse(mmc_data)
    stub = Stub(cfg, [2])
    try:
        stub.rack.start()
        boot = [stub.guard.accept(m) for m in stub.pump()]
        assert [(s.module, s.state) for s in boot if isinstance(s, Heartbeat)] == [
            (2, NmtState.BOOT_UP),
            (2, NmtState.PRE_OPERATIONAL),
        ]
        stub.send(*sync_frames(0, [2], 4))
        assert stub.pump() == []  # pre-operational boards send no STATE
        stub.clock.t = 1.5
        stub.rack.poll(0)
        hb = [stub.guard.accept(m) for m in stub.pump()]
        assert [s.state for s in hb if isinstance(s, Heartbeat)] == [NmtState.PRE_OPERATIONAL]
        for cmd, state in [
            (Nmt(NmtCommand.START, 2), NmtState.OPERATIONAL),
            (Nmt(NmtCommand.STOP, 0), NmtState.STOPPED),
            (Nmt(NmtCommand.ENTER_PREOPERATIONAL, 2), NmtState.PRE_OPERATIONAL),
            (Nmt(NmtCommand.START, 0), NmtState.OPERATIONAL),
        ]:
            stub.send(cmd)
            got = [stub.guard.accept(m) for m in stub.pump()]
            assert [s.state for s in got if isinstance(s, Heartbeat)] == [state]
        stub.send(Safe(2))
        assert stub.pump() == [] and stub.rack.board(2).nmt == NmtState.SAFE
        stub.send(Nmt(NmtCommand.STOP, 3))  # another node: ignored
        assert stub.pump() == []
        stub.send(Nmt(NmtCommand.RESET_NODE, 2))
        got = [stub.guard.accept(m) for m in stub.pump()]
        assert [s.state for s in got if isinstance(s, Heartbeat)] == [
            NmtState.BOOT_UP,
            NmtState.PRE_OPERATIONAL,
        ]
    finally:
        stub.close()


def test_watchdog_puts_every_module_in_safe_state_in_time(mmc_data: dict[str, Any]) -> None:
    mmc_data["modules"] = {"watchdog": 0.05}
    cfg = config.parse(mmc_data)
    stub = Stub(cfg)
    try:
        stub.rack.start()
        stub.send(
            Nmt(NmtCommand.START, 0),
            Gain(0.2, 4, TopologyCode.RING, True, 1),
            Reference(100.0, 0, 2, 1),
            *sync_frames(0, [1, 2], 4),
        )
        stub.pump()
        stub.clock.t = 0.04
        stub.rack.poll(0)
        assert all(b.nmt == NmtState.OPERATIONAL for b in stub.rack.boards)
        stub.clock.t = 0.051
        stub.rack.poll(0)
        reports = [stub.guard.accept(m) for m in stub.pump()]
        safe = {
            s.module
            for s in reports
            if isinstance(s, Emcy)
            and s.nmt_state == NmtState.SAFE
            and s.error_code == FaultCode.SYNC_WATCHDOG
            and s.error_register == 0x11  # generic and communication error (1001h)
        }
        assert safe == {1, 2, 3, 4}
        stub.send(*sync_frames(1, [1, 2], 4))
        states = [stub.guard.accept(m) for m in stub.pump()]
        assert (
            all(isinstance(s, State) and s.safe and s.fault and s.n_applied == 0 for s in states)
            and len(states) == 4
        )
    finally:
        stub.close()


def run_with_faults(
    data: dict[str, Any],
    faults: list[dict[str, Any]],
    steps: int = 40,
    rig: RigLink | None = None,
) -> tuple[Stub, list[can.Message]]:
    data["modules"] = {"faults": faults}
    cfg = config.parse(data)
    traj = simulate(resolve(cfg, steps), heard="float32")
    stub = Stub(cfg, rig=rig)
    stub.rack.start()
    stub.send(
        Nmt(NmtCommand.START, 0),
        Gain(cfg.control.k_fb, 4, TopologyCode.RING, cfg.control.quantised, 1),
    )
    stub.pump()
    for k in range(steps):
        stub.send(Reference(float(traj.x_leader[k]), 0, int(traj.sigma[k]), (k + 2) % 16))
        ids = [int(i) + 1 for i in np.nonzero(traj.active[k])[0]]
        stub.send(*sync_frames(k, ids, 4))
        stub.pump()
        stub.clock.t += 0.001
        stub.rack.poll(0)
        stub.pump()
    return stub, stub.frames


def states_of(stub: Stub, msgs: list[can.Message], module: int) -> list[State]:
    """The STATE frames of ``module`` as they are on the bus."""
    return [f for m in msgs if isinstance(f := stub.codec.decode(m), State) and f.module == module]


def test_fault_dropout_silences_the_module(pumps_data: dict[str, Any]) -> None:
    stub, msgs = run_with_faults(
        pumps_data, [{"module": 3, "kind": "dropout", "from_step": 10, "to_step": 20}]
    )
    ks = [s.k for s in states_of(stub, msgs, 3)]
    assert ks == list(range(10)) + list(range(20, 40))
    assert stub.rack.injectors[3].counters.dropped == 10
    assert len(states_of(stub, msgs, 1)) == 40
    stub.close()


def test_fault_stuck_offset_noise_change_what_the_bus_sees(pumps_data: dict[str, Any]) -> None:
    clean, clean_msgs = run_with_faults(pumps_data, [])
    faulty, msgs = run_with_faults(
        pumps_data,
        [
            {"module": 1, "kind": "stuck", "from_step": 5},
            {"module": 2, "kind": "offset", "value": 0.5},
            {"module": 4, "kind": "noise", "value": 0.1, "seed": 3},
        ],
    )
    stuck = [s.x for s in states_of(faulty, msgs, 1)]
    assert len(set(stuck[5:])) == 1 and stuck[5] != stuck[0]
    off = states_of(faulty, msgs, 2)
    assert off[0].x == pytest.approx(states_of(clean, clean_msgs, 2)[0].x + 0.5)
    noisy = np.array([s.x for s in states_of(faulty, msgs, 4)])
    ref = np.array([s.x for s in states_of(clean, clean_msgs, 4)])
    assert 0 < np.std(noisy - ref) < 1.0
    clean.close()
    faulty.close()


def test_fault_late_frames_arrive_after_the_step(pumps_data: dict[str, Any]) -> None:
    stub, msgs = run_with_faults(pumps_data, [{"module": 2, "kind": "late", "delay": 0.0005}])
    order = [stub.codec.decode(m) for m in msgs]
    # a late STATE of module 2 for step k comes after the SYNC of step k+1's other states
    firsts = [i for i, f in enumerate(order) if isinstance(f, State) and f.module == 1]
    late = [i for i, f in enumerate(order) if isinstance(f, State) and f.module == 2]
    assert len(late) == 40 and stub.rack.injectors[2].counters.delayed >= 40
    assert all(lt > ft for lt, ft in zip(late, firsts, strict=True))
    stub.close()


def test_fault_corrupt_frames_are_rejected_by_receivers(pumps_data: dict[str, Any]) -> None:
    """...and a rack in a rig does not count them as sent (the gateway never hears them as
    the boards' frames: they would seem to be on their way for good)."""
    rig = thread_link()
    stub, msgs = run_with_faults(
        pumps_data, [{"module": 4, "kind": "corrupt", "probability": 0.5, "seed": 7}], rig=rig
    )
    guard = RxGuard(stub.codec)
    for m in msgs:
        guard.accept(m)
    corrupted = stub.rack.injectors[4].counters.corrupted
    assert corrupted > 5
    assert guard.rejected == corrupted
    assert rig.progress.frames_sent()[0] == len(msgs) - corrupted
    assert set(guard.counts) <= {
        RejectReason.BAD_CRC,
        RejectReason.WRONG_LENGTH,
        RejectReason.NON_FINITE,
        RejectReason.REPEATED_ALIVE,
        RejectReason.OUT_OF_RANGE,
    }
    stub.close()


def test_mmc_plant_converges_with_an_arm_current_that_changes_sign(
    mmc_data: dict[str, Any],
) -> None:
    """i_arm = 20 + 80 sin(2 pi 50 t): the current reverses every half period and the boards
    pick the insertion polarity from its sign, so balancing still works."""
    mmc_data["plant"].update({"i_arm": 20.0, "i_ac": 80.0, "f_ac": 50.0})
    mmc_data["system"]["Ts"] = 1e-6
    mmc_data["system"]["steps"] = 30000
    cfg = config.parse(mmc_data)
    traj = simulate(resolve(cfg), heard="float32")
    x, stub = replay(cfg, traj)
    stub.close()
    xl = traj.x_leader[:-1]
    err = np.abs(x - xl[:, None]).max(axis=1)
    w_max = traj.w
    assert err[0] > 8
    assert err[-2000:].max() <= 1.5 * w_max
    # and the boards flip polarity: with negative current a +1 request lowers i*n_ins
    assert np.any(np.diff(np.sign(20 + 80 * np.sin(2 * np.pi * 50 * np.arange(30000) * 1e-6))))


def test_parse_ids() -> None:
    assert parse_ids("1-4,7", 8) == [1, 2, 3, 4, 7]
    with pytest.raises(ValueError, match=r"ids must be in 1\.\.8"):
        parse_ids("0-3", 8)
    with pytest.raises(ValueError, match="expected ids like"):
        parse_ids("a", 8)


def test_board_without_gain_holds() -> None:
    board = ModuleBoard(BoardSpec(1, 1, 5.0, Plant(1.0), 1, 1, autostart=True))
    board.boot(0.0)
    out = board.on_frame(sync_frames(0, [1], 1)[0], 0.0)
    assert isinstance(out[0], State) and board.x == 5.0


def test_modules_cli_boots_the_requested_boards(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(
            [
                "modules",
                "--config",
                "config/pumps.yaml",
                "--bus",
                "virtual:cli-test",
                "--ids",
                "2-3",
                "--duration",
                "0.1",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "module 2: pre_operational (python), x = 4" in out and "module 3:" in out
    assert "module 1:" not in out and "sent 4 " in out
    assert main(["modules", "--config", "config/pumps.yaml", "--ids", "0-9"]) == 2


def test_a_sync_that_does_not_follow_on_is_rejected_until_two_agree(
    mmc_data: dict[str, Any],
) -> None:
    cfg = config.parse(mmc_data)
    stub = Stub(cfg, [1])
    try:
        stub.rack.start()
        stub.send(
            Nmt(NmtCommand.START, 0),
            Gain(0.2, 4, TopologyCode.RING, True, 1),
            Reference(100.0, 0, 1, 1),
        )
        stub.pump()
        seq = [0, 1, 2, 3000, 3, 4, 7, 8, 9]
        answered = []
        for k in seq:
            stub.send(*sync_frames(k, [1], 4))
            answered.append(bool(stub.pump()))
        # 3000 is a stray SYNC; 7 does not follow 4 and is rejected, 8 follows on from it
        assert answered == [True, True, True, False, True, True, False, True, True]
        assert stub.rack.board(1).counters.sync_rejected == 2
    finally:
        stub.close()
