"""The gateway's real-time steps in C (``apps/c/thmas_loop.c``, through ctypes): with
``gateway.impl: c`` in real time, one call runs a stretch of steps, past each period
boundary whose decision was taken ahead (by the reader, the thread that delivers the steps: in
real time a boundary is decided a few steps before it, on both paths): for each the leader's
step, the wait for the period, REF / GAIN / SYNC and the answers, and its record into a ring
(the hand-off) that :class:`Handed` turns into telemetry, on that thread, while C goes on. The
Python objects' state is mirrored in and out around the stretch. Whatever is not the common
case comes back to the Python path at the point of the step where it arises (a frame to send
with retries, a frame to decide), so each step is the one the Python path would have run; a
module lost or back is C's (the liveness, the leader's followers, the alive tracking), its
events said after the stretch in the order of the steps: tests/test_cloop.py proves them
equal frame for frame.
"""

import ctypes
import os
import queue
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import cache

import numpy as np

from thmas_hil.algorithm.cleader import CLeader, DecisionStruct, StepStruct, fill_decision
from thmas_hil.algorithm.leader import Decision, LeaderStep
from thmas_hil.apps.broadcast import Broadcaster
from thmas_hil.apps.clock import RealTime
from thmas_hil.apps.fastpath import FastPath, Why, library
from thmas_hil.apps.listen import Listener
from thmas_hil.apps.roster import Roster
from thmas_hil.apps.sender import BusCounters
from thmas_hil.link.messages import StepTelemetry
from thmas_hil.protocol.codec import RejectReason
from thmas_hil.protocol.frames import Frame, Gain, Reference, Sync

_i32, _f64, _u16, _u32 = ctypes.c_int32, ctypes.c_double, ctypes.c_uint16, ctypes.c_uint32
_MODULES = 128


class _Plan(ctypes.Structure):
    _fields_ = [("kind", _i32), ("v", _f64 * 5)]


class _Record(ctypes.Structure):
    _fields_ = [
        ("k", ctypes.c_int64), ("late", _f64), ("t_leader", _f64), ("began", _f64),
        ("sent_at", _f64), ("heard", _f64), ("handed", _f64), ("wall", _f64),
        ("x_leader_heard", _f64), ("sigma", _i32), ("ctx_sigma", _i32), ("rx_frames", _u32),
        ("tx_frames", _u32), ("syncs", _u32), ("malformed", _u32), ("overruns", _u32),
        ("stale", _u32), ("clipped", ctypes.c_uint8), ("late_step", ctypes.c_uint8),
        ("n_active", _u16),
        ("active", ctypes.c_uint8 * _MODULES), ("answered", ctypes.c_uint64 * 2),
        ("alive", ctypes.c_uint64 * 2), ("x", _f64 * _MODULES),
        ("n_prev", ctypes.c_int8 * _MODULES), ("stretch", ctypes.c_uint64),
    ]  # fmt: skip


#: records the hand-off holds (THMAS_RING_RECORDS)
RECORDS = 4096


class _Said(ctypes.Structure):
    _fields_ = [("k", ctypes.c_int64), ("ctx_sigma", _i32), ("sigma", _i32),
                ("clipped", ctypes.c_bool), ("nobody", ctypes.c_bool)]  # fmt: skip


#: what a stretch says to Roster.say_schedule at most (THMAS_SAID)
SAID = 64


class _Changed(ctypes.Structure):
    _fields_ = [("k", ctypes.c_int64), ("lost", ctypes.c_uint64 * 2),
                ("back", ctypes.c_uint64 * 2)]  # fmt: skip


#: the modules lost or back a stretch logs at most (THMAS_CHANGED)
CHANGED = 64


class _Ring(ctypes.Structure):
    _fields_ = [("head", _u32), ("tail", _u32), ("dropped", _u32), ("records", _Record * RECORDS)]


