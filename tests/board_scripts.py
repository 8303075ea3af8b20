"""Frame scripts for one board: a random but valid life of a gateway and the other boards, and
the ways a bus spoils it (losses, reorderings, stale and repeated frames, junk, NMT, SDO, EMCY),
played into anything that takes frames (:class:`Driven`): the Python and C boards side by side
(tests/test_firmware_c.py) or a script file for the Cortex-M4F binary under QEMU
(tests/test_firmware_target.py); and the frames of N boards as a gateway hears them, going
wrong (:class:`Boards`: the gateway's C paths against its Python path, tests/test_fastpath.py
and tests/test_cloop.py)."""

import contextlib
import math
import random
import socket
import struct
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import can

from firmware_model.cboard import SOURCE
from firmware_model.rack import board_spec
from thmas_hil import config
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import (
    ALIVE_MODULO,
    FRAME_TYPES,
    GATEWAY_SENDS,
    K_MODULO,
    Emcy,
    FaultCode,
    Gain,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    Reference,
    Safe,
    SdoRequest,
    State,
    sync_frames,
    topology_code,
)
from thmas_hil.system import plant_for
from thmas_hil.transport.pairbus import pack


def make(target: str, needs: str, timeout: float = 600) -> str:
    """``make -s TARGET`` of the C firmware's Makefile (its output); a failure names what the
    target ``needs`` (tools/test installs it: without it the test fails, it does not skip)."""
    done = subprocess.run(
        ["make", "-s", "-C", str(SOURCE), target],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    assert done.returncode == 0, f"make {target} failed ({needs}?):\n{done.stderr}"
    return done.stdout


class Driven(Protocol):
    """What a scenario drives: a board (or boards) that boots, takes frames and keeps time."""

    def boot(self) -> None: ...

    def frame(self, msg: can.Message) -> None: ...

    def wait(self, dt: float) -> None: ...


def system(
    n: int, quantised: bool, topology: str, mmc: bool, x0: list[float], fd: bool = False
) -> config.Config:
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
        "can": {"fd": fd},
    })  # fmt: skip


