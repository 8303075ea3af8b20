"""The gateway's real-time step in C (``apps/c/thmas_loop.c``, through ctypes): with
``gateway.impl: c`` in real time, a step that is not a period boundary runs the leader's step,
the wait for the period, REF / GAIN / SYNC and the answers in one call, the Python objects'
state mirrored in and out around it. Whatever is not the common case comes back to the Python
path at the point of the step where it arises (a frame to send with retries, a frame to
decide, a module lost or back; a boundary step is Python's whole), so the step is the one the
Python path would have run: tests/test_cloop.py proves them equal frame for frame.
"""

import ctypes
import time
from dataclasses import dataclass
from functools import cache

from thmas_hil.algorithm.cleader import CLeader, StepStruct
from thmas_hil.algorithm.leader import LeaderStep
from thmas_hil.apps.broadcast import Broadcaster
from thmas_hil.apps.clock import RealTime
from thmas_hil.apps.fastpath import FastPath, Why, library
from thmas_hil.apps.listen import Listener
from thmas_hil.apps.roster import Roster
from thmas_hil.apps.sender import BusCounters
from thmas_hil.protocol.frames import Frame, Gain, Reference, Sync

_i32, _f64, _u16, _u32 = ctypes.c_int32, ctypes.c_double, ctypes.c_uint16, ctypes.c_uint32
_MODULES = 128


class _Plan(ctypes.Structure):
    _fields_ = [("kind", _i32), ("v", _f64 * 5)]


