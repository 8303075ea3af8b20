"""Any number of emulated module boards behind one bus handle.

The rack decodes each received frame once (through the protocol's receive guard), hands it to
the boards that need it, and sends what they answer. What it sends (as sent, faults included)
it also hands to its own boards, after the frame that caused it, so boards in one rack hear
each other as boards on separate nodes would; its bus handle must not echo its own frames.
"""

import contextlib
import heapq
import itertools
import multiprocessing
import os
import signal
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any, Literal

import can

from firmware_model.board import ModuleBoard
from firmware_model.cboard import CBoard, CBoardBank
from firmware_model.faults import FaultInjector
from thmas_hil.config import Config
from thmas_hil.errors import ThmasError
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import Frame, Gain, Nmt, Reference, State, Sync
from thmas_hil.protocol.rx import RxGuard
from thmas_hil.system import plant_for
from thmas_hil.transport.canbus import kernel_filters, open_bus
from thmas_hil.transport.pairbus import PairBus

Clock = Callable[[], float]
#: how often (s) the rack runs the boards' timers (watchdog, heartbeat)
TICK = 0.005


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


def receive_ids(codec: Codec) -> list[int]:
    """The frame IDs boards listen to (kernel filters): the gateway's frames and all STATEs."""
    return codec.ids(Sync, Nmt, Reference, Gain, State)


