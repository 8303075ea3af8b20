"""The wait for a step's answers: every frame the gateway's bus handle gives, checked
(:class:`~thmas_hil.protocol.rx.RxGuard`) and handed to the :class:`~thmas_hil.apps.roster.
Roster`, until every live module sent its STATE of step k or the step's budget is spent
(:mod:`thmas_hil.apps.clock` says what time counts). Error frames and frames on the gateway's
own IDs that it did not send are counted and reported; nothing raises out of here but a
:class:`~thmas_hil.errors.HaltError` that ``gateway.on_foreign_frame: stop`` asks for. With
``gateway.impl: c`` the common case is taken in C (:mod:`thmas_hil.apps.fastpath`), every other
frame here, in the order they came."""

import time
from collections.abc import Callable

import can

from thmas_hil.apps.broadcast import Broadcaster
from thmas_hil.apps.clock import Budget
from thmas_hil.apps.fastpath import FastPath, Why
from thmas_hil.apps.roster import Emit, Roster
from thmas_hil.apps.sender import BusCounters
from thmas_hil.errors import HaltError
from thmas_hil.link.messages import Level
from thmas_hil.protocol.frames import K_MODULO, Emcy, Heartbeat, State
from thmas_hil.protocol.rx import RxGuard

#: frames a take in C may take before the budget is looked at again (a flood cannot hold it)
BATCH = 256


class Listener:
    """One gateway's receive path."""

    def __init__(
        self,
        bus: can.BusABC,
        guard: RxGuard,
        own_ids: frozenset[int],
        roster: Roster,
        out: Broadcaster,
        counters: BusCounters,
        emit: Emit,
        *,
        rejoin_grace: float,
        stop_on_foreign: bool,
        fast: FastPath | None = None,
        stale_unreported: Callable[[int], bool] = lambda k: False,
    ) -> None:
        self.bus = bus
        self.guard = guard
        self.own_ids = own_ids
        self.roster = roster
        self.out = out
        self.counters = counters
        self.emit = emit
        self.rejoin_grace = rejoin_grace
        self.stop_on_foreign = stop_on_foreign
        #: the common case in C (gateway.impl: c), where the bus has a socket it can read
        self.fast = fast
        #: whether the rejection of a STATE of another step at step k would go unreported
        #: (the guard's ``on_reject`` would say nothing of it): C then rejects it itself
        self.stale_unreported = stale_unreported
        if fast is not None:
            fast.bind(guard, roster)
        #: whether a halt was asked for already (the run is ending: it is not asked twice)
        self.halting: Callable[[], bool] = lambda: False

    def collect(self, k: int, budget: Budget, keepalive: float) -> set[int]:
        """The modules that answered step k (see the module's docstring). Lost modules are
        not waited for, but their answers are taken for a short grace after the live ones
        (else a lost module whose frame comes last could never rejoin); REF is repeated every
        ``keepalive`` s meanwhile; once the budget is spent, the frames already received are
        still taken (when the host stalled rather than the modules, their answers are there)."""
        answered: set[int] = set()
        waiting = set(self.roster.liveness.alive)
        lost = set(range(1, self.roster.N + 1)) - waiting
        refresh = time.perf_counter() + keepalive
        grace = False
        overdue = 2 * self.roster.N + 16
        while True:
            now = time.perf_counter()
            if not waiting:
                if not lost - answered:
                    break
                if not grace:
                    budget.grace(self.rejoin_grace)
                    grace = True
            wait = 0.0
            if budget.expired:
                if overdue == 0:
                    break
                overdue -= 1
            else:
                wait = budget.next_wait(max(refresh - now, 0.0))
            if now >= refresh:
                self.counters.keepalives += self.out.keepalive(k)
                refresh = now + keepalive
            if self.fast is not None and not self.fast.closed:
                expired = budget.expired
                got = self.fast.take(k % K_MODULO, waiting, waiting | (lost - answered), wait,
                                     overdue + 1 if expired else BATCH,
                                     self.stale_unreported(k))  # fmt: skip
                budget.waited(wait, time.perf_counter() - now)
                self.counters.rx_frames += len(got.answered) + got.heartbeats + got.stale
                self.counters.stale_states += got.stale
                answered.update(got.answered)
                waiting.difference_update(got.answered)
                if expired:  # (the first frame was counted above)
                    overdue -= max(got.frames - 1, 0)
                # (a socket error: python-can's own read of it says what it is)
                msg = got.back if got.why != Why.ERROR else self.bus.recv(timeout=0.0)
                if msg is None:
                    if got.why in (Why.NOTHING, Why.CLOSED) and wait == 0.0 and expired:
                        break
                    continue
            else:
                msg = self.bus.recv(timeout=wait)
                budget.waited(wait, time.perf_counter() - now)
                if msg is None:
                    if wait == 0.0 and budget.expired:
                        break
                    continue
            module = self.take(msg, k)
            if module is not None:
                answered.add(module)
                waiting.discard(module)
        if waiting:
            self.counters.late_steps += 1
        return answered

    def take(self, msg: can.Message, k: int) -> int | None:
        """One received frame; the module whose STATE of step k it is (operational), if any."""
        self.counters.rx_frames += 1
        if msg.arbitration_id in self.own_ids and not msg.is_extended_id:
            self._foreign(msg, k)
            return None
        if msg.is_error_frame:
            self.counters.error_frames += 1
            if self.counters.error_frames == 1 or k % self.roster.M == 0:
                self.emit(
                    Level.ERROR,
                    "bus_error",
                    f"error frame (bus-off / error-passive / ...): {msg}; "
                    f"{self.counters.error_frames} so far",
                )
            return None
        frame = self.guard.accept(msg, step=k % K_MODULO)
        if isinstance(frame, State) and self.roster.on_state(frame, k):
            return frame.module
        if isinstance(frame, Heartbeat) and self.roster.on_heartbeat(frame, k):
            self.guard.forget(State, frame.module)
            self.guard.forget(Emcy, frame.module)
        if isinstance(frame, Emcy):
            self.roster.on_emcy(frame, k)
        return None

    def _foreign(self, msg: can.Message, k: int) -> None:
        """A frame on one of the gateway's own IDs that it did not send (a forged SYNC, REF,
        GAIN or NMT, well formed or not): counted, reported (the first, then once per M
        steps), and with ``gateway.on_foreign_frame: stop`` the end of the run."""
        self.counters.foreign_frames += 1
        n = self.counters.foreign_frames
        text = (
            f"a frame on this gateway's own ID 0x{msg.arbitration_id:03X} that it did not send "
            f"(data [{bytes(msg.data).hex(' ')}]): another node sends as the gateway; {n} so far"
        )
        if n == 1 or k % self.roster.M == 0:
            self.emit(Level.ERROR, "foreign_frame", text, id=msg.arbitration_id, count=n)
        if self.stop_on_foreign and not self.halting():
            raise HaltError(f"gateway.on_foreign_frame = stop: {text}")