class _Loop(ctypes.Structure):
    _fields_ = [
        ("io", ctypes.c_void_p), ("leader", ctypes.c_void_p), ("n", _i32), ("m_steps", _i32),
        ("period", _f64), ("spin", _f64), ("guard", _f64), ("n_followers", _f64),
        ("topology", _f64), ("quantised", _f64), ("lost_after", _i32), ("rejoin_after", _i32),
        ("rejoin_grace", _f64), ("t0", _f64), ("k", ctypes.c_int64), ("overruns", _u32),
        ("have_ref", ctypes.c_bool), ("have_gain", ctypes.c_bool), ("ref_x", _f64),
        ("gain_k_fb", _f64), ("ref_sigma", _i32), ("ref_alive", _i32), ("gain_alive", _i32),
        ("stale_counted", ctypes.c_bool), ("decision", DecisionStruct),
        ("has_decision", ctypes.c_bool),
        ("ahead", DecisionStruct), ("ahead_has", ctypes.c_bool), ("ahead_k", ctypes.c_int64),
        ("back", _i32), ("stretch", _u32),
        ("alive", ctypes.c_void_p), ("misses", ctypes.c_void_p), ("streak", ctypes.c_void_p),
        ("st", StepStruct), ("late", _f64), ("t_leader", _f64), ("began", _f64),
        ("sent_at", _f64), ("heard", _f64), ("plan", _Plan * (2 + (_MODULES + 39) // 40)),
        ("n_plan", _u16), ("sent", _u16), ("syncs", _u32), ("rx_frames", _u32),
        ("malformed", _u32), ("stale", _u32), ("taken", _u16 * (2 * _MODULES)), ("n_taken", _u16),
        ("n_heartbeats", _u32), ("n_gaps", _u32),
        ("answered", ctypes.c_uint64 * 2), ("waiting", ctypes.c_uint64 * 2),
        ("lost", ctypes.c_uint64 * 2), ("deadline", _f64), ("grace", ctypes.c_bool),
        ("overdue", _i32), ("io_end", ctypes.c_int), ("done", _u32), ("accepted", _u32),
        ("heartbeats", _u32), ("gaps", _u32), ("rx", _u32), ("tx", _u32), ("syncs_done", _u32),
        ("malformed_done", _u32), ("late_steps", _u32),
        ("touched", ctypes.c_uint64 * 2),
        ("said", _Said * SAID), ("n_said", _u32), ("last_clipped", ctypes.c_bool),
        ("last_nobody", ctypes.c_bool), ("nobody", ctypes.c_bool),
        ("changed", _Changed * CHANGED), ("n_changed", _u32),
        ("alive_bits", ctypes.c_uint64 * 2),
    ]  # fmt: skip


#: thmas_step_why_t
DONE, SEND, BACK, ALIVE, PAUSE = range(5)
#: what a step that came back part-way was back for (:attr:`CLoop.ended`)
_CAME_BACK = {SEND: "a frame the socket did not take", BACK: "a frame or error for Python",
              ALIVE: "a module lost or back, the stretch's log full"}  # fmt: skip
_PLAN_REF, _PLAN_GAIN = 1, 2


@cache
def _lib() -> ctypes.CDLL:
    lib = library()
    lib.thmas_loop_sizeof.restype = _u32
    lib.thmas_loop_now.restype = _f64
    for name in ("thmas_loop_step", "thmas_loop_collect"):
        getattr(lib, name).restype = ctypes.c_int
        getattr(lib, name).argtypes = [ctypes.POINTER(_Loop)]
    lib.thmas_loop_run.restype = ctypes.c_int
    lib.thmas_loop_run.argtypes = [ctypes.POINTER(_Loop), ctypes.POINTER(_Ring), _u32]
    lib.thmas_ring_release.argtypes = [ctypes.POINTER(_Ring), _u32]
    lib.thmas_ring_head.restype = _u32
    lib.thmas_ring_head.argtypes = [ctypes.POINTER(_Ring)]
    lib.thmas_loop_offer.argtypes = [ctypes.POINTER(_Loop), ctypes.c_int64,
                                     ctypes.POINTER(DecisionStruct)]  # fmt: skip
    lib.thmas_loop_back.argtypes = [ctypes.POINTER(_Loop)]
    lib.thmas_loop_answer.argtypes = [ctypes.POINTER(_Loop), _u16]
    assert lib.thmas_loop_sizeof() == ctypes.sizeof(_Loop), "thmas_loop_t changed"
    return lib


def _modules(words: "Sequence[int] | ctypes.Array[ctypes.c_uint64]") -> set[int]:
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


#: a step handed off: its telemetry, how late it began, its loop time and phases (s)
Delivered = tuple[StepTelemetry, float, float, tuple[float, ...]]


class Handed:
    """Steps done in C, as their records in the hand-off hold them (``count`` from ``start``),
    with what their telemetry takes that stayed as it was while they ran: the counters before
    the first (and the guard's rejections) and the period."""

    def __init__(
        self, loop: "CLoop", start: int, count: int, counters: dict[str, int], period: float,
        stretch: int = 0,
    ) -> None:  # fmt: skip
        self.loop, self.start, self.count = loop, start, count
        self.counters, self.period = counters, period
        #: the stretch they are of (the C loop's count of its calls)
        self.stretch = stretch
        #: the counters before the step after these (once they are delivered)
        self.after = counters

    def then(self, count: int) -> "Handed":
        """The ``count`` steps handed off after these (delivered first), in the same stretch."""
        start = (self.start + self.count) & 0xFFFFFFFF
        return Handed(self.loop, start, count, self.after, self.period, self.stretch)

    def __iter__(self) -> Iterator["Delivered"]:
        """Each step's telemetry (Gateway._telemetry's), how late it began, its loop time and
        phases (leader, send, collect, hand-off). The records are copied out and given back to
        the ring first; the telemetry is made for all of them at once."""
        loop, n, M = self.loop, self.loop.N, self.loop.M
        r = loop.records[(self.start + np.arange(self.count)) % RECORDS]  # (a copy)
        loop.release(self.count)
        answered = np.unpackbits(r["answered"].view(np.uint8), bitorder="little", axis=1)
        x = np.where(answered[:, 1 : n + 1] == 1, r["x"][:, :n], np.nan)
        n_prev = r["n_prev"][:, :n]
        began, late, handed = r["began"], r["late"], r["handed"]
        loop_s = handed - began
        phases = np.stack([r["t_leader"], r["sent_at"] - began, r["heard"] - r["sent_at"],
                           handed - r["heard"]], axis=1).tolist()  # fmt: skip
        # the counters each step's telemetry has: its frames and wait taken, then (as
        # Gateway._timed, after its telemetry) how late it began, its timing gauges
        c0 = self.counters
        rx = (c0["rx_frames"] + np.cumsum(r["rx_frames"], dtype=np.int64)).tolist()
        stale = np.cumsum(r["stale"], dtype=np.int64)  # (rejected in C: Gateway._on_reject's)
        stales, rejected = (c0["stale_states"] + stale).tolist(), (c0["rejected"] + stale).tolist()
        tx = (c0["tx_frames"] + np.cumsum(r["tx_frames"], dtype=np.int64)).tolist()
        starts = np.concatenate([[0], np.cumsum(late > self.period)[:-1]])
        lates = (c0["late_steps"] + np.cumsum(r["late_step"], dtype=np.int64) + starts).tolist()
        before = np.arange(self.count) - 1  # (the gauges are the step before's)
        over = np.where(before < 0, c0["overruns"], r["overruns"][before]).tolist()
        loop_us = np.where(before < 0, c0["loop_us"], np.round(loop_s * 1e6)[before]).tolist()
        start_us = np.where(before < 0, c0["start_error_us"], np.round(late * 1e6)[before])
        ks, sigmas = r["k"].tolist(), r["sigma"].tolist()
        words = r["alive"].tolist()  # (the modules alive after each step: a tuple per change)
        alive = {w: tuple(sorted(_modules(w))) for w in set(map(tuple, words))}
        if self.count:
            self.after = c0 | {
                "rx_frames": rx[-1], "tx_frames": tx[-1], "stale_states": stales[-1],
                "rejected": rejected[-1], "late_steps": lates[-1] + int(late[-1] > self.period),
                "overruns": int(r["overruns"][-1]),
                "loop_us": int(np.round(loop_s[-1] * 1e6)),
                "start_error_us": int(np.round(late[-1] * 1e6)),
            }  # fmt: skip
        for j, (k, xj, wall) in enumerate(zip(ks, x, r["wall"].tolist(), strict=True)):
            active = r["active"][j, : r["n_active"][j]] + 1
            counters = c0 | {"rx_frames": rx[j], "tx_frames": tx[j], "stale_states": stales[j],
                             "rejected": rejected[j], "late_steps": lates[j],
                             "overruns": over[j], "loop_us": int(loop_us[j]),
                             "start_error_us": int(start_us[j])}  # fmt: skip
            yield StepTelemetry(
                k=k, m=k // M, sigma=sigmas[j], x_leader=float(r["x_leader_heard"][j]), x=xj,
                n_prev=n_prev[j], active=tuple(active.tolist()), alive=alive[tuple(words[j])],
                wall=wall, counters=counters,
            ), float(late[j]), float(loop_s[j]), tuple(phases[j])  # fmt: skip


@dataclass
class Stretch:
    """What one call of the C loop left to the Python path: the step that came back to it
    (``None``: none did), and the step that is next."""

    ran: Ran | None
    k: int


Say = Callable[[int, bool, bool, int, int], None]
Changed = Callable[[int, list[int], list[int]], None]
Hand = Callable[[Iterable[Delivered]], object]


#: the reader looks at what may call the loop back (``look``) at least this often (s)
LOOK = 0.05
#: the reader looks at the ring of a stretch in progress at least this often (s)
FOLLOW = 1e-3


class Reader:
    """The hand-off's reader in a run: a thread of its own that delivers the steps handed off
    (``deliver``: telemetry to the hooks, the timing report, the decisions taken ahead) in
    their order while the loop goes on, and calls ``look`` after each stretch delivered and
    every :data:`LOOK` s (whether the loop must come back: a stop, the supervisor's watch).
    It gives the GIL back after each step, so the loop's thread never waits long for it; what
    ``deliver`` or ``look`` raises ends the run (:meth:`check`, on the loop's thread). With a
    ``priority``, its thread is SCHED_FIFO at it (when permitted; :attr:`note` says), so that
    the host's ordinary load does not make it fall behind the loop. ``tidy`` runs after each
    stretch delivered (the collection the loop's thread no longer has slack for:
    RealtimeThread.housekeeping)."""

    def __init__(
        self, deliver: Callable[[Iterable[Delivered]], object], priority: int | None = None,
        tidy: Callable[[], None] = lambda: None, look: Callable[[], None] = lambda: None,
    ) -> None:  # fmt: skip
        self._deliver = deliver
        self._tidy = tidy
        self._look = look
        self._queue: queue.SimpleQueue[Iterable[Delivered] | Handed | int | None] = (
            queue.SimpleQueue()
        )
        self.error: BaseException | None = None
        #: what became of the priority, one line (None: none asked for)
        self.note: str | None = None
        self._priority = priority
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name="thmas-handoff", daemon=True)
        self._thread.start()
        self._ready.wait()

    def put(self, steps: Iterable[Delivered]) -> None:
        """Steps to deliver, after those put before."""
        self._queue.put(steps)

    def follow(self, stretch: Handed) -> None:
        """A stretch in C begins (``stretch``: none of its steps yet): its steps are
        delivered as they are handed off, until :meth:`ended`."""
        self._queue.put(stretch)

    def ended(self, head: int) -> None:
        """The stretch followed is over: its steps are those handed off before ``head``."""
        self._queue.put(head)

    def check(self) -> None:
        """Raise what the reader's thread raised, if it did."""
        if self.error is not None:
            raise self.error

    def close(self) -> None:
        """Every step put delivered (unless the reader failed), the thread ended."""
        self._queue.put(None)
        self._thread.join()

    def _main(self) -> None:
        if self._priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._priority))
                self.note = f"hand-off reader thread at SCHED_FIFO priority {self._priority}"
            except OSError as e:
                self.note = (f"hand-off reader: SCHED_FIFO priority {self._priority} not "
                             f"permitted ({e.strerror}): it runs at normal priority")  # fmt: skip
        self._ready.set()
        while True:
            try:
                item = self._queue.get(timeout=LOOK)
            except queue.Empty:
                item = ()
            if item is None:
                break
            if self.error is not None or isinstance(item, int):
                continue
            try:
                if not isinstance(item, Handed):
                    self._deliver(_yielding(item))
                elif not self._follow(item):
                    break
                self._tidy()
                self._look()
            except BaseException as e:  # (raised on the loop's thread by check)
                self.error = e
                if isinstance(item, Handed):  # (the stretch followed: its loop comes back)
                    item.loop.call_back()

    def _follow(self, stretch: Handed) -> bool:
        """The steps of a stretch, delivered as C hands them off (the ring looked at every
        period, at most every :data:`FOLLOW` s), until the stretch has ended and all of its
        are (False: the reader was closed instead)."""
        loop, period = stretch.loop, stretch.period
        done, end, looked = stretch, None, time.monotonic()
        while True:
            pos = (done.start + done.count) & 0xFFFFFFFF
            n = ((loop.head if end is None else end) - pos) & 0xFFFFFFFF
            if n and end is None:  # (not into the next stretch, which may have begun)
                other = loop.records["stretch"][(pos + np.arange(n)) % RECORDS] != done.stretch
                n = int(np.argmax(other)) if other.any() else n
            if n:
                done = done.then(n)
                self._deliver(_yielding(done))
            elif end is not None:
                return True
            if end is None:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    pass
                else:  # (a stretch's end comes before anything else, or the close)
                    if item is None:
                        return False
                    assert isinstance(item, int), item
                    end = item
                    continue  # (what was handed off before it, first)
            if time.monotonic() - looked > LOOK:
                self._look()
                looked = time.monotonic()
            time.sleep(min(period, FOLLOW))


