"""The C firmware core against the Python board: the same frame sequences (valid runs,
reordered, lost, corrupted and forged frames, NMT commands, watchdog gaps) in, byte-identical
frames and bit-identical states out. ``tools/c_check`` runs this file under AddressSanitizer
and UndefinedBehaviorSanitizer, and the frame handler's fuzz run."""

import contextlib
import os
import random
import struct
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_model.board import ModuleBoard
from firmware_model.cboard import SOURCE, CBoard, socketcan_command
from firmware_model.interface import BoardSpec
from thmas_hil import config
from thmas_hil.assembly import hil_rig
from thmas_hil.errors import ThmasError
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import (
    ALIVE_MODULO,
    FRAME_TYPES,
    K_MODULO,
    MAX_NODES,
    Emcy,
    FaultCode,
    Gain,
    Nmt,
    NmtCommand,
    NmtState,
    Reference,
    Safe,
    SdoRequest,
    State,
    TopologyCode,
    sync_frames,
    topology_code,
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
        mc = self.cfg.modules
        spec = BoardSpec(self.module, self.cfg.system.N, self.cfg.initial.x[self.module - 1],
                         plant_for(self.cfg), mc.watchdog, mc.heartbeat, mc.autostart,
                         self.cfg.can.id_offset)  # fmt: skip
        self.py = ModuleBoard(spec)
        self.c = CBoard(spec)
        self.frames = 0

    def check(self, py_out: list[can.Message], c_out: list[can.Message], what: str) -> None:
        got = [(m.arbitration_id, bytes(m.data)) for m in c_out]
        want = [(m.arbitration_id, bytes(m.data)) for m in py_out]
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


def system(n: int, quantised: bool, topology: str, mmc: bool, x0: list[float]) -> config.Config:
    plant: dict[str, Any] = {"kind": "integrator", "w": 0.5}
    if mmc:
        plant = {"kind": "mmc", "C": 0.5, "i_arm": 10.0, "i_ac": 40.0, "f_ac": 50.0}
    return config.parse({
        "system": {"name": "diff", "N": n, "Ts": 1.0e-4, "M": 10, "steps": 100},
        "plant": plant,
        "control": {"k_fb": 0.01, "quantised": quantised, "topology": topology,
                    "allow_unstable_gain": True},
        "initial": {"x": x0},
        "supervisor": {"profile": [{"m": 0, "sigma": 1, "x_L": 100.0}]},
        "modules": {"watchdog": 0.5, "heartbeat": 1.0},
    })  # fmt: skip


class Script:
    """A gateway and the other boards, as frames: valid steps, and the ways a bus spoils them."""

    def __init__(self, cfg: config.Config, module: int, rng: random.Random) -> None:
        self.cfg, self.module, self.rng = cfg, module, rng
        self.n = cfg.system.N
        self.codec = Codec(self.n, cfg.can.id_offset)
        self.k = 0
        self.alive = {"ref": 0, "gain": 0} | {j: 0 for j in range(1, self.n + 1)}

    def _next(self, key: str | int) -> int:
        """The next alive counter; now and then a jump (frames lost, or an old one replayed)."""
        jump = 1 if self.rng.random() > 0.08 else self.rng.randint(2, ALIVE_MODULO - 1)
        self.alive[key] = (self.alive[key] + jump) % ALIVE_MODULO
        return self.alive[key]

    def parameters(self) -> list[can.Message]:
        r = self.rng
        topo = r.choice(["ring", "bidirectional-ring", "star"])
        return [
            self.codec.encode(Reference(r.uniform(-500, 500), 0, 1, self._next("ref"))),
            self.codec.encode(Gain(r.choice([0.001, 0.01, 0.1, 0.25]), self.n,
                                   topology_code(topo), r.random() < 0.6,
                                   self._next("gain"))),
        ]  # fmt: skip

    def step(self) -> list[can.Message]:
        """SYNC of step k (a random active set, the board often in it) and the others'
        STATEs, with losses, reorderings, duplicates and stale ones now and then."""
        r = self.rng
        others = [j for j in range(1, self.n + 1) if j != self.module]
        active = r.sample(range(1, self.n + 1), r.randint(1, self.n))
        if r.random() < 0.7 and self.module not in active:
            active[r.randrange(len(active))] = self.module
        out = [self.codec.encode(s) for s in sync_frames(self.k, sorted(set(active)), self.n)]
        for j in r.sample(others, len(others)):
            k = self.k if r.random() > 0.05 else (self.k - 1) % K_MODULO
            st = State(j, r.uniform(-900, 900), k, r.choice([-1, 0, 1]), True, False, False,
                       self._next(j) if r.random() > 0.05 else self.alive[j])  # fmt: skip
            out.append(self.codec.encode(st))
        if r.random() < 0.2:  # lost frames
            out = [m for m in out if r.random() > 0.15]
        if r.random() < 0.2 and len(out) > 1:  # two frames swapped
            i = r.randrange(len(out) - 1)
            out[i], out[i + 1] = out[i + 1], out[i]
        if r.random() < 0.05:  # a SYNC that does not follow on (forged or a gateway restart)
            self.k = r.randrange(K_MODULO)
        else:
            self.k = (self.k + 1) % K_MODULO
        return out

    def junk(self) -> can.Message:
        """A frame on one of the system's IDs with random bytes, sealed with a good CRC half
        of the time (so the checks behind the CRC are exercised), or malformed."""
        r = self.rng
        ids = self.codec.ids(*FRAME_TYPES)
        frame_id = r.choice(ids) if r.random() < 0.9 else r.randrange(0x800)
        data = bytes(r.randrange(256) for _ in range(r.choice([8, 8, 8, 2, 1, 0, 7])))
        if r.random() < 0.5 and frame_id in ids:
            with contextlib.suppress(KeyError, IndexError):  # a length its frame has not
                data = self.codec.seal(frame_id, data)
        kind = r.random()
        return can.Message(
            arbitration_id=frame_id if kind > 0.05 else frame_id | 0x10000,
            data=data,
            is_extended_id=kind <= 0.05,
            is_remote_frame=0.05 < kind <= 0.08,
            is_fd=0.08 < kind <= 0.1,
        )

    def nmt(self) -> can.Message:
        """CiA 301 NMT to all, to this board or another, or the gateway's SAFE."""
        r = self.rng
        if r.random() < 0.15:
            return self.codec.encode(Safe(r.choice([0, self.module, (self.module % self.n) + 1])))
        command = r.choice([NmtCommand.START] * 4 + list(NmtCommand))
        node = r.choice([0, 0, self.module, (self.module % self.n) + 1])
        return self.codec.encode(Nmt(command, self.codec.node(node) if node else 0))

    def sdo(self) -> can.Message:
        """An SDO request to this board (or another): reads and writes of its objects (the
        heartbeat and watchdog times too), of objects it has not, and bad commands."""
        r = self.rng
        index, sub = r.choice([(0x1000, 0), (0x1001, 0), (0x1017, 0), (0x1018, 0), (0x1018, 1),
                               (0x1018, 2), (0x1018, 3), (0x1018, 4), (0x1018, 9), (0x2000, 0),
                               (0x2001, 0), (0x2002, 0), (0x2003, 0), (0x6000, 0)])  # fmt: skip
        command = r.choice([0x40, 0x40, 0x2B, 0x2F, 0x23, 0x22, 0x21, 0x60, r.randrange(256)])
        data = r.choice([0, 1, 50, 300, 1000, r.randrange(2**32)])
        module = self.module if r.random() < 0.9 else (self.module % self.n) + 1
        return self.codec.encode(SdoRequest(module, command, index, sub, data))

    def emcy(self) -> can.Message:
        """Another board's emergency (its alive counter as the board tracks it, or repeated)."""
        r = self.rng
        j = (self.module % self.n) + 1
        code = r.choice(list(FaultCode))
        em = Emcy(j, code, r.randrange(256), r.choice(list(NmtState)), self.k, self._next(j))
        return self.codec.encode(em)


def scenario(pair: Pair, script: Script, ops: int) -> Iterator[str]:
    """Drive both boards through ``ops`` random operations; yields what each was."""
    r = script.rng
    pair.boot()
    pair.frame(script.codec.encode(Nmt(NmtCommand.START, 0)))
    for msg in script.parameters():
        pair.frame(msg)
    for _ in range(ops):
        what = r.random()
        if what < 0.6:
            for msg in script.step():
                pair.frame(msg)
            pair.wait(r.choice([1e-4, 1e-3, 5e-3]))
        elif what < 0.7:
            for msg in script.parameters():
                pair.frame(msg)
        elif what < 0.8:
            pair.frame(script.junk())
        elif what < 0.85:
            pair.frame(script.nmt())
        elif what < 0.89:
            pair.frame(script.sdo())
        elif what < 0.9:
            pair.frame(script.emcy())
        else:  # a watchdog gap or a heartbeat's worth of silence
            pair.wait(r.choice([0.2, 0.6, 1.1]))
        yield "ok"


#: random scenarios per run (tools/c_check --fuzz N runs many more, under the sanitizers)
EXAMPLES = int(os.environ.get("THMAS_C_EXAMPLES", "60"))


@settings(max_examples=EXAMPLES, suppress_health_check=list(HealthCheck))
@given(
    n=st.integers(1, 90),
    seed=st.integers(0, 2**32 - 1),
    quantised=st.booleans(),
    topology=st.sampled_from(["ring", "bidirectional-ring", "star"]),
    mmc=st.booleans(),
)
def test_c_board_equals_python_board(
    n: int, seed: int, quantised: bool, topology: str, mmc: bool
) -> None:
    rng = random.Random(seed)
    x0 = [rng.uniform(50, 150) for _ in range(n)]
    cfg = system(n, quantised, topology, mmc, x0)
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
    cmd = socketcan_command(cfg, "nonexistent0", [1, 2, 3, 4])
    done = subprocess.run(
        [*cmd, "--duration", "0.1"], capture_output=True, text=True, timeout=30, check=False
    )
    assert done.returncode == 1
    assert done.stderr.startswith("thmas_board_socketcan: "), done.stderr
    bad = subprocess.run(
        [cmd[0], "--n", "4"], capture_output=True, text=True, timeout=30, check=False
    )
    assert bad.returncode == 2 and "need --iface" in bad.stderr
    with pytest.raises(ThmasError, match="contiguous range"):
        socketcan_command(cfg, "vcan0", [1, 3])


def test_the_core_fits_a_cortex_m4() -> None:
    """``make size``: the core cross-compiled for a Cortex-M4F and linked (soft double from
    libgcc, memset from newlib): .text <= 16 KB, .data + .bss <= 4 KB for N <= 127. The
    toolchain is installed by tools/test; without it this fails, it does not skip."""
    done = subprocess.run(
        ["make", "-s", "-C", str(SOURCE), "size"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, f"make size failed (arm-none-eabi-gcc?):\n{done.stderr}"
    rows = {line.split()[-1]: line.split()[:3] for line in done.stdout.splitlines()[1:]}
    text, data, bss = map(int, rows["build/arm/core.elf"])
    print(f"Cortex-M4F core.elf: text {text} B, data {data} B, bss {bss} B")
    assert text <= 16 * 1024 and data + bss <= 4 * 1024
    assert bss >= 4 * (MAX_NODES + 1)  # one board's state really is in it


@pytest.mark.parametrize("example", ["mmc", "pumps"])
def test_a_rack_of_c_boards_runs_the_hil_loop_as_the_simulator(example: str) -> None:
    """``modules.impl: c``: the gateway against a rack of C boards (each frame handed to all
    of them in one call) gives the simulator's trajectory bit for bit."""
    data = config.load(f"config/{example}.yaml").model_dump(mode="json")
    data["modules"]["impl"] = "c"
    cfg = config.parse(data)
    system = resolve(cfg, 400)
    with hil_rig(system, f"virtual:c-rack-{example}") as rig:
        assert rig.rack is not None and len(rig.rack.boards) == cfg.system.N
        assert all(isinstance(b, CBoard) for b in rig.rack.boards)
        traj = rig.gateway.run(400)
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
