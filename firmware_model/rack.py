"""Any number of emulated module boards behind one bus handle.

The rack decodes each received frame once (through the protocol's receive guard), hands it to
the boards that need it, and sends what they answer. What it sends (as sent, faults included)
it also hands to its own boards, after the frame that caused it, so boards in one rack hear
each other as boards on separate nodes would; its bus handle must not echo its own frames.

The rack is the boards' hardware, their timer included. On its own (``thmas-hil modules``, as
a real board would) the boards' time is the monotonic clock, and a frame that waited in the
receive queue longer than the watchdog was received before the boards stopped running: it is
dropped, not replayed, and the watchdog trips. In a rig whose gateway is ours (a
:class:`RigLink`: ``thmas-hil run``, ``gateway --with-modules``) the rack reports its progress to
the gateway (:class:`thmas_hil.transport.evidence.RackProgress`), and the boards' time leaves
out what the gateway cannot be blamed for: the rack's own stalls (it did not run) and the
silences of a gateway that is still there (starved by a busy host, or holding its step), as the
boards tell them (when their watchdog was last fed: :attr:`Board.fed_at`). Their watchdog then
trips only when the gateway's thread or process has halted or gone; a SYNC that a
later one waiting in the same queue supersedes is skipped (the boards were stopped while the
gateway went on: they resume at the present step instead of replaying the past). C boards
without faults on a rig's socket pair are their own program instead (:func:`native_process`),
which keeps a rig's time in the same way (``firmware_model/c/host/thmas_board_socketcan.c``).
"""

import contextlib
import heapq
import itertools
import logging
import math
import multiprocessing
import os
import signal
import socket
import subprocess
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

import can

from firmware_model.board import ModuleBoard
from firmware_model.cboard import CBoard, socketcan_command
from firmware_model.faults import FaultInjector
from firmware_model.interface import Board, BoardSpec
from thmas_hil.algorithm.plant import Plant
from thmas_hil.config import BusSpec, Config, FaultConfig
from thmas_hil.errors import FrameError, StoppedError, ThmasError
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import (
    K_MODULO,
    MASK_BITS,
    NmtState,
    Sync,
)
from thmas_hil.transport import canbus
from thmas_hil.transport.canbus import fd_options, kernel_filters, open_bus
from thmas_hil.transport.evidence import BoardsEvidence, RackProgress, process_halted
from thmas_hil.transport.pairbus import PairBus

log = logging.getLogger(__name__)
Clock = Callable[[], float]
#: how often (s) the rack runs the boards' timers (watchdog, heartbeat)
TICK = 0.005
#: a poll that returned this much later than it asked for (s) is a stall of the rack's own
STALL = 0.05


@dataclass(frozen=True)
class RigLink:
    """A rack in a rig whose gateway is ours: where the rack reports its progress, and whether
    the gateway's thread or process has halted (stopped, ended or gone)."""

    progress: RackProgress
    gateway_halted: Callable[[], bool]


def parse_ids(text: str, n_modules: int) -> list[int]:
    """``"1-4,7"`` -> [1, 2, 3, 4, 7]; every id in 1..N."""
    ids: set[int] = set()
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        try:
            a, b = int(lo), int(hi or lo)
        except ValueError:
            raise ValueError(f"--ids {text!r}: expected ids like 1-12 or 1,3,5") from None
        if not 1 <= a <= b <= n_modules:
            raise ValueError(f"--ids {text!r}: ids must be in 1..{n_modules}")
        ids.update(range(a, b + 1))
    return sorted(ids)


def board_spec(cfg: Config, module: int, plant: Plant) -> BoardSpec:
    """How board ``module`` of ``cfg`` is set up (``modules.*``, ``can.*``)."""
    mc = cfg.modules
    return BoardSpec(module, cfg.system.N, cfg.initial.x[module - 1], plant, mc.watchdog,
                     mc.heartbeat, mc.autostart, cfg.can.id_offset, cfg.can.fd)  # fmt: skip


