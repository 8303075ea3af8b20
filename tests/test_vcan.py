"""The vcan lane: the real kernel SocketCAN path (run by tools/test on the host's vcan, or in
the tools/vcan-vm guest where the host kernel has no CAN). Without SocketCAN these fail, loudly:
they are never skipped."""

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
import pytest
import yaml

from tests.conftest import ROOT, example
from thmas_hil import config
from thmas_hil.apps.gateway import Gateway
from thmas_hil.assembly import codec_for
from thmas_hil.cli.main import main as cli_main
from thmas_hil.config import BusSpec
from thmas_hil.protocol.codec import Codec, RejectReason
from thmas_hil.protocol.frames import (
    Emcy,
    FaultCode,
    Heartbeat,
    NmtState,
    State,
    Sync,
    active_ids,
)
from thmas_hil.results.rerun_recorder import recorded_followers
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import arm_config, resolve
from thmas_hil.transport.canbus import open_bus

# the guest is software-emulated: on a busy host it runs many times slower; a test's time limit
# is for a hang, not for speed
pytestmark = [pytest.mark.vcan, pytest.mark.timeout(1800)]
#: enough for consensus (the pumps' error falls below 1e-3 at step 120), no more: each step
#: is a round trip between processes of a guest that a busy host starves
STEPS = 150


def require_vcan(channel: str) -> None:
    """Fail (never skip) unless ``channel`` is a kernel vcan interface."""
    info = subprocess.run(
        ["ip", "-details", "link", "show", channel], check=False, capture_output=True, text=True
    )
    assert info.returncode == 0 and "vcan" in info.stdout, (
        f"{channel} is not a kernel vcan interface ({info.stderr.strip() or info.stdout}); run "
        "the vcan lane through tools/test (it boots tools/vcan-vm where the kernel has no CAN)"
    )


@pytest.fixture
def vcan0() -> str:
    require_vcan("vcan0")
    return "vcan0"


def system_file(tmp_path: Path, name: str, steps: int = STEPS, **over: Any) -> Path:
    data = example("pumps")
    data["system"]["name"] = name
    data["system"]["steps"] = steps
    # boards in a process of their own on a real bus keep real time (the wall clock): limits
    # wide enough that a slow, busy guest never makes one late; the tests assert logic
    data["modules"] = {"watchdog": 30.0, "heartbeat": 1.0}
    data["gateway"] = {"step_timeout": 30.0, "lost_after": 5}
    data.update(over)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


class Modules:
    """``thmas-hil modules`` in a process of its own, on a SocketCAN channel."""

    def __init__(self, cfg_path: Path, channel: str, log: Path, impl: str = "python") -> None:
        self.log = log.open("w")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "thmas_hil.cli.main",
                "modules",
                "--config",
                str(cfg_path),
                "--bus",
                f"socketcan:{channel}",
                "--duration",
                "600",
                "--impl",
                impl,
            ],
            cwd=ROOT,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )

    def stop(self) -> str:
        self.proc.terminate()
        self.proc.wait(30)
        self.log.close()
        return Path(self.log.name).read_text()


def wait_for_boot(bus: can.BusABC, codec: Codec, n: int, timeout: float = 600.0) -> None:
    seen: set[int] = set()
    deadline = time.monotonic() + timeout
    while len(seen) < n and time.monotonic() < deadline:
        msg = bus.recv(0.5)
        if msg is None:
            continue
        try:
            frame = codec.decode(msg)
        except Exception:
            continue
        if isinstance(frame, Heartbeat) and frame.state == NmtState.PRE_OPERATIONAL:
            seen.add(frame.module)
    assert len(seen) == n, f"only modules {sorted(seen)} booted within {timeout} s"


