"""A busy machine: lockstep stays exact through a stall, real time is set up as Linux real-time
practice does it (and put back), a period that cannot carry its frames is refused before step
0, the timing report is there, the socket-pair bus between processes carries SocketCAN frames
unchanged, and long runs keep their memory bounded."""

import gc
import math
import os
import socket
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from thmas_hil import config
from thmas_hil.apps.clock import RealTime
from thmas_hil.apps.gateway import Gateway
from thmas_hil.apps.pacing import Pacer
from thmas_hil.apps.realtime import RealtimeThread
from thmas_hil.apps.supervisor import KEEP, GatewayView
from thmas_hil.assembly import hil_rig
from thmas_hil.cli.main import main
from thmas_hil.config import BusSpec, RealtimeConfig
from thmas_hil.errors import ConfigError
from thmas_hil.protocol.bustime import BitRates, fd_frame_bits, frame_bits, step_bus_time
from thmas_hil.protocol.codec import Codec, RejectReason
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import resolve
from thmas_hil.testing.campaign import emulated_rig
from thmas_hil.transport.canbus import open_bus
from thmas_hil.transport.pairbus import PairBus, pack, pair

#: a classic CAN bus of 1 Mbit/s (its data rate is not used: no frame is CAN FD)
CLASSIC = BitRates(1_000_000, 5_000_000)


def test_frame_bits_are_those_of_iso_11898() -> None:
    assert frame_bits(8, worst=False) == 111 and frame_bits(8, worst=True) == 135
    assert frame_bits(0, worst=False) == 47 and frame_bits(0, worst=True) == 55
    t = step_bus_time(Codec(12), 12, CLASSIC)
    assert t.frames == 1 + 12 + 2  # SYNC, 12 STATEs, REF and GAIN
    assert t.best == pytest.approx(15 * 111e-6) and t.worst == pytest.approx(15 * 135e-6)
    assert step_bus_time(Codec(100), 100, BitRates(500_000, 500_000)).frames == 3 + 100 + 2


