"""The C firmware core (``firmware_model/c/thmas_board.c``) in this process, through ctypes.

:func:`library` builds the core and the generated packing code into a shared library with the
system C compiler on first use (``-std=c99 -Wall -Wextra -Wconversion -Wshadow -Werror``,
cached under ``firmware_model/c/build/`` by a hash of the sources and flags); with
``THMAS_C_SANITIZE=1`` it is built with AddressSanitizer and UndefinedBehaviorSanitizer (the
process must then preload libasan, as ``tools/c_check`` does). :class:`CBoard` is one board:
raw frames in, raw frames out, the plant driven through the hardware seam's callbacks by the
same :class:`~thmas_hil.algorithm.plant.Plant` as the Python board's.
"""

import ctypes
import math
import os
from collections.abc import Sequence
from functools import cache
from pathlib import Path

import can

from firmware_model.interface import Board, BoardCounters, BoardSpec, Measure
from thmas_hil.algorithm.plant import Plant
from thmas_hil.config import Config
from thmas_hil.errors import ThmasError
from thmas_hil.native import CFLAGS, SANITIZE, build
from thmas_hil.protocol.frames import FaultCode, NmtState

SOURCE = Path(__file__).parent / "c"
#: what the core's sources include (a change to any of them rebuilds it)
HEADERS = [SOURCE / "thmas_board.h", SOURCE / "thmas.h", SOURCE / "thmas_topology.h",
           SOURCE / "thmas_formats.h", SOURCE / "thmas_plant.h"]  # fmt: skip

_SEND = ctypes.CFUNCTYPE(
    None,
    ctypes.c_void_p,
    ctypes.c_uint32,
    ctypes.POINTER(ctypes.c_uint8),
    ctypes.c_uint8,
    ctypes.c_bool,
)
_READ = ctypes.CFUNCTYPE(ctypes.c_double, ctypes.c_void_p)
_APPLY = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_double, ctypes.c_uint32)
_SAFE = ctypes.CFUNCTYPE(None, ctypes.c_void_p)


class _Hw(ctypes.Structure):
    _fields_ = [("ctx", ctypes.c_void_p), ("send", _SEND), ("read_state", _READ),
                ("apply_input", _APPLY), ("enter_safe", _SAFE)]  # fmt: skip


class _Frame(ctypes.Structure):
    _fields_ = [("id", ctypes.c_uint32), ("extended", ctypes.c_bool),
                ("remote", ctypes.c_bool), ("error", ctypes.c_bool), ("fd", ctypes.c_bool),
                ("len", ctypes.c_uint8), ("data", ctypes.c_uint8 * 8)]  # fmt: skip


#: the names of thmas_counters_t's fields, in order (thmas_board.h)
COUNTERS = (
    "steps",
    "active_steps",
    "neighbour_missing",
    "ignored_states",
    "watchdog_trips",
    "segments_out_of_order",
    "sync_rejected",
    "out_of_range",
    "accepted",
    "alive_gaps",
)
#: thmas_rx_t in order (thmas_board.h), as RejectReason's values (THMAS_RX_OK first)
REJECT_REASONS = ("ok", "wrong_format", "unknown_id", "wrong_length", "bad_crc", "out_of_range",
                  "non_finite", "stale_step", "repeated_alive", "stale_alive",
                  "own_id")  # fmt: skip
REASONS = len(REJECT_REASONS)


class _Counters(ctypes.Structure):
    _fields_ = [(name, ctypes.c_uint32) for name in COUNTERS] + [
        ("rejected", ctypes.c_uint32 * REASONS)
    ]


def sanitized() -> bool:
    return os.environ.get("THMAS_C_SANITIZE") == "1"


@cache
def library() -> ctypes.CDLL:
    """The C core as a shared library (built on first use)."""
    flags = CFLAGS + (SANITIZE if sanitized() else [])
    name = "libthmas_board-asan.so" if sanitized() else "libthmas_board.so"
    sources = [SOURCE / "thmas_board.c", SOURCE / "thmas.c", SOURCE / "host" / "bank.c"]
    path = build(SOURCE / "build" / name, flags, sources,
                 HEADERS)  # fmt: skip
    lib = ctypes.CDLL(str(path))
    lib.thmas_board_size.restype = ctypes.c_uint32
    lib.thmas_board_init.restype = ctypes.c_bool
    lib.thmas_board_init.argtypes = [ctypes.c_void_p, ctypes.c_uint16, ctypes.c_uint16,
                                     ctypes.c_uint16, ctypes.c_double, ctypes.c_double,
                                     ctypes.c_bool, ctypes.c_bool, _Hw]  # fmt: skip
    lib.thmas_board_boot.argtypes = [ctypes.c_void_p, ctypes.c_double]
    lib.thmas_board_tick.argtypes = [ctypes.c_void_p, ctypes.c_double]
    lib.thmas_board_rx.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Frame), ctypes.c_double]
    lib.thmas_board_rx.restype = ctypes.c_int
    u16 = ctypes.c_uint16
    lib.thmas_bank_rx.argtypes = [ctypes.c_void_p, ctypes.c_void_p, u16, u16,
                                  ctypes.POINTER(_Frame), ctypes.c_double]  # fmt: skip
    lib.thmas_board_nmt.argtypes = [ctypes.c_void_p]
    lib.thmas_board_step.argtypes = [ctypes.c_void_p]
    lib.thmas_board_step.restype = ctypes.c_int32
    lib.thmas_board_fault.argtypes = [ctypes.c_void_p]
    lib.thmas_board_fault.restype = ctypes.c_uint16
    lib.thmas_board_fed.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_double)]
    lib.thmas_board_fed.restype = ctypes.c_bool
    lib.thmas_board_nmt.restype = ctypes.c_uint8
    lib.thmas_board_counters.argtypes = [ctypes.c_void_p]
    lib.thmas_board_counters.restype = ctypes.POINTER(_Counters)
    return lib


