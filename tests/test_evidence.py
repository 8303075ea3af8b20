"""Deterministic under load: liveness by evidence where the boards are ours.

A busy host starves one side of a rig while the other runs. Where the rig emulates the boards,
the gateway charges them only with waits they are to blame for, and their watchdog trips only
when the gateway has halted; a side that really stopped (SIGSTOP of the boards' process alone)
is still lost and rejoins. The starvation is made here on purpose (a thread that does not run
for seconds), so these tests do not depend on how busy the machine is."""

import itertools
import json
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from firmware_model.cboard import socketcan_command
from firmware_model.rack import ModuleRack, RigLink, rack_process, rack_spec, thread_link
from tests.conftest import ROOT, children
from thmas_hil import config
from thmas_hil.apps.pacing import SPIN
from thmas_hil.assembly import hil_rig
from thmas_hil.config import BusSpec
from thmas_hil.protocol.codec import Codec, RejectReason
from thmas_hil.protocol.frames import (
    Emcy,
    FaultCode,
    Gain,
    Reference,
    State,
    Sync,
    TopologyCode,
)
from thmas_hil.results.rerun_recorder import RerunRecorder, read_recording, recorded_followers
from thmas_hil.runner import run_system
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import plant_for, resolve
from thmas_hil.transport.evidence import TRANSIT, BoardsEvidence, RackProgress, process_halted
from thmas_hil.transport.pairbus import PairBus, pair