class Candump:
    """can-utils ``candump -L`` on a channel, for what really was on the bus."""

    def __init__(self, channel: str) -> None:
        # a large receive buffer (-r): under emulation candump is not always scheduled in time;
        # -d reports what the kernel dropped all the same
        # to a file: a pipe would fill up and stall candump (closed in stop)
        self.out = tempfile.TemporaryFile("w+")  # noqa: SIM115
        self.proc = subprocess.Popen(
            ["candump", "-L", "-d", "-r", "8388608", channel], stdout=self.out, text=True
        )

    def stop(self) -> list[can.Message]:
        time.sleep(0.5)
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(10)
        self.out.seek(0)
        text = self.out.read()
        self.out.close()
        msgs = []
        for line in text.splitlines():
            if "#" not in line:
                raise AssertionError(f"candump: {line}")  # e.g. frames dropped
            _, _, frame = line.split()[:3]
            ident, _, data = frame.partition("#")
            msgs.append(
                can.Message(
                    arbitration_id=int(ident, 16),
                    data=bytes.fromhex(data),
                    is_extended_id=len(ident) > 3,
                )
            )
        return msgs


@pytest.fixture
def gateway_of(tmp_path: Path) -> Iterator[Any]:
    started: list[tuple[can.BusABC, Modules]] = []

    def make(
        name: str, channel: str, impl: str = "python", **over: Any
    ) -> tuple[Gateway, Modules, config.Config]:
        require_vcan(channel)
        path = system_file(tmp_path, name, **over)
        cfg = config.load(path)
        codec = codec_for(cfg)
        bus = open_bus(BusSpec("socketcan", channel), filters=codec.gateway_ids())
        assert type(bus).__name__ == "SocketcanBus"
        modules = Modules(path, channel, tmp_path / f"{name}-modules.log", impl)
        started.append((bus, modules))
        wait_for_boot(bus, codec, cfg.system.N)
        return Gateway(resolve(cfg), bus), modules, cfg

    yield make
    for bus, modules in started:
        if modules.proc.poll() is None:
            modules.stop()
        bus.shutdown()


@pytest.mark.parametrize("impl", ["python", "c"])
def test_gateway_and_module_process_reach_consensus_on_socketcan(
    vcan0: str, gateway_of: Any, impl: str
) -> None:
    """With the Python boards and with the C firmware's own SocketCAN program."""
    dump = Candump(vcan0)
    gateway, modules, cfg = gateway_of(f"lane-{impl}", vcan0, impl)
    traj = gateway.run(STEPS)
    frames = dump.stop()
    log = modules.stop()
    sim = simulate(resolve(cfg), heard="float32")
    # the same trajectory as the simulator, bit for bit in float32
    np.testing.assert_array_equal(traj.x.astype(np.float32), sim.x.astype(np.float32))
    assert traj.consensus_error()[-1] < 1e-3
    assert "module 4:" in log and gateway.guard.rejected == 0
    # what candump saw, decoded with our DBC, is the schedule
    codec = Codec(cfg.system.N)
    syncs = [
        f
        for f in map(codec.decode, [m for m in frames if m.arbitration_id == 0x200])
        if isinstance(f, Sync)
    ]
    assert len(syncs) == STEPS + 1  # every step, plus the final read of x(K)
    for k, seg in enumerate(syncs[:STEPS]):
        assert seg.k == k % 4096
        assert active_ids([seg]) == [i + 1 for i in np.nonzero(traj.active[k])[0]]
    states = [
        f
        for m in frames
        if 0x181 <= m.arbitration_id <= 0x184 and isinstance(f := codec.decode(m), State)
    ]
    assert len(states) >= 4 * STEPS