class CBoard(Board):
    """One board running the C core; its plant's state driven by the spec's plant."""

    impl = "c"

    def __init__(self, spec: BoardSpec, measure: Measure | None = None) -> None:
        super().__init__(spec, measure)
        self._x = spec.x0
        self.plant = spec.plant
        self.out: list[can.Message] = []
        self._lib = library()
        self._mem = ctypes.create_string_buffer(self._lib.thmas_board_size())
        # the callbacks live as long as the board (C keeps pointers to them)
        self._hw = _Hw(None, _SEND(self._send), _READ(self._read), _APPLY(self._apply),
                       _SAFE(lambda _ctx: None))  # fmt: skip
        if not self._lib.thmas_board_init(
            self._mem, spec.module, spec.n_modules, spec.id_offset, spec.watchdog,
            spec.heartbeat, spec.autostart, spec.fd, self._hw,
        ):  # fmt: skip
            raise ThmasError(f"C board {spec.module} of N = {spec.n_modules}: ids out of range")
        self._frame = _Frame()
        #: the bank of the rack it is in (:func:`_bank`)
        self.bank: CBoardBank | None = None

    # -- the hardware seam ----------------------------------------------------------------------
    def _send(
        self,
        _ctx: int,
        frame_id: int,
        data: "ctypes._Pointer[ctypes.c_uint8]",
        length: int,
        fd: bool,
    ) -> None:
        raw = ctypes.string_at(data, length)
        self.out.append(
            can.Message(
                arbitration_id=frame_id,
                data=raw,
                is_extended_id=False,
                is_fd=fd,
                bitrate_switch=fd,
            )
        )

    def _read(self, _ctx: int) -> float:
        return self.measured(self._x)

    def _apply(self, _ctx: int, applied: float, step: int) -> None:
        self._x = float(self.plant.step(self._x, applied, step))

    # -- the Board interface --------------------------------------------------------------------
    def _take(self) -> list[can.Message]:
        out, self.out = self.out, []
        return out

    def boot(self, now: float) -> list[can.Message]:
        self._lib.thmas_board_boot(self._mem, now)
        return self._take()

    def tick(self, now: float) -> list[can.Message]:
        self._lib.thmas_board_tick(self._mem, now)
        return self._take()

    def receive(self, msg: can.Message, now: float) -> list[can.Message]:
        """Hand one received frame to the core (its checks decide); what it sent back."""
        f = to_frame(msg, self._frame)
        self.last_rx = self._lib.thmas_board_rx(self._mem, ctypes.byref(f), now)
        return self._take()

    @classmethod
    def receive_all(
        cls, boards: Sequence[Board], msg: can.Message, now: float, sender: int
    ) -> list[tuple[Board, list[can.Message]]]:
        """Every board in one call into C (host/bank.c), not one ctypes call each."""
        return _bank(boards).receive(msg, now, sender)

    @property
    def x(self) -> float:
        return self._x

    @property
    def nmt(self) -> NmtState:
        return NmtState(self._lib.thmas_board_nmt(self._mem))

    @property
    def step_index(self) -> int:
        return int(self._lib.thmas_board_step(self._mem))

    @property
    def fault(self) -> FaultCode:
        return FaultCode(self._lib.thmas_board_fault(self._mem))

    @property
    def fed_at(self) -> float:
        at = ctypes.c_double()
        return at.value if self._lib.thmas_board_fed(self._mem, ctypes.byref(at)) else -math.inf

    @property
    def counters(self) -> BoardCounters:
        c = self._lib.thmas_board_counters(self._mem).contents
        rejected = {name: int(c.rejected[i]) for i, name in enumerate(REJECT_REASONS) if i}
        return BoardCounters(
            **{name: int(getattr(c, name)) for name in COUNTERS},
            rejected={name: n for name, n in rejected.items() if n},
        )


