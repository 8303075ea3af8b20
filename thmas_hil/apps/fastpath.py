"""The gateway's frames in C where they are most of its step (``apps/c/thmas_gateway.c``,
through ctypes; ``gateway.impl: c``). In: a module's STATE of the step, every check of
:class:`~thmas_hil.protocol.rx.RxGuard` passed, its alive counter on by one or by a gap the
guard takes, from an operational module; a heartbeat saying operational from a module the
roster has operational; and (where its rejection would go unreported) a STATE of another step:
taken without a Python object per frame; every other frame comes back, in arrival order, to
:meth:`~thmas_hil.apps.listen.Listener.take`. Out: SYNC, REF and GAIN packed, sealed
and written in one call; a value outside the DBC or a frame the socket does not take at once
goes to :class:`~thmas_hil.apps.sender.Sender`'s Python path. The Python path stays the
reference, and C only ever does what it would have done (the differential tests prove the two
equal).

It uses the bus's socket itself, so it serves a bus with one in SocketCAN's frame layout:
python-can's ``socketcan`` (the kernel's filters) and the socket pair of boards in a process of
their own (:class:`~thmas_hil.transport.pairbus.PairBus`, its filters mirrored).
"""

import ctypes
import enum
import time
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import can
from can.interfaces.socketcan import SocketcanBus

from firmware_model.cboard import HEADERS as BOARD_HEADERS
from firmware_model.cboard import SOURCE as BOARD_SOURCE
from firmware_model.cboard import sanitized
from thmas_hil.algorithm.cleader import SOURCE as LEADER_SOURCE
from thmas_hil.apps.roster import Roster
from thmas_hil.native import CFLAGS, SANITIZE, build
from thmas_hil.protocol.bustime import RoundTrip
from thmas_hil.protocol.codec import Codec, RejectReason
from thmas_hil.protocol.frames import Frame, Gain, NmtState, Reference, State, Sync
from thmas_hil.protocol.rx import RxGuard, stale
from thmas_hil.transport.pairbus import PairBus, unpack

SOURCE = Path(__file__).parent / "c"
MODULES = 128
QUEUE = 256
RAW = 72
NONE = 0xFF
STALE_LOG = 64


class Why(enum.IntEnum):
    """Why a take returned (thmas_listen_why_t)."""

    DONE = 0
    ALL_LIVE = 1
    HAND_BACK = 2
    NOTHING = 3
    LIMIT = 4
    CLOSED = 5
    ERROR = 6


class _Stale(ctypes.Structure):
    _fields_ = [("can_id", ctypes.c_uint32), ("module", ctypes.c_uint16), ("k", ctypes.c_uint16),
                ("expected", ctypes.c_uint16), ("data", ctypes.c_uint8 * 8)]  # fmt: skip


class _Gateway(ctypes.Structure):
    _fields_ = [
        ("fd", ctypes.c_int),
        ("n_modules", ctypes.c_uint16),
        ("id_offset", ctypes.c_uint16),
        ("fd_network", ctypes.c_bool),
        ("filtered", ctypes.c_bool),
        ("keep", ctypes.c_uint8 * 256),
        ("x", ctypes.c_void_p),
        ("n_prev", ctypes.c_void_p),
        ("sync_limits", (ctypes.c_double * 2) * 3),
        ("ref_limits", (ctypes.c_double * 2) * 4),
        ("gain_limits", (ctypes.c_double * 2) * 5),
        ("last", ctypes.c_uint8 * MODULES),
        ("candidate", ctypes.c_uint8 * MODULES),
        ("operational", ctypes.c_bool * MODULES),
        ("stale_quiet", ctypes.c_bool),
        ("queue", (ctypes.c_uint8 * RAW) * QUEUE),
        ("size", ctypes.c_uint8 * QUEUE),
        ("head", ctypes.c_uint16),
        ("count", ctypes.c_uint16),
        ("malformed", ctypes.c_uint32),
        ("answered", ctypes.c_uint16 * MODULES),
        ("n_answered", ctypes.c_uint16),
        ("n_heartbeats", ctypes.c_uint16),
        ("n_stale", ctypes.c_uint16),
        ("alive_gaps", ctypes.c_uint32),
        ("back", ctypes.c_uint8 * RAW),
        ("back_size", ctypes.c_uint8),
        ("stale_total", ctypes.c_uint32),
        ("stale_log", _Stale * STALE_LOG),
    ]


_Set = ctypes.c_uint64 * 2