@dataclass(frozen=True)
class RackSpec:
    """How a rack's boards are set up, resolved once (:func:`rack_spec`): a
    :class:`BoardSpec` each (one system's), their firmware and the faults injected into some;
    plain values, as a rack in a process of its own is handed them."""

    boards: tuple[BoardSpec, ...]
    impl: Literal["python", "c"] = "python"
    #: ``modules.faults`` of these boards
    faults: tuple[FaultConfig, ...] = ()

    def __post_init__(self) -> None:
        if not self.boards:
            raise ThmasError("a rack has at least one board")

    @property
    def codec(self) -> Codec:
        """The boards' codec (their system's frames)."""
        return self.boards[0].codec

    @property
    def watchdog(self) -> float:
        return self.boards[0].watchdog


def rack_spec(
    cfg: Config, ids: Iterable[int], plant: Plant, impl: Literal["python", "c"] | None = None
) -> RackSpec:
    """Boards ``ids`` of ``cfg`` driving ``plant`` (the resolved system's), in firmware
    ``impl`` (default ``modules.impl``), with the faults ``modules.faults`` gives them."""
    boards = tuple(board_spec(cfg, i, plant) for i in ids)
    mine = {b.module for b in boards}
    faults = tuple(f for f in cfg.modules.faults if f.module in mine)
    return RackSpec(boards, impl or cfg.modules.impl, faults)