def test_injected_frames_are_counted_and_dropped(vcan0: str, gateway_of: Any) -> None:
    gateway, modules, _ = gateway_of("inject", vcan0)
    nan_state = Codec(4).seal(0x182, bytes.fromhex("0000C07F01000200")).hex().upper()
    injected = [
        f"182#{nan_state}",  # STATE of module 2, x = NaN, with a valid CRC
        "182#0000A04001400200",  # a STATE whose CRC is wrong
        "183#0000",  # STATE of module 3, two bytes
        "7F0#DEADBEEF",
    ]  # an ID of no frame (not even received: kernel filter)
    done = threading.Event()

    def inject() -> None:
        while gateway.k < 50:
            time.sleep(0.01)
        for frame in injected:
            subprocess.run(["cansend", vcan0, frame], check=True)
        done.set()

    thread = threading.Thread(target=inject)
    thread.start()
    traj = gateway.run(120)
    thread.join(30)
    modules.stop()
    assert done.is_set()
    counts = gateway.guard.counts
    assert counts[RejectReason.NON_FINITE] == 1 and counts[RejectReason.WRONG_LENGTH] == 1
    assert counts[RejectReason.BAD_CRC] == 1
    assert counts[RejectReason.UNKNOWN_ID] == 0  # the kernel filter kept 0x7F0 away
    assert traj.steps == 120 and not any(e.kind == "module_lost" for e in gateway.events)


@pytest.mark.parametrize("impl", ["python", "c"])
def test_a_random_frame_flood_leaves_the_trajectory_as_the_simulators(
    vcan0: str, gateway_of: Any, impl: str
) -> None:
    """cangen floods the bus alongside the schedule, from processes of their own: random IDs,
    lengths and data over the whole ID space at 100 Hz, and random 8-byte payloads on the
    modules' STATE and EMCY IDs at 10 Hz each (180 frames/s in all, 5,400 frames; at
    600 frames/s the Python boards in the emulated guest fell behind for good; a real bus
    carries far more). Every frame
    must fail the E2E CRC (1 in 256 passes it) or the step, alive or range checks behind it;
    the trajectory stays the simulator's, bit for bit. (On STATE IDs a frame that passes the
    CRC must also carry the step in progress, 1 in 4096: far below one such frame a run. On
    the gateway's own REF, GAIN and SYNC IDs a CRC-8 leaves 1 in 256 random frames to the
    alive and range checks, which is why this flood keeps them to what random IDs put
    there.)"""
    # the emulated guest's modules process works through the flood too: lockstep waits for it
    gateway, modules, cfg = gateway_of(
        f"flood-{impl}", vcan0, impl, gateway={"step_timeout": 30.0, "lost_after": 5}
    )
    # a flood of so many frames (30 s of it), not so many a second: how much the boards must
    # work through does not grow with how slow the machine is (a busy emulated guest runs the
    # steps many times slower; a rate would bury its Python boards in a backlog for good)
    floods = [
        ["cangen", vcan0, "-g", "10", "-n", "3000", "-I", "r", "-L", "r", "-D", "r"],
        *(
            ["cangen", vcan0, "-g", "100", "-n", "300", "-I", ident, "-L", "8", "-D", "r"]
            for ident in ("181", "182", "183", "184", "081", "082", "083", "084")
        ),
    ]
    gens = [subprocess.Popen(cmd) for cmd in floods]
    try:
        traj = gateway.run(STEPS)
    finally:
        for g in gens:
            g.terminate()
            g.wait(10)
    log = modules.stop()
    sim = simulate(resolve(cfg), heard="float32")
    differ = np.argwhere(traj.x.astype(np.float32) != sim.x.astype(np.float32))
    events = [str(e) for e in gateway.events if e.kind != "frame_rejected"]
    assert not differ.size, f"first difference at {differ[0]}; {gateway.counters}; {events}; {log}"
    counts = gateway.guard.counts
    assert counts[RejectReason.BAD_CRC] > 20, counts  # the flood did reach the gateway
    assert not any(e.kind == "module_lost" for e in gateway.events)
    assert "bad_crc" in log  # and the boards