def test_fd_frame_bits_are_those_of_iso_11898_2015() -> None:
    """Counted by hand from the standard's fields: 17 + 13 bits at the nominal rate; ESI and
    DLC, the data, stuff count and CRC-17 (CRC-21 above 16 bytes) with their fixed stuff bits
    (one before every 4 bits: 6 for 4 + 17, 7 for 4 + 21) at the data rate."""
    assert fd_frame_bits(8, worst=False) == (30, 5 + 64 + 21 + 6)
    assert fd_frame_bits(0, worst=False) == (30, 5 + 21 + 6)
    assert fd_frame_bits(64, worst=False) == (30, 5 + 512 + 25 + 7)
    # dynamic stuffing: one bit per 4 of the 17 + 5 + 8n from SOF to the data's end, at most
    # 4 of them in the 17 nominal-rate bits
    assert fd_frame_bits(8, worst=True) == (34, 96 + (86 - 1) // 4 - 4)
    with pytest.raises(ValueError, match="no data length of 9"):
        fd_frame_bits(9, worst=False)


@pytest.fixture
def bus_time_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """The real-time check of the bus time alone: the loop's own floor is measured on this
    machine (encoding and decoding a step's frames), which a busy host makes longer than 1 ms;
    it has its own test (``test_a_period_shorter_than_the_loop_is_refused``)."""
    monkeypatch.setattr("thmas_hil.apps.clock.loop_floor", lambda trip, frames: 0.0)


def test_n12_at_1_ms_fits_can_fd_and_not_classic_can(
    pumps_data: dict[str, Any], bus_time_only: None
) -> None:
    """Issue 26: N = 12 at Ts = 1 ms is accepted at 1/5 Mbit/s CAN FD and refused at classic
    1 Mbit/s, with the numbers."""
    classic = step_bus_time(Codec(12), 12, CLASSIC)
    fd = step_bus_time(Codec(12, fd=True), 12, BitRates(1_000_000, 5_000_000))
    assert fd.frames == classic.frames == 15
    assert fd.best == pytest.approx(15 * (30e-6 + 96 / 5e6))  # 49.2 us a frame
    assert classic.verdict(0.001)[0] is not None
    assert fd.verdict(0.001) == (None, None)
    pumps_data["can"] = {"fd": True}
    gw_cfg = _realtime(pumps_data, 0.001, n=12)
    bus = can.Bus(interface="virtual", channel="fd-fits")
    try:
        gw = Gateway(resolve(gw_cfg), bus, rates=BitRates(1_000_000, 5_000_000))
        assert not gw.warnings
        # FD at 1/1 Mbit/s: 126 bits a frame, more than classic CAN's 111
        with pytest.raises(ConfigError) as e:
            Gateway(resolve(gw_cfg), bus, rates=BitRates(1_000_000, 1_000_000))
        assert "15 frames take 1890-2205 us at 1/1 Mbit/s CAN FD" in str(e.value)
    finally:
        bus.shutdown()


def _realtime(data: dict[str, Any], period: float, n: int = 4) -> config.Config:
    data["gateway"] = data.get("gateway", {}) | {"mode": "realtime", "period": period}
    if n != data["system"]["N"]:
        data["system"]["N"] = n
        data["initial"]["x"] = [float(100 + i) for i in range(n)]
    return config.parse(data)


def test_a_period_the_bus_cannot_carry_is_refused_before_step_0(
    pumps_data: dict[str, Any], bus_time_only: None
) -> None:
    cfg = _realtime(pumps_data, 0.001, n=12)
    bus = can.Bus(interface="virtual", channel="refused")
    try:
        with pytest.raises(ConfigError) as e:
            Gateway(resolve(cfg), bus, rates=CLASSIC)
        assert e.value.key == "gateway.period"
        assert "15 frames take 1665-2025 us at 1 Mbit/s" in str(e.value)
        assert "at least 2531 us" in str(e.value)
        # worst-case stuffing does not fit 2 ms: warned (said before step 0), not refused
        gw = Gateway(resolve(_realtime(pumps_data, 0.002, n=12)), bus, rates=CLASSIC)
        assert len(gw.warnings) == 1 and "with bit stuffing" in gw.warnings[0]
        assert not Gateway(resolve(_realtime(pumps_data, 0.003, n=12)), bus, rates=CLASSIC).warnings
        # a virtual bus has no wire time: 1 ms is fine there
        assert not Gateway(resolve(_realtime(pumps_data, 0.001, n=12)), bus).warnings
    finally:
        bus.shutdown()


def test_a_period_shorter_than_the_loop_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    """config/mmc.yaml has Ts = 2.5 us: in real time it is refused (exit 2), not run late."""
    args = ["gateway", "--config", "config/mmc.yaml", "--mode", "realtime", "--with-modules"]
    assert main([*args, "--bus", "virtual:too-fast", "--steps", "50"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("thmas-hil gateway: error: system.Ts = 2.5e-06 s")
    assert "the gateway's loop needs at least" in err[0] and "lockstep" in err[0]
    # (in real time the boards are in their own process on a socket pair: the C path's frames)
    assert "decoding them in C" in err[0]


@pytest.mark.parametrize("impl", ["python", "c"])
def test_the_loop_floor_is_measured_on_the_path_that_carries_the_frames(
    pumps_data: dict[str, Any], impl: str
) -> None:
    """With ``gateway.impl: c`` on a socket pair the step's frames are encoded and decoded in
    C: the floor under the period is that path's, not the Python reference's."""
    pumps_data["gateway"] = {"impl": impl}
    cfg = _realtime(pumps_data, 1e-9, n=12)
    mine, theirs = pair()
    bus = PairBus(mine, "floor")
    try:
        with pytest.raises(ConfigError, match="needs at least") as e:
            Gateway(resolve(cfg), bus)
        where = {"python": "in Python", "c": "in C"}[impl]
        assert f"for 15 frames on this machine (measured: encoding and decoding them {where})" in (
            str(e.value)
        )
    finally:
        bus.shutdown()
        theirs.close()


class StallingBus(can.BusABC):
    """The gateway's handle, with the gateway's own process stalled (as a busy host would stall
    it) for ``stall`` s at step ``at``: the boards answer meanwhile, their frames wait."""

    def __init__(self, inner: can.BusABC, at: int, stall: float, step: list[int]) -> None:
        self.inner, self.at, self.stall, self.step = inner, at, stall, step
        self.stalled = 0
        super().__init__(channel=inner.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.step[0] in self.at_steps() and self.stalled < len(self.at_steps()):
            self.stalled += 1
            time.sleep(self.stall)
        return self.inner.recv(timeout), False

    def at_steps(self) -> tuple[int, ...]:
        return (self.at, self.at + 7)

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


def test_lockstep_stall_longer_than_the_step_timeout_changes_nothing(
    pumps_data: dict[str, Any],
) -> None:
    """A host stall of 4x the step timeout, twice: the states that arrived meanwhile are taken,
    no module is declared late or lost, and the trajectory is the simulator's bit for bit."""
    # wide enough that a busy machine never makes a board late by itself; the stall is 4x it
    # (the boards' watchdog above the stall: only the gateway's process stalls here)
    pumps_data["gateway"] = {"step_timeout": 0.3}
    pumps_data["modules"] = {"watchdog": 5.0}
    cfg = config.parse(pumps_data)
    steps = 200
    step = [0]
    holder: list[StallingBus] = []

    def wrap(inner: can.BusABC) -> can.BusABC:
        holder.append(StallingBus(inner, 60, 1.2, step))
        return holder[0]

    with emulated_rig(cfg, steps, wrap=wrap) as r:
        r.gateway.hooks.append(lambda t: step.__setitem__(0, t.k + 1))
        traj = r.gateway.run(steps)
    assert holder[0].stalled == 2
    assert r.gateway.counters.late_steps == 0
    assert not [e for e in r.gateway.events if e.kind == "module_lost"]
    sim = simulate(resolve(cfg, steps), heard="float32")
    np.testing.assert_array_equal(traj.x.astype(np.float32), sim.x.astype(np.float32))
    np.testing.assert_array_equal(traj.active, sim.active)


class FakeTime:
    """``time`` for :class:`Pacer`: each reading of the clock 1 us on, a sleep as long as
    asked (the sleeps kept)."""

    def __init__(self) -> None:
        self.t = 0.0
        self.slept: list[float] = []

    def perf_counter(self) -> float:
        self.t += 1e-6
        return self.t

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.t += seconds


@pytest.mark.parametrize(("period", "spin"), [(2e-3, 200e-6), (1e-3, 200e-6), (250e-6, 50e-6)])
def test_the_pacer_spins_the_last_200_us_or_a_fifth_of_a_shorter_period(
    monkeypatch: pytest.MonkeyPatch, period: float, spin: float
) -> None:
    """Sleep, then spin the rest: at most a fifth of the period (a real-time thread that
    spins its whole slack is throttled by the kernel: 50 ms stalls at 250 us)."""
    fake = FakeTime()
    monkeypatch.setattr("thmas_hil.apps.pacing.time", fake)
    pacer = Pacer(period, t0=0.0, k=1)  # step 1 due at one period
    late = pacer.wait()
    assert fake.slept == [pytest.approx(period - spin, abs=2e-6)]
    assert 0.0 <= late <= 1e-6 and pacer.overruns == 0 and pacer.k == 2


def test_the_pace_begins_with_the_first_step(monkeypatch: pytest.MonkeyPatch) -> None:
    """Step 0 begins when it is waited for, however long after the pacer was made: before
    it no step did not fit, so it is neither late nor an overrun; step 1 is due a period
    after it."""
    fake = FakeTime()
    monkeypatch.setattr("thmas_hil.apps.pacing.time", fake)
    pacer = Pacer(1e-3, t0=0.0)
    fake.t = 5.0  # (the run's set-up took 5 s)
    late = pacer.wait()  # (the fake clock moves 1 us a reading)
    assert 0.0 <= late <= 2e-6 and pacer.overruns == 0 and pacer.t0 == pytest.approx(5.0)
    assert pacer.deadline() == pytest.approx(5.001)


@pytest.mark.parametrize("period", [2e-3, 1e-3, 250e-6])
def test_a_real_time_step_waits_for_its_answers_until_a_fifth_of_the_period_is_left(
    period: float,
) -> None:
    """The answers' deadline leaves the step's own work after them (who is alive, its
    hand-off, the next step's leader) a fifth of the period, so that a module that does not
    answer costs no overrun (waiting to the next step's start, each such step overran)."""
    clock = RealTime(period, RealtimeConfig(priority=None, lock_memory=False))
    clock.pacer.t0, clock.pacer.k = 100.0, 8  # (after step 7's wait: step 8 due at t0 + 8 P)
    budget = clock.budget(0.0, 0, lambda: 0)
    assert clock.guard == 0.2 * period
    assert getattr(budget, "deadline", None) == 100.0 + 8 * period - 0.2 * period


@pytest.mark.parametrize("period", [1e-3, 250e-6])
def test_a_real_time_step_polls_for_its_answers_for_the_pacers_spin(period: float) -> None:
    """For the pacer's spin after the frames went out the answers are polled for (a wait of
    0), not slept for: a thread woken by a frame runs tens of microseconds after it came on
    this kind of machine, as long as twelve answers take. Then the wait is to the deadline."""
    clock = RealTime(period, RealtimeConfig(priority=None, lock_memory=False))
    now = time.perf_counter()
    clock.pacer.t0, clock.pacer.k = now + 100.0, 0  # (the deadline: 100 s from now, less guard)
    polled = clock.budget(now + 50.0, 1, lambda: 0)  # (sent 50 s on: polled until then + spin)
    assert polled.next_wait(10.0) == 0.0 and not polled.expired
    assert getattr(polled, "polled", None) == now + 50.0 + clock.pacer.spin
    waits = clock.budget(now - 1.0, 1, lambda: 0)  # (sent a second ago: its spin is over)
    assert waits.next_wait(10.0) == 10.0
    assert 99.0 < waits.next_wait(math.inf) <= 100.0 - clock.guard


def test_realtime_thread_is_set_up_and_put_back() -> None:
    """SCHED_FIFO, mlockall and the frozen GC where permitted (said when not), all undone."""
    before = os.sched_getscheduler(0), gc.isenabled()
    rt = RealtimeThread(RealtimeConfig(priority=10, cpus=[0]))
    notes = rt.enter()
    try:
        if os.geteuid() == 0:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            assert os.sched_getparam(0).sched_priority == 10
            assert "memory locked (mlockall)" in notes
        else:
            assert any("not permitted" in n for n in notes)
        assert os.sched_getaffinity(0) == {0}
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        junk = [[i] for i in range(2000)]  # the young generation grows ...
        del junk
        rt.housekeeping()  # ... and is collected in the slack
        assert gc.get_count()[0] < gc.get_threshold()[0]
        for _ in range(30):  # and old garbage too: cycles that survived young collections
            cycle: list[object] = []
            cycle.append(cycle)
            for _ in range(800):
                _ = [[i] for i in range(2)]
            rt.housekeeping()
        assert gc.get_count()[1] <= gc.get_threshold()[1]
    finally:
        rt.leave()
    assert (os.sched_getscheduler(0), gc.isenabled()) == before
    assert gc.get_freeze_count() == 0 and len(os.sched_getaffinity(0)) == os.cpu_count()


def test_an_unknown_cpu_is_said_not_raised() -> None:
    rt = RealtimeThread(RealtimeConfig(priority=None, lock_memory=False, cpus=[4095]))
    try:
        assert any("gateway.realtime.cpus [4095] refused" in n for n in rt.enter())
    finally:
        rt.leave()


def test_realtime_boards_run_in_their_own_process(pumps_data: dict[str, Any]) -> None:
    cfg = _realtime(pumps_data, 0.002)
    with hil_rig(resolve(cfg, 60), BusSpec("virtual", "rt-process")) as r:
        assert r.rack is None and r.boards_pid is not None and r.boards_pid != os.getpid()
        traj = r.gateway.run(60)
    assert r.gateway.liveness.alive == [1, 2, 3, 4] and traj.steps == 60
    assert r.gateway.timing().steps == 60
    with pytest.raises(ProcessLookupError):  # the boards' process ended with the rig
        for _ in range(50):
            os.kill(r.boards_pid, 0)
            time.sleep(0.1)
    # told to, they share the gateway's process
    data = cfg.model_dump(mode="json")
    data["gateway"]["realtime"]["boards"] = "thread"
    with hil_rig(resolve(config.parse(data), 10), BusSpec("virtual", "rt-thread")) as r:
        assert r.rack is not None and r.boards_pid is None


def test_realtime_c_boards_are_their_own_program_and_end_with_the_rig(
    pumps_data: dict[str, Any],
) -> None:
    """C boards without faults on the socket pair are the C program itself (nothing of Python
    between their frames; lockstep's: tests/test_evidence.py): in real time they answer every
    step the host gives them the time for, with the gateway's frames in C too, and end when
    the gateway's end of the pair closes. (A busy host may hold their process past a step's
    deadline: that step's answers come late and are rejected as stale, and nothing else is.)"""
    pumps_data["modules"] = pumps_data.get("modules", {}) | {"impl": "c"}
    cfg = _realtime(pumps_data, 0.002)
    with hil_rig(resolve(cfg, 200), BusSpec("virtual", "rt-native")) as r:
        assert r.rack is None and r.boards_pid is not None
        comm = Path(f"/proc/{r.boards_pid}/comm").read_text().strip()
        assert comm.startswith("thmas_board_soc"), comm
        argv = Path(f"/proc/{r.boards_pid}/cmdline").read_text().split("\0")
        i = argv.index("--sync-period")  # (they spin for each SYNC as the pacer for a step)
        assert argv[i : i + 4] == ["--sync-period", "0.002", "--sync-spin", repr(200e-6)]
        assert r.gateway.fast is not None
        traj = r.gateway.run(200)
    assert r.gateway.liveness.alive == [1, 2, 3, 4] and traj.steps == 200
    assert r.gateway.answers >= 4 * 190
    guard = r.gateway.guard
    assert set(guard.counts) <= {RejectReason.STALE_STEP}, guard.describe()
    assert guard.rejected <= 4 * 10 and r.gateway.counters.stale_states == guard.rejected
    with pytest.raises(ProcessLookupError):  # the program ended (and was reaped) with the rig
        os.kill(r.boards_pid, 0)


def test_lockstep_timing_report_and_telemetry_gauges(pumps_data: dict[str, Any]) -> None:
    cfg = config.parse(pumps_data)
    seen: list[dict[str, int]] = []
    with emulated_rig(cfg, 30) as r:
        r.gateway.hooks.append(lambda t: seen.append(t.counters))
        r.gateway.run(30)
    timing = r.gateway.timing()
    assert timing.steps == 30 and timing.period is None and timing.start_error is None
    assert 0 < timing.loop.p50 <= timing.loop.p99 <= timing.loop.max
    assert str(timing).startswith("timing: lockstep, 30 steps; loop time per step p50 ")
    assert timing.as_dict()["loop_time"] == timing.loop.us()
    # a step's loop time is known after its hooks: telemetry of step k carries step k-1's
    assert seen[0]["loop_us"] == 0 and all(c["loop_us"] > 0 for c in seen[1:])
    assert r.gateway.counters.loop_us > 0


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, data=bytes(8), is_extended_id=True),
        can.Message(arbitration_id=0x10, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=bytes(range(64)), is_fd=True, bitrate_switch=True),
        can.Message(arbitration_id=0x20, is_error_frame=True, is_extended_id=False),
    ],
)
def test_pair_bus_carries_socketcan_frames_unchanged(msg: can.Message) -> None:
    a, b = pair()
    left, right = PairBus(a, "left"), PairBus(b, "right")
    try:
        left.send(msg)
        got = right.recv(1.0)
        assert got is not None and got.equals(
            msg, timestamp_delta=None, check_channel=False, check_direction=False
        )
    finally:
        left.shutdown()
        right.shutdown()


def test_a_bus_opened_with_kernel_filters_starts_with_an_empty_queue(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """python-can binds a SocketCAN socket, then filters it: frames the bus carried in between
    (another arm's heartbeat on a shared bus, read as a rejected frame at k = 0 on a busy host)
    are dropped as the bus opens, and the first frame read is one that came after."""
    mine, theirs = pair()

    class Bound(PairBus):
        """A socket as python-can's SocketcanBus holds it, bound and not yet filtered."""

        socket = mine

    monkeypatch.setattr("thmas_hil.transport.canbus.can.Bus", lambda **kw: Bound(mine, "vcan9"))
    heartbeat = can.Message(arbitration_id=0x703, data=[0x7F], is_extended_id=False)
    for _ in range(3):
        theirs.send(pack(heartbeat))
    bus = open_bus(BusSpec("socketcan", "vcan9"), filters=[0x181])
    try:
        theirs.send(pack(can.Message(arbitration_id=0x181, data=[1], is_extended_id=False)))
        first = bus.recv(5.0)
        assert first is not None and first.arbitration_id == 0x181
        assert bus.recv(0.0) is None
    finally:
        bus.shutdown()
        theirs.close()


def test_pair_bus_drops_junk_and_sees_its_peer_go() -> None:
    a, b = pair()
    bus = PairBus(b, "boards")
    try:
        a.send(b"not a frame")
        a.send(b"\x00" * 4 + b"\x09" + b"\x00" * 11)  # length 9 in a classic frame
        assert bus.recv(0.2) is None and bus.malformed == 2
        # junk ends no receive, not even one that does not wait: the frame queued behind it
        # is read (as the C receive path reads it)
        a.send(b"junk")
        a.send(pack(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False)))
        got = bus.recv(0.0)
        assert got is not None and got.arbitration_id == 0x181 and bus.malformed == 3
        a.shutdown(socket.SHUT_WR)
        assert bus.recv(0.2) is None and bus.peer_gone
    finally:
        bus.shutdown()
        a.close()


def test_what_the_supervisor_keeps_is_bounded() -> None:
    v = GatewayView()
    for i in range(3 * KEEP):
        v.acks.append({"id": i, "status": "applied"})
    assert len(v.acks) == KEEP and v.acks[-1]["id"] == 3 * KEEP - 1


def test_pair_bus_keeps_to_its_ids() -> None:
    a, b = pair()
    left = PairBus(a, "gateway")
    right = PairBus(b, "boards", can_filters=[{"can_id": 0x401, "can_mask": 0x7FF}])
    try:
        for ident in (0x402, 0x401):
            left.send(can.Message(arbitration_id=ident, data=b"\x01", is_extended_id=False))
        # (a socket pair queues a datagram as it is sent) what it filters out ends no
        # receive, not even one that does not wait
        got = right.recv(0.0)
        assert got is not None and got.arbitration_id == 0x401
        assert right.recv(0.1) is None
    finally:
        left.shutdown()
        right.shutdown()