class StarvedRack(can.BusABC):
    """The boards' bus handle, with the boards' thread kept off the CPU for ``stall`` s right
    after it receives the SYNC of step ``at`` (as a busy host would keep it)."""

    def __init__(self, inner: can.BusABC, codec: Codec, at: int, stall: float) -> None:
        self.inner, self.codec, self.at, self.stall = inner, codec, at, stall
        self.stalled = False
        super().__init__(channel=inner.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self.inner.recv(timeout)
        if msg is not None and msg.arbitration_id == self.codec.frame_id(Sync):
            frame = self.codec.decode(msg)
            if isinstance(frame, Sync) and frame.k == self.at and not self.stalled:
                self.stalled = True
                time.sleep(self.stall)
        return msg, False


class HeldAnswers(can.BusABC):
    """The boards' bus handle, with their answers to the SYNC of step ``at`` held on the way
    for ``hold`` s (a busy kernel's soft interrupts wait for the CPU), and in the meantime a
    frame from another node on each of their STATE IDs, which fails the CRC."""

    def __init__(self, inner: can.BusABC, codec: Codec, at: int, hold: float) -> None:
        self.inner, self.codec, self.at, self.hold = inner, codec, at, hold
        self.held: list[can.Message] = []
        self._timer: threading.Timer | None = None
        super().__init__(channel=inner.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        states = range(self.codec.frame_id(State, 1), self.codec.frame_id(State, 5))
        frame = self.codec.decode(msg) if msg.arbitration_id in states else None
        if not (isinstance(frame, State) and frame.k == self.at):
            self.inner.send(msg, timeout)
            return
        self.held.append(msg)
        junk = bytes([msg.data[0] ^ 1]) + bytes(msg.data[1:])  # x's last bit: the CRC fails
        self.inner.send(can.Message(arbitration_id=msg.arbitration_id, data=junk,
                                    is_extended_id=False))  # fmt: skip
        if self._timer is None:
            self._timer = threading.Timer(self.hold, self._deliver)
            self._timer.start()

    def _deliver(self) -> None:
        for msg in self.held:
            self.inner.send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False


def test_answers_on_their_way_behind_another_nodes_frames_are_not_late(
    pumps_data: dict[str, Any],
) -> None:
    """The boards answered step 40 but their answers take 4x the step timeout to reach the
    gateway, and another node's frames on their STATE IDs reach it first: what fails the CRC
    is not heard as the boards', so their answers are still on their way, nobody is late and
    the trajectory is the simulator's (counting every frame received as heard, the wait was
    charged to the boards and step 40 ended without them)."""
    pumps_data["gateway"] = {"step_timeout": 0.3}
    cfg = config.parse(pumps_data)
    system = resolve(cfg, 80)
    with hil_rig(system, BusSpec("virtual", "held-answers"), linked=True) as rig:
        assert rig.rack is not None
        held = HeldAnswers(rig.rack.bus, rig.codec, at=40, hold=1.2)
        rig.rack.bus = held
        traj = rig.gateway.run(80)
        gw = rig.gateway
        held.shutdown()
    assert len(held.held) == 4 and gw.guard.counts[RejectReason.BAD_CRC] == 4
    assert gw.counters.late_steps == 0 and gw.counters.stale_states == 0
    sim = simulate(system, heard="float32")
    np.testing.assert_array_equal(traj.x.astype(np.float32), sim.x.astype(np.float32))


def _starved_run(cfg: config.Config, linked: bool, steps: int = 150) -> Any:
    with hil_rig(
        resolve(cfg, steps), BusSpec("virtual", f"starved-{linked}"), linked=linked
    ) as rig:
        assert rig.rack is not None
        starved = StarvedRack(rig.rack.bus, rig.codec, at=60, stall=1.5)
        rig.rack.bus = starved
        traj = rig.gateway.run(steps)
        return traj, rig.gateway, rig.rack, starved


def test_boards_that_do_not_get_the_cpu_for_seconds_are_neither_late_nor_lost(
    pumps_data: dict[str, Any],
) -> None:
    """The boards' thread is off the CPU for 5x the step timeout and 3x their watchdog:
    linked to the gateway, nobody is late or lost, no watchdog trips, the trajectory is the
    simulator's; unlinked (the wall clock), the same stall makes every module late and lost."""
    pumps_data["gateway"] = {"step_timeout": 0.3}
    pumps_data["modules"] = {"watchdog": 0.5}
    cfg = config.parse(pumps_data)
    traj, gw, rack, starved = _starved_run(cfg, linked=True)
    assert starved.stalled
    assert gw.counters.late_steps == 0 and not [e for e in gw.events if e.kind == "module_lost"]
    assert all(b.counters.watchdog_trips == 0 for b in rack.boards)
    assert rack.excused >= 1.0  # the stall was left out of the boards' time
    sim = simulate(resolve(cfg, 150), heard="float32")
    np.testing.assert_array_equal(traj.x.astype(np.float32), sim.x.astype(np.float32))
    _, gw, _, starved = _starved_run(cfg, linked=False)
    assert starved.stalled and gw.counters.late_steps > 0
    assert len({e.data["module"] for e in gw.events if e.kind == "module_lost"}) == 4


_benches = itertools.count()


@contextmanager
def rack_on_a_bench(
    pumps_data: dict[str, Any], clock: Callable[[], float], rig: RigLink, impl: str = "python"
) -> Iterator[tuple[can.BusABC, ModuleRack]]:
    """Four booted boards (0.5 s watchdog, autostart) in a rack on the ``clock`` given, and
    the gateway's end of their virtual bus: frames are sent and polled by hand."""
    pumps_data["modules"] = {"watchdog": 0.5, "autostart": True, "impl": impl}
    cfg = config.parse(pumps_data)
    channel = f"bench-{next(_benches)}"
    gateway = can.Bus(interface="virtual", channel=channel)
    boards = can.Bus(interface="virtual", channel=channel)
    try:
        spec = rack_spec(cfg, range(1, 5), plant_for(cfg))
        rack = ModuleRack.from_spec(spec, boards, clock=clock, rig=rig)
        rack.start()
        yield gateway, rack
    finally:
        gateway.shutdown()
        boards.shutdown()


#: what the gateway says first: the reference and the gain
HELLO = (Reference(10.0, 0, 4, 1), Gain(0.1, 4, TopologyCode.RING, True, 1))


#: frames on the bus during a silence of this rack's gateway that feed no board's watchdog
UNFED = {
    # NMT's 0x000 is every system's on a shared bus (a three-phase converter's arms): another
    # gateway's NMT to its own nodes (seen under load: an arm's six boards tripped at once)
    "another system's NMT": lambda i: can.Message(arbitration_id=0, data=bytes([1, 100])),
    # GAIN (a new k_fb) feeds no watchdog; nor does a SYNC of a step the boards do not expect
    "this system's GAIN": lambda i: Codec(4).encode(
        Gain(0.1 + i / 1000, 4, TopologyCode.RING, True, (i + 2) % 16)
    ),
    "a stray SYNC": lambda i: Codec(4).encode(Sync(0, 1000 + 7 * i, 0b1111)),
}


@pytest.mark.parametrize("frame", UNFED.values(), ids=UNFED.keys())
@pytest.mark.parametrize("halted", [False, True], ids=["gateway there", "gateway halted"])
@pytest.mark.parametrize("impl", ["python", "c"])
def test_frames_that_feed_no_watchdog_are_no_sign_of_this_gateway(
    pumps_data: dict[str, Any], frame: Any, halted: bool, impl: str
) -> None:
    """While this rack's gateway is silent (starved, still there), frames that feed no board's
    watchdog must not count as the gateway's voice, or the silence is not left out of the
    boards' time and their watchdog trips: the rack asks the boards when they were fed. A
    gateway that has halted is charged: the same silence trips every watchdog."""
    now = [0.0]
    rig = RigLink(RackProgress(), lambda: halted)
    with rack_on_a_bench(pumps_data, lambda: now[0], rig, impl) as (gateway, rack):
        codec = Codec(4)
        for f in (*HELLO, Sync(0, 0, 0b1111)):
            gateway.send(codec.encode(f))
        for _ in range(10):
            rack.poll(0.0)
        for i in range(150):  # 3 s of silence of this gateway, a frame every 50 ms
            now[0] += 0.02
            if i % 2 == 0:
                gateway.send(frame(i))
            rack.poll(0.0)
        trips = [b.counters.watchdog_trips for b in rack.boards]
        assert trips == ([1] * 4 if halted else [0] * 4)
        assert rack.excused == (0.0 if halted else pytest.approx(3.0 - 0.25, abs=0.05))


@pytest.mark.parametrize("every", range(2, 13))
@pytest.mark.parametrize("impl", ["python", "c"])
def test_a_rack_preempted_between_two_readings_of_its_clock_trips_nothing(
    pumps_data: dict[str, Any], impl: str, every: int
) -> None:
    """The rack's own thread loses the CPU for 0.3 s (over half the 0.5 s watchdog) now and
    then, between two readings of its clock (at every ``every``-th reading: each place that
    can land), while its gateway, still there, is silent for 30 s: the boards' timers run at
    the time the rack accounted, so no watchdog trips (seen under load: all six boards of one
    three-phase arm tripping at once)."""
    codec = Codec(4)
    now, reads = [0.0], [0]

    def preempted() -> float:
        reads[0] += 1
        now[0] += 0.3 if reads[0] % every == 0 else 0.005
        return now[0]

    with rack_on_a_bench(pumps_data, preempted, thread_link(), impl) as (gateway, rack):
        for f in (*HELLO, Sync(0, 0, 0b1111)):
            gateway.send(codec.encode(f))
        rack.poll(0.0)
        assert all(b.fed_at > 0 for b in rack.boards)  # the SYNC fed them
        while now[0] < 30.0:
            rack.poll(0.0)
        assert [b.counters.watchdog_trips for b in rack.boards] == [0] * 4


def test_one_deaf_board_is_no_silence_of_the_gateway(pumps_data: dict[str, Any]) -> None:
    """The gateway talks (a SYNC every 20 ms) but board 4 hears nothing: its watchdog trips on
    the rack's time, the others' does not, and nothing is left out of the boards' time (the
    silence is the latest feed's, not the deaf board's)."""
    now = [0.0]
    with rack_on_a_bench(pumps_data, lambda: now[0], thread_link()) as (gateway, rack):
        codec = Codec(4)
        for f in HELLO:
            gateway.send(codec.encode(f))
        rack.poll(0.0)
        deaf = rack.boards[3]
        deaf.take = lambda decoded, msg, now: []  # type: ignore[attr-defined]
        for k in range(150):
            now[0] += 0.02
            gateway.send(codec.encode(Sync(0, k, 0b0111)))
            rack.poll(0.0)
        assert [b.counters.watchdog_trips for b in rack.boards] == [0, 0, 0, 1]
        assert rack.excused == 0.0


def boards_process() -> int:
    """The process id of this process's emulated boards: the rack's process (``modules``) or
    the C boards' own program."""
    racks = [p.pid for p in multiprocessing.active_children() if p.name == "modules"]
    programs = [pid for pid in children(os.getpid()) if b"thmas_board_socketcan" in _cmdline(pid)]
    (pid,) = [p for p in racks if p is not None] + programs
    return pid


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # (a child that ended meanwhile)
        return b""


@pytest.mark.parametrize("impl", ["python", "c"])
def test_a_halted_boards_process_is_lost_and_rejoins(
    tmp_path: Path, pumps_data: dict[str, Any], impl: str
) -> None:
    """``run`` with the boards in a process of their own (the rack's, or the C boards' own
    program), that process alone stopped (SIGSTOP: it halted, which is evidence) for 3 s: every
    module is lost, and back once it runs again (the boards resume at the present step); the
    run's summary says so."""
    pumps_data["gateway"] = {"step_timeout": 0.2}
    pumps_data["modules"] = {"impl": impl}
    stopped = threading.Event()
    argv: list[bytes] = []

    def freeze(t: Any) -> None:
        if t.k == 100 and not stopped.is_set():
            boards = boards_process()
            argv.extend(_cmdline(boards).split(b"\0"))
            os.kill(boards, signal.SIGSTOP)
            stopped.set()
            threading.Timer(3.0, os.kill, (boards, signal.SIGCONT)).start()

    (result,) = run_system(
        config.parse(pumps_data),
        tmp_path,
        bus=BusSpec("virtual", "halted"),
        boards="process",
        steps=400,
        progress=freeze,
    ).values()
    lost = [e for e in result.events if e.kind == "module_lost"]
    back = [e for e in result.events if e.kind == "module_rejoined"]
    assert {e.data["module"] for e in lost} == {1, 2, 3, 4}
    assert {e.data["module"] for e in back} == {1, 2, 3, 4}
    assert all(b.k > e.k for b in back for e in lost)
    assert result.failure is None and result.lost_by_recorder == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["faults"]["module_lost"] == 4
    if impl == "c":  # (in lockstep they spin for each SYNC once they answered the last)
        i = argv.index(b"--sync-period")
        assert argv[i : i + 4] == [b"--sync-period", b"0.0", b"--sync-spin", repr(SPIN).encode()]


def test_process_halted_reads_proc() -> None:
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert not process_halted(proc.pid)
        proc.send_signal(signal.SIGSTOP)
        for _ in range(200):  # the state changes when the kernel has stopped it
            if process_halted(proc.pid):
                break
            time.sleep(0.01)
        assert process_halted(proc.pid)
        proc.send_signal(signal.SIGCONT)
    finally:
        proc.kill()
        proc.wait()
    assert process_halted(proc.pid)  # gone


def test_rack_progress_says_what_was_handled() -> None:
    p = RackProgress()
    assert p.behind(sent_at=1.0, syncs=0)  # nothing drained yet
    p.drained(2.0)
    assert not p.behind(sent_at=1.5, syncs=0) and p.behind(sent_at=2.5, syncs=0)
    # a SYNC not yet handled: behind while it may still be on its way, not once lost
    p.drained(10.0)
    assert p.behind(sent_at=9.0, syncs=1) and not p.behind(sent_at=1.0, syncs=1)
    p.synced(1)
    assert not p.behind(sent_at=9.0, syncs=1)
    p.owes(time.monotonic() - 1.0)  # a delayed answer overdue: still owed
    assert p.behind(sent_at=1.5, syncs=1)


def test_frames_on_their_way_are_the_hosts_doing_until_written_off() -> None:
    """Boards that handled everything but whose answers the gateway has not received yet (a
    busy kernel delivers late) are not charged; once the rack has sent nothing for TRANSIT s,
    what never arrived is written off as lost (and waiting is charged again)."""
    p = RackProgress()
    p.drained(time.monotonic() + 1.0)
    p.synced(1)
    ev = BoardsEvidence(p, lambda: False)
    assert not ev.behind(sent_at=0.0, syncs=1, heard=0)  # nothing sent: nothing owed
    p.sending(True)
    p.sending(True)
    p.sending(False)  # a frame a fault corrupted: never heard as theirs
    assert ev.behind(0.0, 1, heard=1) and not ev.behind(0.0, 1, heard=2)
    assert not BoardsEvidence(p, lambda: True).behind(0.0, 1, heard=1)  # halted: charged
    # heard more than they sent: another node's frames passed the CRC; taken off at once,
    # so that a frame of theirs on its way after them is still seen
    ev.settle(heard=5)
    assert ev.foreign == 3 and not ev.behind(0.0, 1, heard=5)
    p.sending(True)
    p.sending(True)
    p.refused(True)  # the bus refused the second
    assert ev.behind(0.0, 1, heard=5) and not ev.behind(0.0, 1, heard=6)
    p._v[4] = time.monotonic() - TRANSIT - 1.0  # the last send long ago
    assert not ev.behind(0.0, 1, heard=5) and ev.lost == 1
    p.sending(True)
    assert ev.behind(0.0, 1, heard=5) and not ev.behind(0.0, 1, heard=6) and ev.lost == 1


def test_rack_progress_crosses_processes() -> None:
    p = RackProgress()
    ctx = multiprocessing.get_context("spawn")
    child = ctx.Process(target=p.drained, args=(123.0,))
    child.start()
    child.join(60)
    assert child.exitcode == 0 and not p.behind(122.0, 0) and p.behind(124.0, 0)


def _slow(delay: float) -> Any:
    original = RerunRecorder.on_telemetry

    def slow(self: RerunRecorder, t: Any) -> None:
        time.sleep(delay)
        original(self, t)

    return slow


def test_lockstep_waits_for_a_slow_recorder_and_loses_nothing(
    tmp_path: Path, pumps_data: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A recorder far slower than the loop: the loop waits for it (bounded backpressure) and
    the recording holds every step."""
    monkeypatch.setattr(RerunRecorder, "on_telemetry", _slow(0.002))
    cfg = config.parse(pumps_data)
    (result,) = run_system(
        cfg, tmp_path, bus=BusSpec("virtual", "slow-recorder"), steps=600
    ).values()
    assert result.failure is None and result.lost_by_recorder == 0
    assert result.counters["telemetry_dropped"] == 0
    rows = read_recording(result.recording)["/x"]
    assert sorted(rows) == list(range(601))


def test_a_recorder_that_dies_fails_the_run(
    tmp_path: Path, pumps_data: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    original = RerunRecorder.on_telemetry

    def dies(self: RerunRecorder, t: Any) -> None:
        if t.k == 200:
            raise MemoryError("the recorder ran out of memory")
        original(self, t)

    monkeypatch.setattr(RerunRecorder, "on_telemetry", dies)
    (result,) = run_system(
        config.parse(pumps_data), tmp_path, bus=BusSpec("virtual", "dying-recorder"), steps=600
    ).values()
    assert result.failure is not None and "the recorder stopped: MemoryError" in result.failure
    assert result.stopped  # the loop did not outrun a recorder that was gone


@pytest.mark.parametrize("impl", ["python", "c"])
def test_a_whole_rig_frozen_twice_loses_nothing(tmp_path: Path, impl: str) -> None:
    """``thmas-hil run`` (boards in a process of their own: the rack's, or the C boards' own
    program) frozen whole (SIGSTOP of every process of its session) twice while it steps:
    nothing is lost, the recording is the simulator's bit for bit."""
    steps = 6000 if impl == "python" else 20000  # (C boards step faster: still running)
    proc = subprocess.Popen(
        [sys.executable, "-m", "thmas_hil.cli", "run", "config/pumps.yaml", "--boards",
         "process", "--impl", impl, "--steps", str(steps), "--out", str(tmp_path / "run")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    assert proc.stderr is not None
    assert "run folder" in proc.stderr.readline()
    for pause in (1.0, 1.0):
        time.sleep(pause)
        os.killpg(proc.pid, signal.SIGSTOP)
        time.sleep(2.0)
        os.killpg(proc.pid, signal.SIGCONT)
    running = proc.poll() is None  # the freezes came while it stepped (else they prove nothing)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert running, "the run ended before it was frozen: make it longer"
    assert "module_lost" not in (tmp_path / "run" / "events.log").read_text()
    got = recorded_followers(tmp_path / "run" / "recording.rrd", 4)
    sim = simulate(resolve(config.load(ROOT / "config" / "pumps.yaml"), steps), heard="float32")
    np.testing.assert_array_equal(got, sim.followers.astype(np.float32).astype(np.float64))


@contextmanager
def native_rig(
    pumps_data: dict[str, Any], gateway: int, sync: tuple[float, float] | None = None
) -> Iterator[tuple[PairBus, subprocess.Popen[str], RackProgress, list[str]]]:
    """The four C boards of ``pumps_data`` as their own program (0.2 s watchdog, autostart) in
    a rig whose gateway is process ``gateway`` (``sync``: a real-time rig's period and spin),
    and this end of their socket pair; when the block ends (the pair closed), what the program
    said of each module, in ``said``."""
    pumps_data["modules"] = {"watchdog": 0.2, "autostart": True, "impl": "c"}
    cfg = config.parse(pumps_data)
    mine, theirs = pair()
    progress, shared = RackProgress.in_file()
    ids, rig = [1, 2, 3, 4], (shared, gateway)
    cmd = socketcan_command(cfg, plant_for(cfg), ids, socket=theirs.fileno(), rig=rig, sync=sync)
    proc = subprocess.Popen(
        cmd, pass_fds=(theirs.fileno(), shared), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    theirs.close()
    os.close(shared)
    bus = PairBus(mine, "native-rig")
    said: list[str] = []
    assert proc.stderr is not None
    try:
        assert "boards 1-4" in proc.stderr.readline()  # (said once booted)
        yield bus, proc, progress, said
    finally:
        mine.shutdown(socket.SHUT_WR)
        out, _ = proc.communicate(timeout=60)
        said.extend(out.splitlines())
        bus.shutdown()


def _until(bus: can.BusABC, codec: Codec, want: Callable[[list[Any]], bool]) -> list[Any]:
    """The frames ``bus`` receives until ``want`` of them all holds (at most 60 s: the
    evidence decides, the time limit only ends a broken run)."""
    got: list[Any] = []
    for _ in range(6000):
        msg = bus.recv(0.01)
        if msg is not None:
            got.append(codec.decode(msg))
            if want(got):
                return got
    raise AssertionError(f"not seen in 60 s; got {got}")


def _handled(progress: RackProgress, sent_at: float, syncs: int) -> None:
    """Wait until the boards have handled all sent by ``sent_at`` (``syncs`` SYNCs in all), as
    their progress says (at most 60 s)."""
    for _ in range(6000):
        if not progress.behind(sent_at, syncs):
            return
        time.sleep(0.01)
    raise AssertionError(f"the boards did not handle {syncs} SYNCs in 60 s")


def _states(frames: list[Any], k: int) -> set[int]:
    return {f.module for f in frames if isinstance(f, State) and f.k == k}


def test_c_boards_in_a_rig_report_progress_and_trip_only_when_the_gateway_halts(
    pumps_data: dict[str, Any],
) -> None:
    """The C boards' program in a rig (``--progress``, ``--gateway``) keeps time as the rack
    does: it says what it handled and sent (RackProgress); while its gateway is there but
    silent (holding its step, starved) no watchdog trips, even for 5x its time; once the
    gateway has halted (SIGSTOP), every watchdog does."""
    stand_in = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        with native_rig(pumps_data, stand_in.pid) as (bus, _, progress, said):
            codec = Codec(4)
            for frame in HELLO:
                bus.send(codec.encode(frame))
            sent_at = time.monotonic()
            bus.send(codec.encode(Sync(0, 0, 0b1111)))
            frames = _until(bus, codec, lambda got: _states(got, 0) == {1, 2, 3, 4})
            _handled(progress, sent_at, 1)
            booted = [f for f in frames if not isinstance(f, State)]
            assert progress.frames_sent()[0] >= len(booted) + 4
            time.sleep(1.0)  # silent, not halted: 5x the watchdog
            silent = [codec.decode(m) for m in iter(lambda: bus.recv(0.0), None)]
            assert not [f for f in silent if isinstance(f, Emcy)]
            stand_in.send_signal(signal.SIGSTOP)
            tripped = _until(
                bus, codec,
                lambda got: {f.module for f in got if isinstance(f, Emcy)
                             and f.error_code == FaultCode.SYNC_WATCHDOG} == {1, 2, 3, 4},
            )  # fmt: skip
            assert not [f for f in frames if isinstance(f, Emcy)] and tripped
    finally:
        stand_in.kill()
        stand_in.wait()
    assert [line.endswith("watchdog trips 1") for line in said] == [True] * 4, said


@pytest.mark.parametrize("period", [0.05, 0.0])
def test_c_boards_of_a_rig_answer_each_sync_early_late_or_on_time(
    pumps_data: dict[str, Any], period: float
) -> None:
    """In a rig (``--sync-period``, ``--sync-spin``) the C boards spin for each SYNC from the
    spin before it is due (a period after the last came; in lockstep, period 0, once they
    answered it) to the spin after: a SYNC in that window, one before it and one after it (the
    gateway late, or a step skipped) are each answered by every board, and a frame that is no
    SYNC is taken while they sleep until the window; no watchdog trips."""
    spin = 0.01
    with native_rig(pumps_data, os.getpid(), sync=(period, spin)) as (bus, proc, _, said):
        codec = Codec(4)
        for frame in HELLO:
            bus.send(codec.encode(frame))

        def answered(k: int) -> Callable[[list[Any]], bool]:
            return lambda got: _states(got, k) == {1, 2, 3, 4}

        for k, after in enumerate((0.0, period, period - 3 * spin, period + 3 * spin, 0.0)):
            time.sleep(max(after, 0.0))  # (from the last answers: the next is due a period on)
            bus.send(codec.encode(Sync(0, k, 0b1111)))
            _until(bus, codec, answered(k))
        bus.send(codec.encode(Reference(12.0, 0, 4, 2)))  # (taken asleep: no SYNC is due)
        bus.send(codec.encode(Sync(0, 5, 0b1111)))
        _until(bus, codec, answered(5))
        assert proc.poll() is None
    assert [line.endswith("nmt 5 watchdog trips 0") for line in said] == [True] * 4, said


@contextmanager
def rack_in_a_rig(
    pumps_data: dict[str, Any],
) -> Iterator[tuple[PairBus, int, RackProgress]]:
    """As :func:`native_rig`, the Python boards' rack in a process of its own in a rig whose
    gateway is this process; yields the rack's process id instead."""
    pumps_data["modules"] = {"watchdog": 0.2, "autostart": True}
    cfg = config.parse(pumps_data)
    mine, theirs = pair()
    spec = rack_spec(cfg, range(1, 5), plant_for(cfg))
    bus = PairBus(mine, "rack-rig")
    try:
        with rack_process(spec, theirs, linked=True) as (pid, evidence):
            assert evidence is not None
            yield bus, pid, evidence.progress
            mine.shutdown(socket.SHUT_WR)
    finally:
        bus.shutdown()


@pytest.mark.parametrize("impl", ["python", "c"])
def test_boards_in_a_rig_that_did_not_run_skip_the_syncs_superseded(
    pumps_data: dict[str, Any], impl: str
) -> None:
    """The boards' process stopped while its gateway went on (three SYNCs queued): they resume
    at the present step, not replaying the past (the SYNCs superseded are skipped, counted as
    handled), and their own stall trips no watchdog; the C boards' program does as the Python
    rack does, frame for frame."""
    rig: Any = native_rig(pumps_data, os.getpid()) if impl == "c" else rack_in_a_rig(pumps_data)
    with rig as (bus, proc, progress, *_):
        pid = proc if isinstance(proc, int) else proc.pid
        codec = Codec(4)
        for frame in HELLO:
            bus.send(codec.encode(frame))
        bus.send(codec.encode(Sync(0, 0, 0b1111)))
        frames = _until(bus, codec, lambda got: _states(got, 0) == {1, 2, 3, 4})
        os.kill(pid, signal.SIGSTOP)
        for _ in range(6000):
            if process_halted(pid):
                break
            time.sleep(0.01)
        sent_at = time.monotonic()
        for k in (1, 2, 3):
            bus.send(codec.encode(Sync(0, k, 0b1111)))
        time.sleep(0.5)  # stopped for 2.5x the watchdog
        os.kill(pid, signal.SIGCONT)
        _handled(progress, sent_at, 4)  # the three queued (as far as counts go: one taken)
        for k in (4, 5):  # (one at a time, as a lockstep gateway sends them)
            sent_at = time.monotonic()
            bus.send(codec.encode(Sync(0, k, 0b1111)))
            _handled(progress, sent_at, k + 1)
        frames += _until(bus, codec, lambda got: _states(got, 5) == {1, 2, 3, 4})
        assert progress._v[2] == 6  # every SYNC counted as handled, those superseded too
    answered = sorted({f.k for f in frames if isinstance(f, State)})
    assert answered == RESUMED
    assert not [f for f in frames if isinstance(f, Emcy)]


#: the steps that boards stopped at step 1 and resumed as step 4 comes answer (the SYNCs of
#: steps 1 and 2 superseded by 3's; 3 and 4 resynchronise them: a jump is taken on its second
#: SYNC)
RESUMED = [0, 4, 5]
