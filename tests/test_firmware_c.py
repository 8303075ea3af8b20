"""The C firmware core against the Python board: the same frame sequences (valid runs,
reordered, lost, corrupted and forged frames, NMT commands, watchdog gaps) in, byte-identical
frames and bit-identical states out. ``tools/c_check`` runs this file under AddressSanitizer
and UndefinedBehaviorSanitizer, and the frame handler's fuzz run."""

import os
import random
import struct
import subprocess
from dataclasses import dataclass, field

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_model.board import ModuleBoard
from firmware_model.cboard import CBoard, socketcan_command
from firmware_model.rack import board_spec
from tests.board_scripts import Script, make, scenario, system
from thmas_hil import config
from thmas_hil.algorithm.topology import TOPOLOGIES
from thmas_hil.assembly import hil_rig
from thmas_hil.config import BusSpec
from thmas_hil.errors import ThmasError
from thmas_hil.protocol.frames import (
    MAX_NODES,
    Gain,
    Nmt,
    NmtCommand,
    Reference,
    State,
    TopologyCode,
    sync_frames,
)
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import plant_for, resolve


class Collect(can.BusABC):
    """A bus handle that keeps what is sent on it."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []
        super().__init__(channel="collect")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@dataclass
class Pair:
    """The Python board and the C board (two implementations of one :class:`Board`), made
    from one spec and fed alike."""

    cfg: config.Config
    module: int
    clock: Clock = field(default_factory=Clock)

    def __post_init__(self) -> None:
        spec = board_spec(self.cfg, self.module, plant_for(self.cfg))
        self.py = ModuleBoard(spec)
        self.c = CBoard(spec)
        self.frames = 0

    def check(self, py_out: list[can.Message], c_out: list[can.Message], what: str) -> None:
        got = [(m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch) for m in c_out]
        want = [(m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch) for m in py_out]
        assert got == want, f"{what}: frames differ"
        assert struct.pack("<d", self.c.x) == struct.pack("<d", self.py.x), f"{what}: x differs"
        assert self.c.nmt == self.py.nmt, what
        assert self.c.fault == self.py.fault and self.c.step_index == self.py.step_index, what
        self.frames += len(got)

    def boot(self) -> None:
        self.check(self.py.boot(self.clock.t), self.c.boot(self.clock.t), "boot")

    def frame(self, msg: can.Message) -> None:
        t = self.clock.t
        self.check(self.py.receive(msg, t), self.c.receive(msg, t), f"frame {msg}")

    def wait(self, dt: float) -> None:
        self.clock.t += dt
        t = self.clock.t
        self.check(self.py.tick(t), self.c.tick(t), f"tick at {t}")


#: random scenarios per run (tools/c_check runs them under the sanitizers)
EXAMPLES = int(os.environ.get("THMAS_C_EXAMPLES", "60"))


@settings(max_examples=EXAMPLES, suppress_health_check=list(HealthCheck))
@given(
    n=st.integers(1, 90),
    seed=st.integers(0, 2**32 - 1),
    quantised=st.booleans(),
    topology=st.sampled_from(sorted(TOPOLOGIES)),  # every one: a new topology is tested in C
    mmc=st.booleans(),
    fd=st.booleans(),
)
def test_c_board_equals_python_board(
    n: int, seed: int, quantised: bool, topology: str, mmc: bool, fd: bool
) -> None:
    """Frame for frame, bit for bit (and format: CAN FD, bit rate switching) on classic and
    CAN FD networks."""
    rng = random.Random(seed)
    x0 = [rng.uniform(50, 150) for _ in range(n)]
    cfg = system(n, quantised, topology, mmc, x0, fd)
    module = rng.randint(1, n)
    pair = Pair(cfg, module)
    for _ in scenario(pair, Script(cfg, module, rng), 120):
        pass
    assert pair.frames > 0


def test_c_board_steps_a_valid_run_and_rejects_what_python_rejects() -> None:
    """A plain run in step (the board active every step) moves the state as the law says, and a
    corrupted, a stale and a repeated frame are dropped by both with the same reason."""
    cfg = system(4, True, "ring", False, [100.0, 104.0, 96.0, 101.0])
    pair = Pair(cfg, 2)
    script = Script(cfg, 2, random.Random(1))
    pair.boot()
    pair.frame(script.codec.encode(Nmt(NmtCommand.START, 0)))
    pair.frame(script.codec.encode(Reference(100.0, 0, 4, 1)))
    pair.frame(script.codec.encode(Gain(0.01, 4, TopologyCode.RING, True, 1)))
    for k in range(5):
        for seg in sync_frames(k, [1, 2, 3, 4], 4):
            pair.frame(script.codec.encode(seg))
        pair.frame(script.codec.encode(State(1, 100.0 + k, k, 0, True, False, False, k + 1)))
    # n_2 = sign(x_1 - x_2) moves x_2 by w = 0.5: 104 -> 103.5 -> 103 -> 102.5 -> 103 -> 103.5
    assert pair.c.x == pair.py.x == 103.5
    assert pair.c.counters.active_steps == 5
    good = script.codec.encode(State(1, 99.0, 5, 0, True, False, False, 6))
    bad = can.Message(
        arbitration_id=good.arbitration_id,
        data=bytes(good.data[:7]) + b"\x00",
        is_extended_id=False,
    )
    for msg, reason in ((bad, 4), (good, 7)):  # BAD_CRC; STALE_STEP (no SYNC of step 5)
        pair.frame(msg)
        assert pair.c.last_rx == reason
    assert sum(pair.c.counters.rejected.values()) == 2
    assert pair.c.counters.rejected == pair.py.counters.rejected


@pytest.mark.parametrize("n", [1, 40, 41, 127])
def test_c_board_accepts_every_size(n: int) -> None:
    cfg = system(n, True, "ring", False, [100.0] * n)
    for module in {1, n}:
        pair = Pair(cfg, module)
        for _ in scenario(pair, Script(cfg, module, random.Random(n)), 15):
            pass


def test_the_socketcan_program_builds_and_says_what_it_needs() -> None:
    """The standalone board program builds with the strict flags; without a usable interface
    it fails in one line, never silently (this host's kernel may have no SocketCAN at all)."""
    cfg = system(4, True, "ring", False, [100.0, 104.0, 96.0, 101.0])
    cmd = socketcan_command(cfg, plant_for(cfg), [1, 2, 3, 4], iface="nonexistent0")
    done = subprocess.run(
        [*cmd, "--duration", "0.1"], capture_output=True, text=True, timeout=30, check=False
    )
    assert done.returncode == 1
    assert done.stderr.startswith("thmas_board_socketcan: "), done.stderr
    bad = subprocess.run(
        [cmd[0], "--n", "4"], capture_output=True, text=True, timeout=30, check=False
    )
    assert bad.returncode == 2 and "need --iface" in bad.stderr
    for fd in ("x", "-1", "3x", "0"):  # (0: this process's stdin, no socket)
        wrong = subprocess.run(
            [cmd[0], "--socket", fd, *cmd[3:]], capture_output=True, text=True, timeout=30,
            stdin=subprocess.DEVNULL, check=False,
        )  # fmt: skip
        assert wrong.returncode == 2 and f"--socket {fd}: no" in wrong.stderr, wrong.stderr
    rig = {  # a rig's progress: a memory file of RackProgress's doubles, with the gateway
        ("--progress", "3"): "--progress and --gateway go together",
        ("--gateway", "1"): "--progress and --gateway go together",
        ("--progress", "x", "--gateway", "1"): "--progress x: not a descriptor",
        ("--progress", "0", "--gateway", "-5"): "--gateway -5: not a process id",
        ("--progress", "0", "--gateway", "1"): "--progress 0: no memory file of 5 doubles",
        # a real-time rig's SYNC period and spin
        ("--sync-period", "0.001"): "--sync-period and --sync-spin go together",
        ("--sync-spin", "0.0002"): "--sync-period and --sync-spin go together",
        ("--sync-period", "0.001", "--sync-spin", "0.0006"): "the spin at most half a period",
        ("--sync-period", "0", "--sync-spin", "0"): "--sync-spin 0: not a time in (0, 1] s",
        ("--sync-period", "1ms", "--sync-spin", "0.0002"): "--sync-period 1ms: not a time",
        ("--sync-period", "nan", "--sync-spin", "0.0002"): "--sync-period nan: not a time",
        ("--sync-period", "0.001", "--sync-spin", "-1"): "--sync-spin -1: not a time",
        ("--sync-period", "2", "--sync-spin", "0.0002"): "--sync-period 2: not a time",
    }
    for extra, says in rig.items():
        wrong = subprocess.run(
            [*cmd, *extra], capture_output=True, text=True, timeout=30,
            stdin=subprocess.DEVNULL, check=False,
        )  # fmt: skip
        assert wrong.returncode == 2 and says in wrong.stderr, (extra, wrong.stderr)
    with pytest.raises(ThmasError, match="contiguous range"):
        socketcan_command(cfg, plant_for(cfg), [1, 3], iface="vcan0")


def test_the_core_fits_a_cortex_m4() -> None:
    """``make size``: the core cross-compiled for a Cortex-M4F and linked (soft double from
    libgcc, memset from newlib): .text <= 16 KB, .data + .bss <= 4 KB for N <= 127. The
    toolchain is installed by tools/test; without it this fails, it does not skip."""
    out = make("size", "arm-none-eabi-gcc")
    rows = {line.split()[-1]: line.split()[:3] for line in out.splitlines()[1:]}
    text, data, bss = map(int, rows["build/arm/core.elf"])
    print(f"Cortex-M4F core.elf: text {text} B, data {data} B, bss {bss} B")
    assert text <= 16 * 1024 and data + bss <= 4 * 1024
    assert bss >= 4 * (MAX_NODES + 1)  # one board's state really is in it


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
@pytest.mark.parametrize("example", ["mmc", "pumps"])
def test_a_rack_of_c_boards_runs_the_hil_loop_as_the_simulator(example: str, fd: bool) -> None:
    """``modules.impl: c``: the gateway against a rack of C boards (each frame handed to all
    of them in one call) gives the simulator's trajectory bit for bit, on classic CAN and CAN
    FD (where a frame of the other format would be dropped: none is)."""
    data = config.load(f"config/{example}.yaml").model_dump(mode="json")
    data["modules"]["impl"] = "c"
    data["can"]["fd"] = fd
    cfg = config.parse(data)
    system = resolve(cfg, 400)
    with hil_rig(system, BusSpec("virtual", f"c-rack-{example}")) as rig:
        assert rig.rack is not None and len(rig.rack.boards) == cfg.system.N
        assert all(isinstance(b, CBoard) for b in rig.rack.boards)
        traj = rig.gateway.run(400)
        assert rig.codec.is_fd(State) is fd and rig.gateway.guard.rejected == 0
        assert sum(sum(b.counters.rejected.values()) for b in rig.rack.boards) == 0
    sim = simulate(system, heard="float32")
    np.testing.assert_array_equal(traj.x.astype(np.float32), sim.x.astype(np.float32))
    np.testing.assert_array_equal(traj.active, sim.active)


def test_a_state_before_the_first_sync_is_stale_and_costs_the_genuine_nothing() -> None:
    """A well-formed STATE of a neighbour before any SYNC (forged, or a flood's frame that
    passed the CRC) is stale for both boards: it must not set that neighbour's alive counter,
    or the genuine first STATE after it would be dropped and the step's input lost (seen in the
    lane's flood under load)."""
    cfg = system(4, True, "ring", False, [100.0, 104.0, 96.0, 101.0])
    pair = Pair(cfg, 2)
    codec = Script(cfg, 2, random.Random(3)).codec
    pair.boot()
    pair.frame(codec.encode(Nmt(NmtCommand.START, 0)))
    pair.frame(codec.encode(Reference(100.0, 0, 4, 1)))
    pair.frame(codec.encode(Gain(0.01, 4, TopologyCode.RING, True, 1)))
    pair.frame(codec.encode(State(1, 500.0, 0, 0, True, False, False, 1)))  # forged, alive 1
    assert pair.py.counters.rejected == pair.c.counters.rejected == {"stale_step": 1}
    for seg in sync_frames(0, [1, 2, 3, 4], 4):
        pair.frame(codec.encode(seg))
    pair.frame(codec.encode(State(1, 100.0, 0, 0, True, False, False, 1)))  # the genuine one
    for seg in sync_frames(1, [1, 2, 3, 4], 4):
        pair.frame(codec.encode(seg))
    assert pair.py.counters.neighbour_missing == pair.c.counters.neighbour_missing == 0
    assert pair.py.x == pair.c.x == 103.5  # n_2 = sign(x_1 - x_2) = -1 applied: 104 -> 103.5