class Wakeup:
    """Signals (Ctrl-C, SIGTERM) while the loop's thread is in C: CPython runs their handlers
    on the main thread only, once it is back in Python, so each signal also writes a byte to a
    pipe (:func:`signal.set_wakeup_fd`) that :meth:`rang` reads for the reader, which calls
    the loop back. Only on the main thread (elsewhere the main thread takes the signals and
    the run's ``stop()`` says so), and only ``needed`` (a loop in C)."""

    def __init__(self, needed: bool) -> None:
        self.needed = needed

    def __enter__(self) -> "Wakeup":
        self._fds: tuple[int, int] | None = None
        if self.needed and threading.current_thread() is threading.main_thread():
            self._fds = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
            self._old = signal.set_wakeup_fd(self._fds[1], warn_on_full_buffer=False)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fds is not None:
            signal.set_wakeup_fd(self._old)
            for fd in self._fds:
                os.close(fd)

    def rang(self) -> bool:
        """Whether a signal came since the last look."""
        if self._fds is None:
            return False
        try:
            return bool(os.read(self._fds[0], 512))
        except BlockingIOError:
            return False


def _yielding(steps: Iterable[Delivered]) -> Iterator[Delivered]:
    for s in steps:
        yield s
        time.sleep(0)  # (the GIL back to the loop's thread, if it waits)