class ModuleRack:
    """Emulated boards ``ids`` of the system ``cfg`` on ``bus``: the Python reference boards,
    or with ``impl="c"`` (``modules.impl``) the C firmware core, which checks every raw frame
    itself as a board on the bus does."""

    def __init__(
        self,
        cfg: Config,
        ids: Iterable[int],
        bus: can.BusABC,
        *,
        codec: Codec | None = None,
        clock: Clock = time.monotonic,
        impl: Literal["python", "c"] | None = None,
    ) -> None:
        self.cfg = cfg
        self.impl = impl or cfg.modules.impl
        self.bus = bus
        self.clock = clock
        self.codec = codec if codec is not None else Codec(cfg.system.N, cfg.can.id_offset)
        self.guard = RxGuard(self.codec)
        mc = cfg.modules
        plant = plant_for(cfg)
        self.injectors: dict[int, FaultInjector] = {}
        self.boards: dict[int, ModuleBoard] = {}
        self.cboards: dict[int, CBoard] = {}
        if self.impl == "c":
            if mc.faults:
                raise ThmasError(
                    "modules.faults: fault injection runs on the Python boards "
                    "(modules.impl: python)"
                )
            self.cboards = {
                i: CBoard(i, cfg.system.N, cfg.initial.x[i - 1], plant, watchdog=mc.watchdog,
                          heartbeat=mc.heartbeat, autostart=mc.autostart,
                          id_offset=cfg.can.id_offset)
                for i in ids
            }  # fmt: skip
            self._bank = CBoardBank(self.cboards)
            ids = ()
        for i in ids:
            faults = [f for f in mc.faults if f.module == i]
            inj = FaultInjector(faults) if faults else None
            if inj is not None:
                self.injectors[i] = inj
            self.boards[i] = ModuleBoard(
                i,
                cfg.system.N,
                cfg.initial.x[i - 1],
                plant,
                watchdog=mc.watchdog,
                heartbeat=mc.heartbeat,
                autostart=mc.autostart,
                measure=inj.measure if inj is not None else None,
            )
        self._listeners: dict[int, list[ModuleBoard]] = {}
        self._delayed: list[tuple[float, int, can.Message, int]] = []
        #: frames this rack sent (and by which board), still to be heard by its other boards
        self._loopback: deque[tuple[can.Message, int]] = deque()
        self._seq = itertools.count()
        self._next_tick = 0.0
        self.tx_errors = 0
        self.sent = 0
        #: frames that waited in the receive queue longer than the watchdog (the boards did
        #: not run: a stopped or starved process), dropped instead of replayed
        self.stale_frames = 0
        self._k: int | None = None  # step of the last SYNC (STATEs of other steps are stale)
        self._max_age = mc.watchdog

    def start(self) -> None:
        """Power the boards on (boot-up frames)."""
        now = self.clock()
        for board in self.boards.values():
            self._send(board, board.boot(now))
        for i, cboard in self.cboards.items():
            self._transmit_all(cboard.boot(now), i)

    def handle(self, msg: can.Message) -> None:
        """Process one received frame, then the frames the rack's own boards sent meanwhile
        (delivered here, as the bus would deliver them to other nodes)."""
        self._dispatch(msg, 0)
        self._drain_loopback()

    def _drain_loopback(self) -> None:
        while self._loopback:
            self._dispatch(*self._loopback.popleft())

    def _dispatch(self, msg: can.Message, sender: int) -> None:
        if self.cboards:  # every C board but the sender (a controller does not hear itself)
            for i, out in self._bank.receive(msg, self.clock(), sender):
                self._transmit_all(out, i)
        else:
            self._dispatch_python(msg)

    def _dispatch_python(self, msg: can.Message) -> None:
        frame = self.guard.accept(msg, step=self._k)
        if frame is None:
            return
        if isinstance(frame, Sync):
            self._k = frame.k
        now = self.clock()
        if isinstance(frame, State):
            for board in self._listeners.get(frame.module, ()):
                board.on_frame(frame, now)
            return
        for board in self.boards.values():
            self._send(board, board.on_frame(frame, now))
        if isinstance(frame, Sync):
            self._listeners = {}
            for board in self.boards.values():
                for j in board.needs():
                    self._listeners.setdefault(j, []).append(board)

    def poll(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for a frame, handle it, run due timers and late frames."""
        now = self.clock()
        if self._delayed:
            timeout = max(0.0, min(timeout, self._delayed[0][0] - now))
        msg = self.bus.recv(timeout=min(timeout, TICK))
        if msg is not None and msg.timestamp and time.time() - msg.timestamp > self._max_age:
            # received before a stall longer than the watchdog: the boards' timers run first
            # (the watchdog trips, as on a board that did not run), the frame is not replayed
            self.stale_frames += 1
            self._next_tick = 0.0
        elif msg is not None:
            self.handle(msg)
        now = self.clock()
        while self._delayed and self._delayed[0][0] <= now:
            _, _, late, sender = heapq.heappop(self._delayed)
            self._transmit(late, sender)
        if now >= self._next_tick:
            self._next_tick = now + TICK
            self.tick(now)
        self._drain_loopback()

    def tick(self, now: float) -> None:
        """Run the boards' timers (watchdog, heartbeat) at ``now``."""
        for board in self.boards.values():
            self._send(board, board.tick(now))
        for i, cboard in self.cboards.items():
            self._transmit_all(cboard.tick(now), i)

    def run(self, until: Callable[[], bool], timeout: float = 0.05) -> None:
        """Poll until ``until()`` is true."""
        while not until():
            self.poll(timeout)

    def _send(self, board: ModuleBoard, frames: list[Frame]) -> None:
        inj = self.injectors.get(board.module)
        for frame in frames:
            msg = self.codec.encode(frame)
            if inj is not None:
                out, delay = inj.outgoing(msg, board.step_index)
                if out is None:
                    continue
                if delay > 0:
                    heapq.heappush(
                        self._delayed, (self.clock() + delay, next(self._seq), out, board.module)
                    )
                    continue
                msg = out
            self._transmit(msg, board.module)

    def _transmit_all(self, msgs: list[can.Message], sender: int) -> None:
        for msg in msgs:
            self._transmit(msg, sender)

    def _transmit(self, msg: can.Message, sender: int) -> None:
        try:
            self.bus.send(msg)
            self.sent += 1
        except can.CanError:
            self.tx_errors += 1
            return
        self._loopback.append((msg, sender))


@contextmanager
def rack_thread(rack: ModuleRack) -> Iterator[ModuleRack]:
    """Run ``rack``'s boards in a thread of this process; stopped (after the gateway's last
    command) and its bus shut down when the block ends."""
    bus = rack.bus
    done = threading.Event()
    rack.start()
    thread = threading.Thread(
        target=rack.run, args=(done.is_set, 0.01), name="modules", daemon=True
    )
    thread.start()
    try:
        yield rack
    finally:
        time.sleep(0.05)  # let the boards take the gateway's last (safe state) command
        done.set()
        thread.join(5)
        bus.shutdown()


def _serve(
    cfg: Config,
    ids: list[int],
    bus: socket.socket | str,
    kwargs: dict[str, Any],
    ready: Any,
    priority: int | None,
) -> None:
    """A rack process: the boards on ``bus`` (their end of a socket pair, or a bus they open)
    until the gateway closes the pair or the process is stopped."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the gateway stops the boards (safe state)
    if priority is not None:
        # emulated boards stand for hardware: they are not to be what is late (when refused,
        # the gateway's own note says so)
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    codec = Codec(cfg.system.N, cfg.can.id_offset)
    filters = receive_ids(codec)
    handle: can.BusABC
    if isinstance(bus, socket.socket):
        handle = PairBus(bus, "boards", can_filters=kernel_filters(filters))
    else:
        handle = open_bus(bus, filters=filters, **kwargs)
    stopping = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    rack = ModuleRack(cfg, ids, handle, codec=codec)
    rack.start()
    ready.set()
    try:
        rack.run(lambda: stopping.is_set() or getattr(handle, "peer_gone", False))
    finally:
        handle.shutdown()


@contextmanager
def rack_process(
    cfg: Config,
    ids: Iterable[int],
    bus: socket.socket | str,
    priority: int | None = None,
    **kwargs: Any,
) -> Iterator[int]:
    """Run boards ``ids`` in a process of their own (no interpreter lock shared with the
    gateway); yields its process id. ``bus`` is either one end of a
    :func:`thmas_hil.transport.pairbus.pair` whose other end is the gateway's (the process ends
    when the gateway's end stops sending) or a bus name the process opens (it is stopped, after
    the gateway's last command, when the block ends)."""
    ctx = multiprocessing.get_context("spawn")  # no fork of a process with Zenoh's threads
    ready = ctx.Event()
    proc = ctx.Process(
        target=_serve,
        args=(cfg, list(ids), bus, kwargs, ready, priority),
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
        assert proc.pid is not None
        yield proc.pid
    finally:
        if not isinstance(bus, socket.socket):
            time.sleep(0.05)  # let the boards take the gateway's last (safe state) command
            proc.terminate()
        proc.join(5)
        if proc.is_alive():
            proc.kill()
            proc.join(1)