class _Loop(ctypes.Structure):
    _fields_ = [
        ("io", ctypes.c_void_p), ("leader", ctypes.c_void_p), ("n", _i32), ("m_steps", _i32),
        ("period", _f64), ("spin", _f64), ("n_followers", _f64), ("topology", _f64),
        ("quantised", _f64), ("lost_after", _i32), ("rejoin_after", _i32),
        ("rejoin_grace", _f64), ("t0", _f64), ("k", ctypes.c_int64), ("overruns", _u32),
        ("have_ref", ctypes.c_bool), ("have_gain", ctypes.c_bool), ("ref_x", _f64),
        ("gain_k_fb", _f64), ("ref_sigma", _i32), ("ref_alive", _i32), ("gain_alive", _i32),
        ("alive", ctypes.c_void_p), ("misses", ctypes.c_void_p), ("streak", ctypes.c_void_p),
        ("st", StepStruct), ("late", _f64), ("t_leader", _f64), ("began", _f64),
        ("sent_at", _f64), ("heard", _f64), ("plan", _Plan * (2 + (_MODULES + 39) // 40)),
        ("n_plan", _u16), ("sent", _u16), ("syncs", _u32), ("rx_frames", _u32),
        ("malformed", _u32), ("taken", _u16 * (2 * _MODULES)), ("n_taken", _u16),
        ("answered", ctypes.c_uint64 * 2), ("waiting", ctypes.c_uint64 * 2),
        ("lost", ctypes.c_uint64 * 2), ("deadline", _f64), ("grace", ctypes.c_bool),
        ("overdue", _i32), ("io_end", ctypes.c_int),
    ]  # fmt: skip


#: thmas_step_why_t
DONE, PYTHON, SEND, BACK, ALIVE = range(5)
_PLAN_REF, _PLAN_GAIN = 1, 2


@cache
def _lib() -> ctypes.CDLL:
    lib = library()
    lib.thmas_loop_sizeof.restype = _u32
    lib.thmas_loop_now.restype = _f64
    for name in ("thmas_loop_step", "thmas_loop_collect"):
        getattr(lib, name).restype = ctypes.c_int
        getattr(lib, name).argtypes = [ctypes.POINTER(_Loop)]
    lib.thmas_loop_answer.argtypes = [ctypes.POINTER(_Loop), _u16]
    assert lib.thmas_loop_sizeof() == ctypes.sizeof(_Loop), "thmas_loop_t changed"
    return lib


def _modules(words: "ctypes.Array[ctypes.c_uint64]") -> set[int]:
    out = set()
    for w in range(2):
        bits = int(words[w])
        while bits:
            low = bits & -bits
            out.add(64 * w + low.bit_length() - 1)
            bits ^= low
    return out


@dataclass
class Ran:
    """How far a step got before its hand-off: the leader's step and its active set, how late
    it began, its times (the leader's step (s), then when its frames began, had gone and its
    answers were in, on ``perf_counter``'s clock), who answered, and whether the liveness took
    the answers."""

    st: LeaderStep
    #: the active set q(k), module ids
    active: tuple[int, ...]
    late: float
    times: tuple[float, float, float, float]
    answered: set[int]
    alive_updated: bool


class CLoop:
    """The real-time step in C for one gateway (see the module's docstring)."""

    def __init__(
        self, fast: FastPath, leader: CLeader, clock: RealTime, out: Broadcaster, roster: Roster,
        listener: Listener, counters: BusCounters, rejoin_grace: float,
    ) -> None:  # fmt: skip
        self._lib = _lib()
        self.fast, self.leader, self.clock, self.out = fast, leader, clock, out
        self.roster, self.listener, self.counters = roster, listener, counters
        live = roster.liveness
        c = self._c = _Loop()
        self._p = ctypes.pointer(c)
        c.io = ctypes.addressof(fast._g)
        c.leader = ctypes.addressof(leader.struct)
        c.n, c.m_steps = roster.N, roster.M
        c.period, c.spin = clock.pacer.period, clock.pacer.spin
        c.n_followers, c.topology, c.quantised = out.N, out.topology, float(out.quantised)
        c.lost_after, c.rejoin_after = live.lost_after, live.rejoin_after
        c.rejoin_grace = rejoin_grace
        c.alive = live.flags.buffer_info()[0]
        c.misses = live.misses.buffer_info()[0]
        c.streak = live.streak.buffer_info()[0]
        self._liveness = live  # (its arrays are C's: kept alive here)
        #: steps C began, and those it ran whole (nothing came back to the Python path)
        self.began = 0
        self.whole = 0
        self._c_sent: int | None = None  # (this step's frames C sent, when Python sent some)

    def step(self, k: int) -> Ran | None:
        """Step k in C as far as the common case goes, the rest the Python path's; ``None``
        when it is not C's to begin (a period boundary, or the socket pair is gone)."""
        c = self._c
        if k % c.m_steps == 0 or self.fast.closed:
            return None
        pacer = self.clock.pacer
        assert pacer.k == k, f"the pacer is at {pacer.k}, the step at {k}"
        pacer.tidy(time.perf_counter())
        c.k, c.t0, c.overruns = k, pacer.t0, pacer.overruns
        ref, gain, c.ref_alive, c.gain_alive = self.out.state()
        c.have_ref, c.have_gain = ref is not None, gain is not None
        if ref is not None:
            c.ref_x, c.ref_sigma = ref
        if gain is not None:
            c.gain_k_fb = gain
        self.fast.mirror()
        self._c_sent = None
        whole = True
        self.began += 1
        try:
            why = self._lib.thmas_loop_step(self._p)
            st = self.leader.result(c.st, k)
            # (said where the Python path says it: before anything of the step is taken)
            self.roster.say_schedule(not self.leader.available, st.clipped, st.ctx.sigma, st.sigma)
            while True:
                self.fast.taken(list(c.taken[: c.n_taken]))
                if why == SEND:
                    self._send_rest()
                elif why == BACK:
                    self._take_back(k)
                else:
                    break
                whole = False
                self.fast.mirror()
                why = self._lib.thmas_loop_collect(self._p)
        finally:  # (a halt on a frame taken in Python ends the step: what C did is counted)
            pacer.t0, pacer.overruns, pacer.k = c.t0, c.overruns, k + 1
            self.out.restore((c.ref_x, c.ref_sigma) if c.have_ref else None,
                             c.gain_k_fb if c.have_gain else None, c.ref_alive,
                             c.gain_alive)  # fmt: skip
            self.counters.rx_frames += c.rx_frames
            self.counters.tx_frames += c.n_plan if self._c_sent is None else self._c_sent
            self.out.syncs += c.syncs
            self.out.sync_sent_at = c.sent_at
            self.fast.ended(c.io_end, c.malformed)
        if c.waiting[0] or c.waiting[1]:
            self.counters.late_steps += 1
        self.whole += whole and why == DONE
        answered = _modules(c.answered)
        active = tuple(i + 1 for i in st.active.tolist())
        times = (c.t_leader, c.began, c.sent_at, c.heard)
        return Ran(st, active, c.late, times, answered, why == DONE)

    def _send_rest(self) -> None:
        """The frames of the plan C's send did not get out, by the Python path's sender."""
        c, out = self._c, self.out
        self._c_sent = c.sent
        for p in c.plan[c.sent : c.n_plan]:
            v = p.v
            frame: Frame
            if p.kind == _PLAN_REF:
                frame = Reference(v[0], int(v[1]), int(v[2]), int(v[3]))
            elif p.kind == _PLAN_GAIN:
                frame = Gain(v[0], out.N, out.topology, out.quantised, int(v[4]))
            else:
                frame = Sync(int(v[0]), int(v[1]), int(v[2]))
            ok = out.sender.send(frame)
            if isinstance(frame, Sync):
                out.syncs += ok

    def _take_back(self, k: int) -> None:
        """The frame the C take handed back (if any), taken by the Python path's listener."""
        c = self._c
        if c.io_end == Why.LIMIT:  # (only STATEs taken to account for)
            return
        msg = self.fast.back() if c.io_end != Why.ERROR else self.listener.bus.recv(timeout=0.0)
        if msg is None:
            return
        module = self.listener.take(msg, k)
        if module is not None:
            self._lib.thmas_loop_answer(self._p, module)