class CLoop:
    """The real-time steps in C for one gateway (see the module's docstring)."""

    def __init__(
        self, fast: FastPath, leader: CLeader, clock: RealTime, out: Broadcaster, roster: Roster,
        listener: Listener, counters: BusCounters, rejoin_grace: float,
    ) -> None:  # fmt: skip
        self._lib = _lib()
        self.fast, self.leader, self.clock, self.out = fast, leader, clock, out
        self.roster, self.listener, self.counters = roster, listener, counters
        self.N, self.M = roster.N, roster.M
        live = roster.liveness
        c = self._c = _Loop()
        self._p = ctypes.pointer(c)
        c.io = ctypes.addressof(fast._g)
        c.leader = ctypes.addressof(leader.struct)
        c.n, c.m_steps = roster.N, roster.M
        c.period, c.spin, c.guard = clock.pacer.period, clock.pacer.spin, clock.guard
        c.n_followers, c.topology, c.quantised = out.N, out.topology, float(out.quantised)
        c.lost_after, c.rejoin_after = live.lost_after, live.rejoin_after
        c.rejoin_grace = rejoin_grace
        c.alive = live.flags.buffer_info()[0]
        c.misses = live.misses.buffer_info()[0]
        c.streak = live.streak.buffer_info()[0]
        self._liveness = live  # (its arrays are C's: kept alive here)
        c.ahead_k = -1
        self._offered = DecisionStruct()
        self._ring = _Ring()
        self._pr = ctypes.pointer(self._ring)
        #: the hand-off's records, as numpy sees them (read by :class:`Handed`; the layout is
        #: the Structure's, not the PEP 3118 format ctypes gives for it, which numpy warns of)
        self.records = np.frombuffer(self._ring.records, dtype=np.dtype(_Record))
        #: steps C began, those it ran whole (nothing came back to the Python path), and the
        #: calls into C (each a stretch; a run that never comes back to Python makes one)
        self.began = 0
        self.whole = 0
        self.stretches = 0
        #: why each stretch ended: at a boundary (not decided in time, or with NMT actions),
        #: called back, or a step that came back part-way (why, and the frame handed back)
        self.ended: Counter[str] = Counter()
        self._c_sent: int | None = None  # (this step's frames C sent, when Python sent some)
        self._changes_said = 0  # (the modules lost or back C logged, said so far)

    @property
    def dropped(self) -> int:
        """Steps whose record found no room in the hand-off (its reader fell behind)."""
        return int(self._ring.dropped)

    @property
    def head(self) -> int:
        """How many records the loop has handed off (modulo 2**32; read with acquire order,
        so that the records before it are whole)."""
        return int(self._lib.thmas_ring_head(self._pr))

    def release(self, n: int) -> None:
        """The reader is done with the oldest ``n`` records."""
        self._lib.thmas_ring_release(self._pr, n)

    def offer(self, k: int, decision: Decision | None) -> None:
        """The decision of boundary k, taken ahead on a thread other than the loop's (the
        reader's): the stretch in progress runs on past k with it."""
        d = None
        if decision is not None:
            fill_decision(self._offered, decision)
            d = ctypes.pointer(self._offered)
        self._lib.thmas_loop_offer(self._p, k, d)

    def call_back(self) -> None:
        """From a thread other than the loop's: the stretch comes back before its next step
        (to stop, or for the supervisor's watch)."""
        self._lib.thmas_loop_back(self._p)

    def _decide(self, decision: Decision | None) -> None:
        self._c.has_decision = decision is not None
        if decision is not None:
            fill_decision(self._c.decision, decision)

    def run(
        self, k: int, decision: Decision | None, steps: int, say: Say, changed: Changed,
        hand: Hand, reader: "Reader | None" = None,
    ) -> Stretch:  # fmt: skip
        """Steps from k on in C, at most ``steps`` and not past a period boundary whose
        decision was not offered (:meth:`offer`) nor once called back (:meth:`call_back`),
        ``decision`` the higher layer's when k = mM; ``say(k, nobody, clipped, sigma,
        scheduled)`` (Roster.say_schedule) for each step C began, where the Python path says
        it, and ``changed(k, lost, back)`` (Gateway._changed) after each step's answers that
        C found a module lost or back in, in their order; the steps done in C to ``hand``
        (one :class:`Handed`, if any), before the step that came back is finished; or, with a
        ``reader``, to it as they are handed off (:meth:`Reader.follow`: a stretch may be
        longer than the ring)."""
        c, out = self._c, self.out
        pacer = self.clock.pacer
        assert pacer.k == k, f"the pacer is at {pacer.k}, the step at {k}"
        pacer.tidy(time.perf_counter())
        c.k, c.t0, c.overruns = k, pacer.t0, pacer.overruns
        self._decide(decision)
        ref, gain, c.ref_alive, c.gain_alive = out.state()
        c.have_ref, c.have_gain = ref is not None, gain is not None
        if ref is not None:
            c.ref_x, c.ref_sigma = ref
        if gain is not None:
            c.gain_k_fb = gain
        self.fast.mirror()
        self._stale_counted()
        self._c_sent = None
        base = self.counters.as_dict() | {"rejected": self.listener.guard.rejected}
        start, c.done = self._ring.head, 0
        why, ran = PAUSE, None
        following = reader is not None  # (until the reader is told where the stretch ended)
        if reader is not None:
            stretch = (c.stretch + 1) & 0xFFFFFFFF  # (the one it begins)
            reader.follow(Handed(self, start, 0, base, c.period, stretch))
        self._changes_said = 0  # (C's log of them begins again)
        try:
            why = self._lib.thmas_loop_run(self._p, self._pr, steps)
            if reader is not None:  # (before the step in progress: delivered even if it halts)
                reader.ended(self.head)
                following = False
            done = int(c.done)
            self.began += done + (why != PAUSE)
            self.stretches += 1
            self.whole += done
            count = (self._ring.head - start) & 0xFFFFFFFF
            if count < done:  # (the reader fell behind: said in the verdict)
                self.counters.handoff_dropped = self.dropped
            self._said(say, changed, c.said[: c.n_said])
            self.counters.late_steps += c.late_steps  # (Gateway._timed's, of the steps C did)
            if count:
                last = self.records[(start + count - 1) % RECORDS]
                self.counters.loop_us = round((last["handed"] - last["began"]) * 1e6)
                self.counters.start_error_us = round(float(last["late"]) * 1e6)
            if count and reader is None:  # (likewise)
                hand(Handed(self, start, count, base, c.period))
            if why != PAUSE:
                self.ended[_CAME_BACK[why]] += 1
                ran = self._finish(k + done, why, say, changed)
            else:
                self.ended["boundary" if (k + done) % self.M == 0 else "paused"] += 1
        finally:  # (a halt on a frame taken in Python ends the step: what C did is counted)
            if following and reader is not None:
                reader.ended(self.head)
            done = int(c.done)
            now = why != PAUSE  # (the step in progress: its own counts)
            pacer.t0, pacer.overruns, pacer.k = c.t0, c.overruns, k + done + now
            out.restore((c.ref_x, c.ref_sigma) if c.have_ref else None,
                        c.gain_k_fb if c.have_gain else None, c.ref_alive,
                        c.gain_alive)  # fmt: skip
            self.counters.rx_frames += c.rx + (c.rx_frames if now else 0)
            self.counters.tx_frames += c.tx + (
                (c.n_plan if self._c_sent is None else self._c_sent) if now else 0
            )
            out.syncs += c.syncs_done + (c.syncs if now else 0)
            out.sync_sent_at = c.sent_at
            self.fast.took(_modules(c.touched), int(c.accepted), int(c.heartbeats), int(c.gaps))
            self.fast.ended(c.io_end, c.malformed_done + (c.malformed if now else 0))
            self.counters.stale_states += self.fast.stale()
        return Stretch(ran, k + done)

    def _stale_counted(self) -> None:
        """Whether the guard has rejected a STATE of another step (Gateway.stale_unreported's
        half that C does not know)."""
        self._c.stale_counted = self.listener.guard.counts[RejectReason.STALE_STEP] > 0

    def _said(self, say: Say, changed: Changed, schedules: Sequence[_Said]) -> None:
        """What C's steps say, in their order: ``schedules`` (a step's, at its start: the
        first one's and each change of sigma's clipping) and the modules lost or back that C
        logged since this was last called (after a step's answers: their events, the alive
        tracking of those back started again)."""
        c = self._c
        changes = c.changed[self._changes_said : c.n_changed]
        self._changes_said = c.n_changed
        said = [(e.k, 0, j) for j, e in enumerate(schedules)]
        for k, after, j in sorted(said + [(e.k, 1, j) for j, e in enumerate(changes)]):
            if after:
                e = changes[j]
                changed(k, sorted(_modules(e.lost)), sorted(_modules(e.back)))
            else:
                s = schedules[j]
                say(k, s.nobody, s.clipped, s.ctx_sigma, s.sigma)

    def _finish(self, k: int, why: int, say: Say, changed: Changed) -> Ran:
        """Step k, which came back from C (``why``), on the Python path to its hand-off."""
        c = self._c
        st = self.leader.result(c.st, k)
        # (said where the Python path says it: before anything of the step is taken)
        say(k, not self.leader.available, st.clipped, st.ctx.sigma, st.sigma)
        while True:
            taken = c.taken[: c.n_taken]
            self.fast.took(taken, len(taken), int(c.n_heartbeats), int(c.n_gaps))
            self.counters.stale_states += self.fast.stale()  # (before a frame Python takes)
            if why == SEND:
                self._send_rest()
            elif why == BACK:
                self._take_back(k)
            else:
                break
            self.fast.mirror()
            self._stale_counted()
            why = self._lib.thmas_loop_collect(self._p)
        self._said(say, changed, [])  # (C took the step's answers: a module lost or back?)
        if c.waiting[0] or c.waiting[1]:
            self.counters.late_steps += 1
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
        self.ended[f"frame 0x{msg.arbitration_id:03X} handed back"] += 1
        module = self.listener.take(msg, k)
        if module is not None:
            self._lib.thmas_loop_answer(self._p, module)