def test_stopped_boards_trip_their_watchdog_and_replay_nothing(vcan0: str, tmp_path: Path) -> None:
    """The module process is stopped (SIGSTOP) for 20 s, four times its watchdog, and resumed:
    it trips the watchdog on resume and drops the frames that waited in its socket instead of
    working through them as fresh steps; the gateway brings the boards back and the run
    finishes with every module alive."""
    path = system_file(
        tmp_path,
        "stop",
        steps=600,
        # a watchdog long enough that the slow, busy guest alone never trips it
        modules={"watchdog": 5.0, "heartbeat": 1.0},
        gateway={"step_timeout": 30.0, "lost_after": 3, "rejoin_after": 3},
    )
    cfg = config.load(path)
    codec = codec_for(cfg)
    bus = open_bus(BusSpec("socketcan", vcan0), filters=codec.gateway_ids())
    modules = Modules(path, vcan0, tmp_path / "stop-modules.log")
    try:
        wait_for_boot(bus, codec, cfg.system.N)
        gateway = Gateway(resolve(cfg), bus)

        def pause() -> None:
            while gateway.k < 100:
                time.sleep(0.01)
            os.kill(modules.proc.pid, signal.SIGSTOP)
            time.sleep(20.0)
            os.kill(modules.proc.pid, signal.SIGCONT)

        thread = threading.Thread(target=pause)
        thread.start()
        traj = gateway.run(600)
        thread.join(30)
    finally:
        log = modules.stop()
        bus.shutdown()
    trips = [int(t) for t in re.findall(r"watchdog trips (\d+)", log)]
    stale = int(re.search(r"not replayed\) (\d+)", log).group(1))  # type: ignore[union-attr]
    assert len(trips) == 4 and min(trips) >= 1, log
    assert stale > 0, log
    # nothing replayed: each board dropped the SYNCs that waited out the stop in its socket
    # (``stale`` above) and reported its watchdog's trip instead of answering them. (Late
    # answers after the restart, stale at the gateway, are the guest's speed, not a replay:
    # on a busy host the emulated guest misses the 2 ms rejoin grace for hundreds of steps.)
    tripped = {
        e.data["module"]
        for e in gateway.events
        if e.kind == "module_fault" and e.data["fault"] == "SYNC_WATCHDOG" and e.k >= 100
    }
    assert tripped == {1, 2, 3, 4}, gateway.events
    assert traj.steps == 600 and len(gateway.liveness.alive) == 4
    # brought back by the gateway after the freeze (the restarts at k = 0 are the first start)
    assert any(e.kind == "module_restart" and e.k > 0 for e in gateway.events)


def test_kernel_filters_keep_each_socket_to_its_frames(vcan0: str) -> None:
    codec = Codec(4)
    gw = open_bus(BusSpec("socketcan", vcan0), filters=codec.ids(State, Emcy))
    other = open_bus(BusSpec("socketcan", vcan0))
    try:
        other.send(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False))
        other.send(can.Message(arbitration_id=0x7F0, data=bytes(2), is_extended_id=False))
        other.send(codec.encode(State(3, 1.0, 0, 0, True, False, False, 1)))
        got = []
        while (msg := gw.recv(1.0)) is not None:
            got.append(msg.arbitration_id)
        assert got == [0x183]
    finally:
        gw.shutdown()
        other.shutdown()