@cache
def library() -> ctypes.CDLL:
    """The gateway's C (its frames, its real-time step: :mod:`thmas_hil.apps.cloop`) as a
    shared library (built on first use, with the C leader, the board core's packing code and
    CRC; with ``THMAS_C_SANITIZE=1`` under ASan and UBSan, as ``tools/c_check``
    runs it)."""
    sources = [SOURCE / "thmas_gateway.c", SOURCE / "thmas_loop.c",
               LEADER_SOURCE / "thmas_leader.c", BOARD_SOURCE / "thmas_board.c",
               BOARD_SOURCE / "thmas.c"]  # fmt: skip
    headers = [SOURCE / "thmas_gateway.h", SOURCE / "thmas_loop.h",
               LEADER_SOURCE / "thmas_leader.h", *BOARD_HEADERS]  # fmt: skip
    flags = CFLAGS + (SANITIZE if sanitized() else [])
    name = "libthmas_gateway-asan.so" if sanitized() else "libthmas_gateway.so"
    lib = ctypes.CDLL(str(build(SOURCE / "build" / name, flags, sources, headers)))
    lib.thmas_gateway_sizeof.restype = ctypes.c_uint32
    gw = ctypes.POINTER(_Gateway)
    d = ctypes.c_double
    lib.thmas_gateway_init.restype = ctypes.c_bool
    lib.thmas_gateway_init.argtypes = [gw, ctypes.c_int, ctypes.c_uint16, ctypes.c_uint16,
                                       ctypes.c_bool]  # fmt: skip
    lib.thmas_gateway_take.restype = ctypes.c_int
    lib.thmas_gateway_take.argtypes = [gw, ctypes.c_uint16, _Set, _Set, d, ctypes.c_uint32]
    for name, values in (("sync", 3), ("ref", 4), ("gain", 5)):
        send = getattr(lib, f"thmas_send_{name}")
        send.restype = ctypes.c_int
        send.argtypes = [gw, *[d] * values]
    for name in ("thmas_state_pack", "thmas_state_unpack"):
        getattr(lib, name).argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t]
    assert lib.thmas_gateway_sizeof() == ctypes.sizeof(_Gateway), "thmas_gateway_t changed"
    return lib


@dataclass
class Taken:
    """What one take did: why it returned, the modules that answered in C (a frame each), the
    heartbeats it took, the STATEs of other steps it rejected, the frame handed back."""

    why: Why
    answered: list[int]
    heartbeats: int
    stale: int
    back: can.Message | None

    @property
    def frames(self) -> int:
        """Frames the take consumed: those taken in C and the one handed back."""
        return len(self.answered) + self.heartbeats + self.stale + (self.back is not None)