class Script:
    """A gateway and the other boards, as frames: valid steps, and the ways a bus spoils them."""

    def __init__(self, cfg: config.Config, module: int, rng: random.Random) -> None:
        self.cfg, self.module, self.rng = cfg, module, rng
        self.n = cfg.system.N
        self.codec = Codec(self.n, cfg.can.id_offset, fd=cfg.can.fd)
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
        of the time (so the checks behind the CRC are exercised), or malformed: of the other
        format (CAN FD where classic, or back; FD lengths over 8 too), extended, remote."""
        r = self.rng
        ids = self.codec.ids(*FRAME_TYPES)
        frame_id = r.choice(ids) if r.random() < 0.9 else r.randrange(0x800)
        kind = r.random()
        fd = self.cfg.can.fd and r.random() < 0.7
        if 0.08 < kind <= 0.16:
            fd = not fd
        lengths = [8, 8, 8, 2, 1, 0, 7] + ([12, 64] if fd else [])
        data = bytes(r.randrange(256) for _ in range(r.choice(lengths)))
        if r.random() < 0.5 and frame_id in ids:
            with contextlib.suppress(KeyError, IndexError):  # a length its frame has not
                data = self.codec.seal(frame_id, data)
        return can.Message(
            arbitration_id=frame_id if kind > 0.05 else frame_id | 0x10000,
            data=data,
            is_extended_id=kind <= 0.05,
            is_remote_frame=0.05 < kind <= 0.08 and not fd,
            is_fd=fd,
            bitrate_switch=fd and r.random() < 0.8,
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


def scenario(pair: Driven, script: Script, ops: int) -> Iterator[str]:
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


def _bits(v: float) -> str:
    """A double as the hex of its IEEE-754 bits (what the script runner reads)."""
    return f"{struct.unpack('<Q', struct.pack('<d', v))[0]:x}"


class ScriptFile:
    """A scenario written as ``firmware_model/c/arm/script.c`` reads it (its docstring gives
    the format): board ``module`` of ``cfg`` set up as the rack sets it up."""

    def __init__(self, cfg: config.Config, module: int) -> None:
        spec, p = board_spec(cfg, module, plant_for(cfg)), plant_for(cfg)
        numbers = [_bits(v) for v in (spec.watchdog, spec.heartbeat)]
        plant = [_bits(v) for v in (p.i_dc, p.i_ac, p.omega, p.Ts, p.phase, p.scale, spec.x0)]
        self.lines = [" ".join(["I", f"{module:x}", f"{spec.n_modules:x}", f"{spec.id_offset:x}",
                                *numbers, f"{int(spec.autostart):x}", f"{int(spec.fd):x}",
                                *plant])]  # fmt: skip
        self.t = 0.0

    def boot(self) -> None:
        self.lines.append(f"B {_bits(self.t)}")

    def frame(self, msg: can.Message) -> None:
        flags = (msg.is_extended_id | msg.is_remote_frame << 1 | msg.is_error_frame << 2
                 | msg.is_fd << 3)  # fmt: skip
        head = f"R {_bits(self.t)} {msg.arbitration_id:x} {flags:x} {len(msg.data):x}"
        self.lines.append(f"{head} {bytes(msg.data).hex()}")

    def wait(self, dt: float) -> None:
        self.t += dt
        self.lines.append(f"T {_bits(self.t)}")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


@dataclass
class Boards:
    """Frames of N boards, as they go wrong: the generator of the datagrams."""

    codec: Codec
    n: int
    rng: random.Random
    alive: dict[int, int] = field(default_factory=dict)

    def state(self, module: int, k: int, **change: Any) -> can.Message:
        a = self.alive.get(module, self.rng.randrange(16))
        a = (a + change.pop("jump", 1)) % 16
        self.alive[module] = a
        values = {"x": self.rng.uniform(-100.0, 100.0), "k": k % K_MODULO,
                  "n_applied": self.rng.choice([-1, 0, 1]), "operational": True,
                  "safe": False, "fault": False, "alive": a} | change  # fmt: skip
        x = values.pop("x")
        msg = self.codec.encode(State(module=module, x=0.0, **values))
        data = bytearray(msg.data)
        data[0:4] = struct.pack("<f", x)
        msg.data = bytearray(self.codec.seal(msg.arbitration_id, bytes(data)))
        return msg

    def spoilt(self, msg: can.Message) -> bytes:
        """``msg`` as a datagram, spoilt one way or another (or not)."""
        how = self.rng.randrange(10)
        if how == 0:
            msg.data[self.rng.randrange(len(msg.data))] ^= 1 << self.rng.randrange(8)
        elif how == 1:
            msg.data = msg.data[: self.rng.randrange(len(msg.data))]
            msg.dlc = len(msg.data)
        elif how == 2:
            msg.is_fd = not msg.is_fd
            msg.bitrate_switch = msg.is_fd
        elif how == 3:
            msg.is_extended_id = True
        elif how == 4:
            return self.rng.randbytes(self.rng.choice([3, 15, 16, 17, 72]))
        elif how == 5:  # (as a CANopen master's node guarding asks for a heartbeat)
            msg.is_remote_frame = True
        return pack(msg)

    def step(self, k: int, alive: list[int]) -> list[bytes]:
        """The datagrams of step k: most boards answer, some do not, some go wrong."""
        out: list[bytes] = []
        rng = self.rng
        for m in rng.sample(range(1, self.n + 1), self.n):
            roll = rng.random()
            if roll < 0.08:
                continue  # lost
            if roll < 0.14:
                out.append(pack(self.state(m, k, jump=rng.choice([0, 2, 5, 9, 15]))))
            elif roll < 0.2:
                out.append(pack(self.state(m, k + rng.choice([-1, 1, 7]))))
            elif roll < 0.25:
                out.append(pack(self.state(m, k, operational=False, safe=rng.random() < 0.5)))
            elif roll < 0.3:
                out.append(pack(self.state(m, k, x=rng.choice([math.nan, math.inf, 2e6]))))
            elif roll < 0.38:
                out.append(self.spoilt(self.state(m, k)))
            else:
                out.append(pack(self.state(m, k)))
            if rng.random() < 0.1:  # a duplicate, or the board's frame again with the next count
                out.append(pack(self.state(m, k, jump=rng.choice([0, 1]))))
        for _ in range(rng.choice([0, 0, 0, 1, 3])):
            out.append(self.other(k))
        return out

    def other(self, k: int) -> bytes:
        """A frame that is no STATE: a boot-up or heartbeat, an EMCY, one on the gateway's
        own IDs, an unknown ID."""
        m = self.rng.randrange(1, self.n + 1)
        kind = self.rng.randrange(4)
        if kind == 0:
            state = self.rng.choice([NmtState.BOOT_UP, NmtState.OPERATIONAL,
                                     NmtState.OPERATIONAL, NmtState.STOPPED,
                                     NmtState.PRE_OPERATIONAL])  # fmt: skip
            if state == NmtState.BOOT_UP:
                self.alive.pop(m, None)
            beat = self.codec.encode(Heartbeat(module=m, state=state))
            return self.spoilt(beat) if self.rng.random() < 0.3 else pack(beat)
        if kind == 1:
            emcy = Emcy(module=m, error_code=self.rng.choice(list(FaultCode)), error_register=0,
                        nmt_state=NmtState.OPERATIONAL, k=k % K_MODULO,
                        alive=self.rng.randrange(16))  # fmt: skip
            return pack(self.codec.encode(emcy))
        ids = self.codec.ids(*GATEWAY_SENDS) if kind == 2 else [0x7F0, 0x181 + 120]
        return pack(can.Message(arbitration_id=self.rng.choice(ids), data=self.rng.randbytes(8),
                                is_extended_id=False))  # fmt: skip


def drained(sock: socket.socket) -> list[bytes]:
    """Every datagram waiting at ``sock`` (made non-blocking)."""
    sock.setblocking(False)
    out = []
    while True:
        try:
            out.append(sock.recv(100))
        except BlockingIOError:
            return out


def filled(sock: socket.socket, datagrams: list[bytes]) -> int:
    """``datagrams`` sent from ``sock`` (made non-blocking) until its peer's queue is full: how
    many went."""
    sock.setblocking(False)
    for sent, d in enumerate(datagrams):
        try:
            sock.send(d)
        except BlockingIOError:
            return sent
    return len(datagrams)