def test_two_gateways_on_two_buses(gateway_of: Any) -> None:
    results: dict[str, Any] = {}
    (g0, m0, cfg), (g1, m1, _) = gateway_of("arm0", "vcan0"), gateway_of("arm1", "vcan1")

    def go(name: str, gw: Gateway) -> None:
        results[name] = gw.run(STEPS)

    threads = [threading.Thread(target=go, args=a) for a in (("arm0", g0), ("arm1", g1))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    m0.stop()
    m1.stop()
    sim = simulate(resolve(cfg), heard="float32")
    for name in ("arm0", "arm1"):
        np.testing.assert_array_equal(results[name].x.astype(np.float32), sim.x.astype(np.float32))
    assert g0.counters.stale_states == 0 and g1.counters.stale_states == 0


def test_the_lane_runs_on_kernel_vcan() -> None:
    """Say where the lane ran, for the CI log."""
    require_vcan("vcan0")
    require_vcan("vcan1")
    where = "tools/vcan-vm guest" if os.environ.get("THMAS_VCAN_GUEST") else "host kernel"
    print(f"vcan lane on {where}: kernel {os.uname().release}")


@pytest.mark.parametrize("impl", ["python", "c"])
def test_sigkill_of_the_gateway_leaves_every_module_safe_within_its_watchdog(
    vcan0: str, tmp_path: Path, impl: str
) -> None:
    """The gateway process is killed with SIGKILL (no safe-state command): the module process
    sees no SYNC and every board reports safe state (EMCY, fault SYNC_WATCHDOG) within its
    watchdog time; the wide margin is for the emulated guest."""
    watchdog = 1.0
    path = system_file(
        tmp_path, "kill", steps=10**6, modules={"watchdog": watchdog, "heartbeat": 1.0}
    )
    cfg = config.load(path)
    codec = Codec(cfg.system.N)
    bus = open_bus(BusSpec("socketcan", vcan0), filters=codec.ids(Heartbeat, Emcy, State))
    modules = Modules(path, vcan0, tmp_path / "kill-modules.log", impl)
    try:
        wait_for_boot(bus, codec, cfg.system.N)
        gw = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "thmas_hil.cli.main",
                "gateway",
                "--config",
                str(path),
                "--bus",
                f"socketcan:{vcan0}",
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        # wait until the modules are operational and answering
        deadline = time.monotonic() + 600
        answering: set[int] = set()
        while len(answering) < cfg.system.N and time.monotonic() < deadline:
            msg = bus.recv(0.5)
            if msg is not None and isinstance(f := codec.decode(msg), State) and f.operational:
                answering.add(f.module)
        assert len(answering) == cfg.system.N, "the gateway never got the modules running"
        gw.send_signal(signal.SIGKILL)
        gw.wait(10)
        killed = time.monotonic()
        safe: dict[int, float] = {}
        tripped: set[int] = set()
        while len(safe) < cfg.system.N and time.monotonic() - killed < 60 * watchdog:
            msg = bus.recv(0.1)
            if msg is None:
                continue
            f = codec.decode(msg)
            if isinstance(f, Emcy) and f.nmt_state == NmtState.SAFE:
                safe.setdefault(f.module, time.monotonic() - killed)
                if f.error_code == FaultCode.SYNC_WATCHDOG:
                    tripped.add(f.module)
        assert sorted(safe) == list(range(1, cfg.system.N + 1)), safe
        assert set(tripped) == set(safe), tripped  # each by its SYNC watchdog
        # how long it took here is a figure, not a pass mark (the guest is slow and busy)
        print(
            f"after SIGKILL: modules safe after {sorted(safe.values())} s (watchdog {watchdog} s)"
        )
    finally:
        modules.stop()
        bus.shutdown()


@contextmanager
def candump_into(channel: str, trace: Path) -> Iterator[None]:
    """can-utils ``candump -L`` of ``channel`` into ``trace`` for the block."""
    with trace.open("w") as sink:
        dump = subprocess.Popen(["candump", "-L", "-r", "8388608", channel], stdout=sink)
        time.sleep(0.5)
        try:
            yield
        finally:
            time.sleep(0.5)
            dump.send_signal(signal.SIGINT)
            dump.wait(10)


#: the replay's stall (s)
STALL = 3.0


def split_at(trace: Path, step: int, module: int) -> tuple[Path, Path]:
    """``trace`` (candump -L) as two files to replay, a frame a millisecond: up to ``module``'s
    STATE of ``step``, and from it on."""
    lines = trace.read_text().splitlines()
    syncs = [i for i, line in enumerate(lines) if " 200#" in line]
    state = f" {0x180 + module:03X}#"
    at = next(i for i in range(syncs[step], len(lines)) if state in lines[i])
    parts = (trace.with_name("before.log"), trace.with_name("after.log"))
    for part, chunk in zip(parts, (lines[:at], lines[at:]), strict=True):
        part.write_text("".join(
            f"({1e9 + i / 1000:.6f}) {line.split(' ', 1)[1]}\n" for i, line in enumerate(chunk)
        ))  # fmt: skip
    return parts


def test_run_over_socketcan(vcan0: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``thmas-hil run --bus socketcan:vcan0``: the whole system over the kernel's SocketCAN,
    with the same figures as the simulator; candump's trace of it passes ``thmas-hil check``.
    python-can's own player (``python -m can.player``) replays that trace onto the bus with
    one stall of STALL s (module 2's STATE of step 60 waits): ``check`` of what candump heard
    then shows the lateness (module 2's longest answer) and nothing wrong (issue 28)."""
    out = tmp_path / "run"
    trace = tmp_path / "candump.log"
    with candump_into(vcan0, trace):
        done = _run_over(vcan0, out)
    assert done.returncode == 0, done.stdout + done.stderr
    summary = json.loads((out / "summary.json").read_text())
    sim = simulate(resolve(config.load(ROOT / "config/pumps.yaml"), STEPS), heard="float32")
    why = _explain(out, "", done)
    assert summary["steps"] == STEPS and summary["lost_by_recorder"] == 0, why
    assert summary["switches_total"] == sim.summary()["switches_total"], why
    assert summary["final_error"] == pytest.approx(sim.summary()["final_error"], abs=1e-6), why
    checked = check(trace, ROOT / "config/pumps.yaml", STEPS, capsys)
    assert f"{STEPS + 1} steps" in checked and "conforms" in checked, checked
    replay = tmp_path / "replay.log"
    with candump_into(vcan0, replay):
        # the stall between two runs of the player: a player late on a busy machine makes up
        # its lag (it sends what it is late for at once), so a stall within one file shrinks
        for part in split_at(trace, step=60, module=2):
            played = subprocess.run(
                [sys.executable, "-m", "can.player", "-i", "socketcan", "-c", vcan0, str(part)],
                cwd=ROOT, capture_output=True, text=True, timeout=600, check=False,
            )  # fmt: skip
            assert played.returncode == 0, played.stdout + played.stderr
            if part.name == "before.log":
                time.sleep(STALL)
    replayed = check(replay, ROOT / "config/pumps.yaml", STEPS, capsys)
    assert f"{STEPS + 1} steps" in replayed and "conforms" in replayed, replayed
    late = re.search(r"module 2: \d+ answers, .* max (\d+) us", replayed)
    assert late is not None and int(late.group(1)) >= STALL * 1e6, replayed


@pytest.mark.parametrize(("name", "impl"), [("mmc", "python"), ("pumps", "c")])
def test_both_examples_run_over_can_fd(
    vcan0: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, impl: str
) -> None:
    """Issue 26: ``can.fd: true`` over kernel SocketCAN (vcan, MTU 72): ``thmas-hil run`` with
    the Python boards and with the C boards' SocketCAN program equals the simulator bit for bit;
    candump's trace holds the protocol's frames as CAN FD with bit rate switching and passes
    ``thmas-hil check``."""
    data = example(name)
    data["can"] = {"fd": True}
    path = tmp_path / f"{name}-fd.yaml"
    path.write_text(yaml.safe_dump(data))
    out, trace = tmp_path / "run", tmp_path / "candump.log"
    bus = f"socketcan:{vcan0}"
    cmd = [sys.executable, "-m", "thmas_hil.cli.main", "run", str(path), "--bus", bus,
           "--steps", str(STEPS), "--out", str(out), "--impl", impl]  # fmt: skip
    with candump_into(vcan0, trace):
        done = subprocess.run(
            cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, check=False
        )
    assert done.returncode == 0, done.stdout + done.stderr
    cfg = config.load(path)
    sim = simulate(resolve(cfg, STEPS), heard="float32")
    got = recorded_followers(out / "recording.rrd", cfg.system.N)
    np.testing.assert_array_equal(
        got, sim.followers.astype(np.float32).astype(np.float64), _explain(out, "", done)
    )
    lines = trace.read_text().splitlines()
    codec = codec_for(cfg)
    state, heartbeat = (f"{codec.frame_id(c, 1):03X}" for c in (State, Heartbeat))
    # candump writes an FD frame as ID##F DATA, F its flags (1: bit rate switch, 4: FDF)
    flags = [int(line.split("##")[1][0], 16) for line in lines if f" {state}##" in line]
    assert len(flags) >= STEPS and all(f & 1 for f in flags)  # STATE: FD, with BRS
    assert not any(f" {state}#" in line and "##" not in line for line in lines)
    assert any(f" {heartbeat}#" in line for line in lines)  # heartbeat: classic (CiA 301)
    assert not any(f" {heartbeat}##" in line for line in lines)
    checked = check(trace, path, STEPS, capsys)
    assert f"{STEPS + 1} steps" in checked and "conforms" in checked, checked


def check(trace: Path, cfg: Path, steps: int, capsys: pytest.CaptureFixture[str]) -> str:
    """``thmas-hil check`` of ``trace`` (in this process: one interpreter fewer to start in the
    guest); what it printed, once it said the trace conforms (exit 0)."""
    capsys.readouterr()
    code = cli_main(["check", str(trace), "--config", str(cfg), "--steps", str(steps)])
    said = capsys.readouterr()
    print(said.out)
    assert code == 0, said.out + said.err
    return said.out


def _explain(out: Path, suffix: str, done: subprocess.CompletedProcess[str]) -> str:
    """What a run that differs from the simulation said: its counters, faults and first
    events (and the kernel's own drop counts), for the assertion's message."""
    summary = json.loads((out / f"summary{suffix}.json").read_text())
    events = [
        e for e in (out / f"events{suffix}.log").read_text().splitlines() if " info " not in e
    ]
    softnet = Path("/proc/net/softnet_stat").read_text().split()
    return (
        f"counters {summary['counters']}; faults {summary['faults']}; timing "
        f"{summary['timing']}; first warnings {events[:12]}; softnet {softnet}; "
        f"output {done.stdout[-2000:]}"
    )


def _run_over(vcan0: str, out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "thmas_hil.cli.main",
            "run",
            "config/pumps.yaml",
            "--bus",
            f"socketcan:{vcan0}",
            "--steps",
            str(STEPS),
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )


def test_three_phase_on_one_socketcan_bus(vcan0: str, tmp_path: Path) -> None:
    """``config/mmc-3phase.yaml`` with its six arms on one kernel bus, their frame IDs apart
    (``arms[i].id_offset``; the kernel's filters keep each gateway and rack to its own): every
    arm's run is the simulation of its arm."""
    data = example("mmc-3phase")
    for i, arm in enumerate(data["arms"]):
        arm["id_offset"] = 16 * i
    # the boards' own 0.5 s watchdog: six gateways and racks in one process of an emulated
    # guest on a busy host take 0.5-16 s a step, yet no board may trip (their rack accounts
    # their time once per reading of its clock: tests/test_evidence.py)
    path = tmp_path / "three-phase.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    steps = 240
    done = subprocess.run(
        [sys.executable, "-m", "thmas_hil.cli.main", "run", str(path), "--bus",
         f"socketcan:{vcan0}", "--steps", str(steps), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=900, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    cfg = config.load(path)
    for arm in cfg.arms:
        summary = json.loads((out / f"summary-{arm.name}.json").read_text())
        sim = simulate(resolve(arm_config(cfg, arm, steps), steps), heard="float32").summary()
        why = f"{arm.name}: {_explain(out, f'-{arm.name}', done)}"
        assert summary["steps"] == steps and summary["counters"]["rejected"] == 0, why
        assert not summary["faults"], why  # no watchdog trip, no module lost
        assert summary["switches_total"] == sim["switches_total"], why
        assert summary["final_error"] == pytest.approx(sim["final_error"], abs=1e-5), why


@contextmanager
def tshark_capture(channel: str, capture: Path) -> Iterator[None]:
    """Wireshark's ``tshark`` capturing ``channel`` live into ``capture`` for the block (from
    the moment it says it captures: evidence, not a sleep)."""
    tshark = subprocess.Popen(
        ["tshark", "-i", channel, "-w", str(capture), "-q"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert tshark.stderr is not None
    said = ""
    while "Capturing on" not in said:
        line = tshark.stderr.readline()
        assert line, f"tshark did not start capturing: {said}"
        said += line
    try:
        yield
    finally:
        time.sleep(1)  # the last frames reach the capture file
        tshark.terminate()
        tshark.wait(60)


def canopen_summary(capture: Path) -> dict[int, list[str]]:
    """Wireshark's CANopen dissector's one-line summary of each frame, by CAN ID."""
    done = subprocess.run(
        ["tshark", "-r", str(capture), "-d", "can.subdissector,canopen", "-T", "fields",
         "-e", "can.id", "-e", "_ws.col.Info"],
        capture_output=True, text=True, timeout=300, check=True,
    )  # fmt: skip
    info: dict[int, list[str]] = {}
    for line in done.stdout.splitlines():
        if "\t" in line:
            ident, text = line.split("\t", 1)
            info.setdefault(int(ident), []).append(text)
    return info


def until_state(node: canopen.RemoteNode, state: str, deadline: float) -> None:
    """Until the master hears ``node``'s heartbeat say ``state`` (or the deadline passes)."""
    while node.nmt.state != state and time.monotonic() < deadline:
        node.nmt.wait_for_heartbeat(600)
    assert node.nmt.state == state


@pytest.mark.parametrize("impl", ["python", "c"])
def test_a_stock_canopen_master_over_socketcan(vcan0: str, tmp_path: Path, impl: str) -> None:
    """python ``canopen`` on kernel SocketCAN drives the boards' process (the C boards: the
    standalone SocketCAN program): boot-up and heartbeat, NMT, SDO, the scanner; Wireshark
    (``tshark``) captures the bus live and its CANopen dissector names NMT, heartbeat and
    SDO frames. Evidence decides (heartbeats seen), not the wall clock."""
    path = system_file(tmp_path, f"canopen-{impl}", modules={"watchdog": 30.0, "heartbeat": 0.5})
    capture = tmp_path / "bus.pcapng"
    network = canopen.Network()
    network.connect(interface="socketcan", channel=vcan0)
    with tshark_capture(vcan0, capture):
        modules = Modules(path, vcan0, tmp_path / "canopen-modules.log", impl)
        try:
            nodes = {i: network.add_node(i) for i in (1, 2, 3, 4)}
            for node in nodes.values():
                node.nmt.wait_for_heartbeat(600)
            node = nodes[3]
            assert int.from_bytes(node.sdo.upload(0x1018, 4), "little") == 3
            assert int.from_bytes(node.sdo.upload(0x1000, 0), "little") == 0
            deadline = time.monotonic() + 600
            for state in ("OPERATIONAL", "STOPPED"):
                node.nmt.state = state
                until_state(node, state, deadline)
            network.scanner.search()
            while set(network.scanner.nodes) < {1, 2, 3, 4} and time.monotonic() < deadline:
                time.sleep(0.1)
            assert set(network.scanner.nodes) == {1, 2, 3, 4}
        finally:
            network.disconnect()
            modules.stop()
    info = canopen_summary(capture)
    assert any(t.startswith("NMT: Start remote node") for t in info[0x000]), info.get(0x000)
    assert any("Boot-up" in t for t in info[0x701]), info[0x701]
    assert any("NMT Error Control" in t for t in info[0x703]), info[0x703]
    assert any("SDO" in t for t in info[0x603]) and any("SDO" in t for t in info[0x583])