class ModuleRack:
    """Emulated boards behind one bus handle: a list of :class:`Board` of one implementation
    (the Python reference or the C core, which check every raw frame themselves as a board on
    the bus does), the fault injectors of some of them, and the timing of all (see the
    module's docstring). :meth:`from_spec` builds it."""

    def __init__(
        self,
        boards: list[Board],
        bus: can.BusABC,
        *,
        watchdog: float,
        codec: Codec,
        injectors: dict[int, FaultInjector] | None = None,
        clock: Clock = time.monotonic,
        rig: RigLink | None = None,
    ) -> None:
        if len({type(b) for b in boards}) > 1:
            raise ThmasError("a rack runs boards of one implementation")
        self.boards = boards
        self.bus = bus
        self.codec = codec
        self.injectors = injectors or {}
        self.clock = clock
        self.rig = rig
        self._kind = type(boards[0]) if boards else Board
        #: time left out of the boards' clock (see the module's docstring); with a rig only
        self.excused = 0.0
        self._accounted = clock()
        self._asked = 0.0
        #: answers held back: (due, order, frame, sender, sound: not corrupted)
        self._delayed: list[tuple[float, int, can.Message, int, bool]] = []
        #: frames this rack sent (and by which board), still to be heard by its other boards
        self._loopback: deque[tuple[can.Message, int]] = deque()
        self._by_module = {b.module: b for b in boards}
        self._seq = itertools.count()
        self._next_tick = 0.0
        self.tx_errors = 0
        self.sent = 0
        self.received = 0
        #: frames that waited in the receive queue longer than the watchdog (the boards did
        #: not run: a stopped or starved process), dropped instead of replayed
        self.stale_frames = 0
        #: SYNCs skipped because a later one waited in the same queue (a rig's boards resumed)
        self.superseded = 0
        self._skipped = 0
        self._max_age = watchdog
        self._sync_id = codec.frame_id(Sync)
        self._segments = -(-codec.n_modules // MASK_BITS)
        #: frames taken from the queue in one poll at most
        self._drain = 4 * codec.n_modules + 64

    @classmethod
    def from_spec(
        cls,
        spec: RackSpec,
        bus: can.BusABC,
        *,
        clock: Clock = time.monotonic,
        rig: RigLink | None = None,
    ) -> "ModuleRack":
        """The boards ``spec`` sets up, each with its faults injected."""
        kind: type[Board] = CBoard if spec.impl == "c" else ModuleBoard
        boards: list[Board] = []
        injectors = {}
        for board in spec.boards:
            faults = [f for f in spec.faults if f.module == board.module]
            inj = FaultInjector(faults) if faults else None
            if inj is not None:
                injectors[board.module] = inj
            boards.append(kind(board, inj.measure if inj is not None else None))
        return cls(boards, bus, watchdog=spec.watchdog, codec=spec.codec, injectors=injectors,
                   clock=clock, rig=rig)  # fmt: skip

    def board(self, module: int) -> Board:
        """The board of module ``module``."""
        return self._by_module[module]

    def now(self) -> float:
        """The boards' time: the rack's clock, less what it leaves out in a rig (accounted
        up to this moment, whenever the boards are told the time)."""
        if self.rig is not None:
            return self._account()
        return self.clock()

    def start(self) -> None:
        """Power the boards on (boot-up frames)."""
        now = self.now()
        for board in self.boards:
            self._send(board, board.boot(now))

    def handle(self, msg: can.Message, now: float | None = None) -> None:
        """Process one received frame at the boards' time ``now`` (default: this moment), then
        the frames the rack's own boards sent meanwhile (delivered here, as the bus would
        deliver them to other nodes)."""
        self.received += 1
        now = self.now() if now is None else now
        self._dispatch(msg, 0, now)
        self._drain_loopback(now)

    def _drain_loopback(self, now: float) -> None:
        while self._loopback:
            self._dispatch(*self._loopback.popleft(), now)

    def _dispatch(self, msg: can.Message, sender: int, now: float) -> None:
        for board, out in self._kind.receive_all(self.boards, msg, now, sender):
            self._send(board, out)

    def poll(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for a frame, handle it and whatever else is already
        queued, run due timers and late frames; in a rig, report the progress."""
        began = self.clock()
        if self._delayed:
            timeout = max(0.0, min(timeout, self._delayed[0][0] - began))
        asked = min(timeout, TICK)
        drained_at: float | None = began
        batch = []
        self._asked = asked  # a wait this long is no stall of the rack's own
        msg = self.bus.recv(timeout=asked)
        if msg is not None:
            drained_at = None
            batch.append(msg)
            while len(batch) < self._drain:
                t = self.clock()
                if (msg := self.bus.recv(timeout=0.0)) is None:
                    drained_at = t
                    break
                batch.append(msg)
        # the boards' time of the whole batch: as accounted when it came in (its handling is
        # no time of the boards: a thread starved half way through a batch would otherwise
        # trip the watchdogs of boards the batch feeds; the next account sees how long it took)
        if self.rig is not None:
            at = self._account()
            batch = self._current(batch)
        else:
            batch = self._fresh(batch)
            at = self.clock()
        syncs = 0
        for msg in batch:
            syncs += msg.arbitration_id == self._sync_id
            self.handle(msg, at)
        now = self.clock()
        while self._delayed and self._delayed[0][0] <= now:
            _, _, late, sender, sound = heapq.heappop(self._delayed)
            self._transmit(late, sender, sound)
        if now >= self._next_tick:
            self._next_tick = now + TICK
            self.tick(self.now())
        self._drain_loopback(self.now())
        if self.rig is not None:
            self.rig.progress.synced(syncs + self._skipped)
            self._skipped = 0
            self.rig.progress.owes(self._delayed[0][0] if self._delayed else math.inf)
            if drained_at is not None:
                self.rig.progress.drained(drained_at)

    def _fresh(self, batch: list[can.Message]) -> list[can.Message]:
        """On its own: frames received before a stall longer than the watchdog are dropped;
        the boards' timers run first (the watchdog trips, as on a board that did not run)."""
        wall = time.time()
        fresh = [m for m in batch if not m.timestamp or wall - m.timestamp <= self._max_age]
        if len(fresh) < len(batch):
            log.info("%d frames older than the watchdog dropped", len(batch) - len(fresh))
            self.stale_frames += len(batch) - len(fresh)
            self.tick(self.now())
        return fresh

    def _account(self) -> float:
        """In a rig: leave out of the boards' time the rack's own stalls (time passed that
        it did not wait for: it did not run) and, while the gateway has not halted, any time
        in which no running watchdog would have been fed for over half its time. The boards
        say when they were fed (:attr:`Board.fed_at`): frames that feed no watchdog (another
        system's NMT on a shared bus, a GAIN, a stray SYNC) are no sign of this gateway.
        Returns the boards' time so accounted: the clock is read once (a thread preempted
        between a second reading and the boards' timers would charge them that delay)."""
        t = self.clock()
        gap, self._accounted = t - self._accounted, t
        left_out = max(gap - self._asked - STALL, 0.0)
        self._asked = 0.0
        assert self.rig is not None
        # the latest feed of any running watchdog: one board that hears no valid SYNC while
        # the others do is no silence of the gateway, and its watchdog runs on the rack's time
        running = [b.fed_at for b in self.boards if b.nmt == NmtState.OPERATIONAL]
        fed = max(running, default=math.inf)
        if t - self.excused - fed > self._max_age / 2 and not self.rig.gateway_halted():
            left_out = gap
        self.excused += left_out
        return t - self.excused

    def _current(self, batch: list[can.Message]) -> list[can.Message]:
        """In a rig: the frames of a batch but the SYNCs of steps that a later SYNC of the next
        step supersedes (the gateway went on while the boards did not run)."""
        syncs = [m for m in batch if m.arbitration_id == self._sync_id]
        if len(syncs) <= self._segments:
            return batch
        step: dict[int, int] = {}
        for m in syncs:
            try:
                frame = self.codec.decode(m)
            except FrameError:  # the guard drops (and counts) it
                continue
            if isinstance(frame, Sync):
                step[id(m)] = frame.k
        # step k is superseded by step k + 1 later in the batch (a stray SYNC of any other
        # step supersedes nothing: the boards reject it themselves)
        later: set[int] = set()
        skip: set[int] = set()
        for m in reversed(syncs):
            k = step.get(id(m))
            if k is None:
                continue
            if (k + 1) % K_MODULO in later:
                skip.add(id(m))
            later.add(k)
        if skip:
            log.info("%d SYNC frames superseded by later ones in the queue: skipped", len(skip))
        self.superseded += len(skip)
        self._skipped += len(skip)  # handled, as far as the gateway's count goes
        return [m for m in batch if id(m) not in skip]

    def tick(self, now: float) -> None:
        """Run the boards' timers (watchdog, heartbeat) at ``now``."""
        for board in self.boards:
            self._send(board, board.tick(now))

    def run(self, until: Callable[[], bool], timeout: float = 0.05) -> None:
        """Poll until ``until()`` is true."""
        while not until():
            self.poll(timeout)

    def _send(self, board: Board, msgs: list[can.Message]) -> None:
        """What ``board`` sends, through its fault injector if it has one (frames dropped,
        corrupted, or held back for a while)."""
        inj = self.injectors.get(board.module)
        for msg in msgs:
            out, delay = (msg, 0.0) if inj is None else inj.outgoing(msg, board.step_index)
            if out is None:
                continue
            if delay > 0:
                due = self.clock() + delay
                heapq.heappush(self._delayed, (due, next(self._seq), out, board.module, out is msg))
                continue
            self._transmit(out, board.module, out is msg)

    def describe(self) -> str:
        """``received R, sent S (send errors E); the boards' checks: accepted A, dropped D
        (reason n, ...)`` for reports: what the boards' own checks did, summed over them."""
        dropped: Counter[str] = Counter()
        accepted = 0
        for board in self.boards:
            c = board.counters
            accepted += c.accepted
            dropped.update(c.rejected)
        kinds = ", ".join(f"{r} {n}" for r, n in sorted(dropped.items()))
        return (
            f"received {self.received}, sent {self.sent} (send errors {self.tx_errors}); the "
            f"boards' checks: accepted {accepted}, dropped {sum(dropped.values())}"
            + (f" ({kinds})" if kinds else "")
        )

    def _transmit(self, msg: can.Message, sender: int, sound: bool) -> None:
        """Send ``msg`` of board ``sender`` (``sound``: not corrupted by a fault)."""
        if self.rig is not None:
            self.rig.progress.sending(sound)
        if canbus.send(self.bus, msg)[1] is not None:
            self.tx_errors += 1
            if self.rig is not None:
                self.rig.progress.refused(sound)
            return
        self.sent += 1
        self._loopback.append((msg, sender))


def module_rack(
    spec: RackSpec, bus: BusSpec, rig: RigLink | None = None, **kwargs: Any
) -> ModuleRack:
    """The emulated boards of ``spec`` on a bus handle of their own; ``rig`` links them to a
    gateway of this process."""
    codec = spec.codec
    options = fd_options(codec.fd, kwargs)
    handle = open_bus(bus, filters=codec.board_ids(), **options)
    return ModuleRack.from_spec(spec, handle, rig=rig)


@dataclass
class RiggedBoards:
    """A rig's boards once running: their rack (in a thread of this process) or their
    process, and the evidence of their progress (when linked to the gateway)."""

    rack: ModuleRack | None
    pid: int | None
    evidence: BoardsEvidence | None


@contextmanager
def rig_boards(
    spec: RackSpec,
    bus: socket.socket | BusSpec,
    *,
    process: bool,
    priority: int | None = None,
    linked: bool = True,
    stop: Callable[[], bool] = lambda: False,
    **kwargs: Any,
) -> Iterator[RiggedBoards]:
    """The boards of ``spec`` beside a gateway of this process, on ``bus`` (or one end of a
    socket pair, whose other end is the gateway's): in a process of their own
    (:func:`rack_process`; always for a socket pair), else in a thread (:func:`rack_thread`);
    ``linked``: they and the gateway tell each other their progress. Stopped when the block
    ends."""
    if process or isinstance(bus, socket.socket):
        with rack_process(spec, bus, priority, linked=linked, stop=stop, **kwargs) as (pid, ev):
            yield RiggedBoards(None, pid, ev)
        return
    rack = module_rack(spec, bus, rig=thread_link() if linked else None, **kwargs)
    with rack_thread(rack) as evidence:
        yield RiggedBoards(rack, None, evidence)


def thread_link() -> RigLink:
    """The link of a rack in a thread of the gateway's own process: the gateway cannot halt
    alone (a stop of the process stops both)."""
    return RigLink(RackProgress(), lambda: False)


@contextmanager
def rack_thread(rack: ModuleRack) -> Iterator[BoardsEvidence | None]:
    """Run ``rack``'s boards in a thread of this process; stopped (after the gateway's last
    command) and its bus shut down when the block ends. Yields the evidence of the boards'
    progress for the gateway when the rack is linked to one (``rack.rig``)."""
    bus = rack.bus
    done = threading.Event()
    rack.start()
    thread = threading.Thread(
        target=rack.run, args=(done.is_set, 0.01), name="modules", daemon=True
    )
    thread.start()
    try:
        yield (
            None
            if rack.rig is None
            else BoardsEvidence(rack.rig.progress, lambda: not thread.is_alive())
        )
    finally:
        time.sleep(0.05)  # let the boards take the gateway's last (safe state) command
        done.set()
        thread.join(5)
        bus.shutdown()


def _serve(
    spec: RackSpec,
    bus: socket.socket | BusSpec,
    kwargs: dict[str, Any],
    ready: Any,
    priority: int | None,
    link: tuple[RackProgress, int] | None,
) -> None:
    """A rack process: the boards on ``bus`` (their end of a socket pair, or a bus they open)
    until the gateway closes the pair or the process is stopped. ``link``: the progress to
    report and the gateway's process id (a rig's boards)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the gateway stops the boards (safe state)
    if priority is not None:
        # emulated boards stand for hardware: they are not to be what is late (when refused,
        # the gateway's own note says so)
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    stopping = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    rig = None
    if link is not None:
        progress, gateway = link
        rig = RigLink(progress, lambda: process_halted(gateway))
    if isinstance(bus, socket.socket):
        pair_end = PairBus(bus, "boards", can_filters=kernel_filters(spec.codec.board_ids()))
        rack = ModuleRack.from_spec(spec, pair_end, rig=rig)
    else:
        rack = module_rack(spec, bus, rig=rig, **kwargs)
    handle = rack.bus
    rack.start()
    ready.set()
    try:
        rack.run(lambda: stopping.is_set() or getattr(handle, "peer_gone", False))
    finally:
        handle.shutdown()


@contextmanager
def rack_process(
    spec: RackSpec,
    bus: socket.socket | BusSpec,
    priority: int | None = None,
    *,
    linked: bool = False,
    stop: Callable[[], bool] = lambda: False,
    **kwargs: Any,
) -> Iterator[tuple[int, BoardsEvidence | None]]:
    """Run the boards of ``spec`` in a process of their own (no interpreter lock shared with the
    gateway); yields its process id and, when ``linked`` (a rig whose gateway is this
    process), the evidence of the boards' progress. ``bus`` is either one end of a
    :func:`thmas_hil.transport.pairbus.pair` whose other end is the gateway's (the process ends
    when the gateway's end stops sending) or a bus name the process opens (it is stopped, after
    the gateway's last command, when the block ends)."""
    ctx = multiprocessing.get_context("spawn")  # no fork of a process with Zenoh's threads
    ready = ctx.Event()
    progress = RackProgress() if linked else None
    link = None if progress is None else (progress, os.getpid())
    proc = ctx.Process(
        target=_serve,
        args=(spec, bus, kwargs, ready, priority, link),
        name="modules",
        daemon=True,
    )
    proc.start()
    if isinstance(bus, socket.socket):
        bus.close()  # the child has its own copy
    try:
        # the boards are powered on (boot-up sent) before the gateway's first command
        while not ready.wait(0.1):
            if not proc.is_alive():
                raise ThmasError(f"the boards' process ended at start (exit {proc.exitcode})")
            if stop():
                raise StoppedError("while the boards' process started")
        pid = proc.pid
        assert pid is not None
        yield (
            pid,
            None if progress is None else BoardsEvidence.of_process(progress, pid),
        )
    finally:
        if not isinstance(bus, socket.socket):
            time.sleep(0.05)  # let the boards take the gateway's last (safe state) command
            proc.terminate()
        proc.join(5)
        if proc.is_alive():
            proc.kill()
            proc.join(1)


@contextmanager
def native_process(
    cfg: Config, plant: Plant, sock: socket.socket, priority: int | None, *, linked: bool,
    sync: tuple[float, float] | None = None,
) -> Iterator[tuple[int, BoardsEvidence | None]]:  # fmt: skip
    """Every board of ``cfg`` (driving ``plant``) in C as their own program
    (``firmware_model/c/host``: the core, nothing of Python between their frames) on ``sock``,
    one end of a socket pair whose other end is the gateway's, at SCHED_FIFO ``priority`` where
    permitted; yields the program's process id once the boards are powered on (boot-up sent)
    and, when ``linked`` (a rig whose gateway is this process), the evidence of their progress
    (they keep time as :class:`ModuleRack` does in a rig; unlinked, as boards on a bus do);
    ``sync``: the gateway's period (0 in lockstep) and spin (:func:`socketcan_command`).
    They end when the gateway's end is closed."""
    ids = list(range(1, cfg.system.N + 1))
    progress, shared = RackProgress.in_file() if linked else (None, None)
    rig = None if shared is None else (shared, os.getpid())
    command = socketcan_command(cfg, plant, ids, socket=sock.fileno(), rig=rig, sync=sync)
    inherited = (sock.fileno(),) if shared is None else (sock.fileno(), shared)
    proc = subprocess.Popen(
        command, pass_fds=inherited, stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    sock.close()  # the program has its own copies
    if shared is not None:
        os.close(shared)
    assert proc.stderr is not None
    try:
        if priority is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(proc.pid, os.SCHED_FIFO, os.sched_param(priority))
        banner = proc.stderr.readline().strip()  # (said once the boards have booted)
        if proc.poll() is not None:
            raise ThmasError(f"the C boards' program ended at start: {banner or proc.returncode}")
        log.info("%s", banner)
        yield proc.pid, None if progress is None else BoardsEvidence.of_process(progress, proc.pid)
    finally:
        try:
            _, said = proc.communicate(timeout=5)
            log.info("%s", said.strip())
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