def _bits(modules: set[int]) -> "ctypes.Array[ctypes.c_uint64]":
    words = [0, 0]
    for m in modules:
        words[m // 64] |= 1 << (m % 64)
    return _Set(*words)


class FastPath:
    """The gateway's frames in C on one bus (see the module's docstring): :meth:`send` for
    the broadcaster's SYNC, REF and GAIN, :meth:`take` for the listener once :meth:`bind`
    gave it the guard and the roster it takes for."""

    def __init__(self, bus: PairBus | SocketcanBus, codec: Codec) -> None:
        sock = bus.sock if isinstance(bus, PairBus) else bus.socket
        self.bus = bus
        self.channel = bus.channel
        self._lib = library()
        self._g = _Gateway()
        self._p = ctypes.pointer(self._g)
        ok = self._lib.thmas_gateway_init(self._p, sock.fileno(), codec.n_modules,
                                          codec.id_offset, codec.is_fd(State))  # fmt: skip
        assert ok, f"N = {codec.n_modules} with id_offset {codec.id_offset}: no CANopen network"
        for name, cls, order in (("sync_limits", Sync, ("segment", "k", "active_mask")),
                                 ("ref_limits", Reference, ("x_l", "m", "sigma", "alive")),
                                 ("gain_limits", Gain, ("k_fb", "n_followers", "topology",
                                                        "quantised", "alive"))):  # fmt: skip
            limits = codec.limits(cls)
            for i, field in enumerate(order):
                getattr(self._g, name)[i][:] = limits[field]
        ids = bus._ids if isinstance(bus, PairBus) else None
        if ids is not None:
            self._g.filtered = True
            for i in ids:
                if i < 2048:
                    self._g.keep[i // 8] |= 1 << (i % 8)
        self._seen = self._nmt_seen = -1
        self._stale_seen = 0
        #: the other end of the socket pair is gone (the Python path takes over: it knows)
        self.closed = False
        #: a STATE packed and unpacked by this path's codec (the loop's floor in real time)
        raw, unpacked = ctypes.create_string_buffer(RAW), ctypes.create_string_buffer(64)
        self.round_trip = RoundTrip("in C", lambda: (
            self._lib.thmas_state_pack(raw, unpacked, RAW),
            self._lib.thmas_state_unpack(unpacked, raw, RAW),
        ))  # fmt: skip

    @classmethod
    def on(cls, bus: can.BusABC, codec: Codec, wanted: bool) -> "FastPath | None":
        """The fast path on ``bus`` when ``wanted`` (``gateway.impl: c``) and the bus has a
        socket of SocketCAN's frame layout; else ``None`` (the Python path alone)."""
        if wanted and isinstance(bus, PairBus | SocketcanBus):
            return cls(bus, codec)
        return None

    def bind(self, guard: RxGuard, roster: Roster) -> None:
        """The receive guard whose checks :meth:`take` makes and the roster it writes."""
        self.guard = guard
        self.roster = roster
        self._g.x = roster.x.ctypes.data
        self._g.n_prev = roster.n_prev.ctypes.data

    @property
    def queued(self) -> int:
        """Frames read from the socket that no take has had yet."""
        return int(self._g.count)

    def send(self, frame: Frame) -> bool:
        """``frame`` encoded and written in C, when it is a SYNC, REF or GAIN whose values
        the DBC takes and the socket takes it at once; ``False`` otherwise (nothing sent: the
        Python path sends it, retries, or refuses it with its reason)."""
        if isinstance(frame, Sync):
            sent = self._lib.thmas_send_sync(self._p, frame.segment, frame.k, frame.active_mask)
        elif isinstance(frame, Reference):
            sent = self._lib.thmas_send_ref(self._p, frame.x_l, frame.m, frame.sigma,
                                            frame.alive)  # fmt: skip
        elif isinstance(frame, Gain):
            sent = self._lib.thmas_send_gain(self._p, frame.k_fb, frame.n_followers,
                                             frame.topology, frame.quantised,
                                             frame.alive)  # fmt: skip
        else:
            return False
        return bool(sent == 0)

    def take(
        self, k_wire: int, waiting: set[int], want: set[int], timeout: float, limit: int,
        quiet: bool = False,
    ) -> Taken:  # fmt: skip
        """Frames of step ``k_wire`` until a reason to stop (:class:`Why`): what the Python
        path would have taken of them, taken; the first it would have to decide handed back.
        ``quiet``: the rejection of a STATE of another step would go unreported (C rejects
        it itself, :meth:`stale`)."""
        self.mirror()
        self._g.stale_quiet = quiet
        why = Why(self._lib.thmas_gateway_take(self._p, k_wire, _bits(waiting),
                                              _bits(want), timeout, limit))  # fmt: skip
        c = self._g
        answered = list(c.answered[: c.n_answered])
        self.took(answered, len(answered), c.n_heartbeats, c.alive_gaps)
        self.ended(why, c.malformed)
        back = self.back() if why == Why.HAND_BACK else None
        return Taken(why, answered, c.n_heartbeats, self.stale(), back)

    def mirror(self) -> None:
        """The guard's alive-counter tracking of STATE and the roster's NMT states, where the
        Python path changed them."""
        if self._seen != self.guard.version:
            alive, cand = self.guard.tracking(State)
            for m in range(1, self.roster.N + 1):
                self._g.last[m] = alive.get(m, NONE)
                self._g.candidate[m] = cand.get(m, NONE)
            self._seen = self.guard.version
        if self._nmt_seen != self.roster.nmt_version:
            for m in range(1, self.roster.N + 1):
                self._g.operational[m] = self.roster.nmt.get(m) == NmtState.OPERATIONAL
            self._nmt_seen = self.roster.nmt_version

    def took(self, modules: Iterable[int], count: int, heartbeats: int, gaps: int) -> None:
        """``count`` STATEs taken in C, of these modules (each at least once), skipping
        ``gaps`` alive counts, and ``heartbeats``: into the guard's tracking (each one's last
        alive counter), what it accepted and the answers."""
        if count:  # (a module C took and then forgot, back in Phi: the guard forgot it too)
            last = {m: self._g.last[m] for m in modules}
            self.guard.taken_states({m: a for m, a in last.items() if a != NONE}, count, gaps)
            self.roster.answers += count
        self.guard.accepted += heartbeats

    def stale(self) -> int:
        """The STATEs of other steps C took since the last look, rejected into the guard as
        its check rejects them (:meth:`RxGuard.rejected_elsewhere`); how many."""
        total = int(self._g.stale_total)
        n = (total - self._stale_seen) & 0xFFFFFFFF
        if n:
            log = self._g.stale_log
            last = [log[i % STALE_LOG] for i in range(total - min(n, STALE_LOG), total)]
            self.guard.rejected_elsewhere(RejectReason.STALE_STEP, n, [
                stale(e.can_id, bytes(e.data), e.module, e.k, e.expected) for e in last
            ])  # fmt: skip
            self._stale_seen = total
        return n

    def ended(self, why: int, malformed: int) -> None:
        """How a read in C ended: the other end gone, datagrams that were no frame."""
        if why == Why.CLOSED:
            self.closed = True
            if isinstance(self.bus, PairBus):
                self.bus.peer_gone = True
        if malformed and isinstance(self.bus, PairBus):
            self.bus.malformed += malformed

    def back(self) -> can.Message | None:
        """The frame the last take handed back."""
        c = self._g
        return unpack(bytes(c.back[: c.back_size]), time.time(), self.channel)