def socketcan_program() -> Path:
    """The standalone SocketCAN board program (``firmware_model/c/host/``), built on first use
    (under ASan + UBSan where the core is, ``tools/c_check``)."""
    flags = [f for f in CFLAGS if f not in ("-fPIC", "-shared")] + ["-D_DEFAULT_SOURCE"]
    flags += SANITIZE if sanitized() else []
    sources = [SOURCE / "host" / "thmas_board_socketcan.c", SOURCE / "thmas_board.c",
               SOURCE / "thmas.c"]  # fmt: skip
    return build(SOURCE / "build" / "thmas_board_socketcan", flags, sources,
                 HEADERS)  # fmt: skip


def socketcan_command(
    cfg: Config,
    plant: Plant,
    ids: list[int],
    *,
    iface: str | None = None,
    socket: int | None = None,
    rig: tuple[int, int] | None = None,
    sync: tuple[float, float] | None = None,
) -> list[str]:
    """The program and its arguments for boards ``ids`` (a contiguous range) of ``cfg``,
    driving ``plant`` (the resolved system's), on SocketCAN interface ``iface`` or on the
    inherited ``socket`` (a descriptor of SocketCAN's frame layout, such as one end of a rig's
    socket pair); ``rig``: the inherited descriptor of the gateway's
    :meth:`~thmas_hil.transport.evidence.RackProgress.in_file` and the gateway's process id
    (the boards keep time as a rig's, :mod:`firmware_model.rack`); ``sync``: in a rig, the
    gateway's period (0 in lockstep) and its pacer's spin (s; the boards spin for each SYNC
    when it is due, as the program's header says)."""
    if ids != list(range(ids[0], ids[-1] + 1)):
        raise ThmasError(f"--ids {ids}: the C board program takes a contiguous range, e.g. 1-4")
    mc = cfg.modules
    where = ["--iface", iface] if socket is None else ["--socket", str(socket)]
    args = [str(socketcan_program()), *where, "--n", str(cfg.system.N),
            "--ids", f"{ids[0]}-{ids[-1]}", "--x0", ",".join(map(repr, cfg.initial.x)),
            "--w", repr(plant.i_dc), "--scale", repr(plant.scale), "--i-ac", repr(plant.i_ac),
            "--omega", repr(plant.omega), "--ts", repr(plant.Ts), "--phase", repr(plant.phase),
            "--offset", str(cfg.can.id_offset), "--watchdog", repr(mc.watchdog),
            "--heartbeat", repr(mc.heartbeat)]  # fmt: skip
    if rig is not None:
        args += ["--progress", str(rig[0]), "--gateway", str(rig[1])]
    if sync is not None:
        args += ["--sync-period", repr(sync[0]), "--sync-spin", repr(sync[1])]
    return args + (["--autostart"] if mc.autostart else []) + (["--fd"] if cfg.can.fd else [])


def to_frame(msg: can.Message, f: _Frame) -> _Frame:
    """``msg`` as the core's ``thmas_frame_t`` (a length over 8 stays over 8: it is refused)."""
    f.id = msg.arbitration_id
    f.extended, f.remote = msg.is_extended_id, msg.is_remote_frame
    f.error, f.fd = msg.is_error_frame, msg.is_fd
    data = bytes(msg.data)[:8]
    f.len = len(msg.data) if len(msg.data) <= 8 else 9
    ctypes.memmove(f.data, data, len(data))
    return f


class CBoardBank:
    """The C boards of one rack: a received frame goes to all of them (but its sender) in one
    call into C; what each sent back, in board order."""

    def __init__(self, boards: Sequence[CBoard]) -> None:
        self.boards = list(boards)
        self._lib = library()
        n = len(self.boards)
        self._ptrs = (ctypes.c_void_p * n)(*(ctypes.addressof(b._mem) for b in self.boards))
        self._ids = (ctypes.c_uint16 * n)(*(b.module for b in self.boards))
        self._frame = _Frame()

    def receive(
        self, msg: can.Message, now: float, sender: int
    ) -> list[tuple[Board, list[can.Message]]]:
        f = to_frame(msg, self._frame)
        self._lib.thmas_bank_rx(
            self._ptrs, self._ids, len(self.boards), sender, ctypes.byref(f), now
        )
        return [(b, b._take()) for b in self.boards if b.out]


def _bank(boards: Sequence[Board]) -> CBoardBank:
    """The bank of these boards: made once, and kept by the boards themselves (it lives as
    long as they do)."""
    cboards = [b for b in boards if isinstance(b, CBoard)]
    assert len(cboards) == len(boards), "a bank holds C boards only"
    bank = cboards[0].bank if cboards else None
    if bank is None or bank.boards != cboards:
        bank = CBoardBank(cboards)
        for b in cboards:
            b.bank = bank
    return bank
