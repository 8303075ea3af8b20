"""The gateway: the paper's leader agent running against a CAN bus.

Each step k, in the paper's order: is the higher layer there (:mod:`~thmas_hil.apps.watch`);
its decisions at k = mM, checked (:mod:`~thmas_hil.apps.commands`, eq. 1: in lockstep there,
in real time a few steps before, see :meth:`RealTime.ahead`); the leader's step
over the modules that are alive: sigma(m), x_L and the active set q(k) (eqs. 3-6, 15-22); the
step's start (:mod:`~thmas_hil.apps.clock`); REF / GAIN when they change and every M steps,
then SYNC with q(k) (:mod:`~thmas_hil.apps.broadcast`); every live module's STATE of step k
(:mod:`~thmas_hil.apps.listen`); who is alive (:mod:`~thmas_hil.apps.roster`); then telemetry
to whoever listens. On stop every module is commanded into safe state.

Frames on the IDs it sends (:data:`~thmas_hil.protocol.frames.GATEWAY_SENDS`) that it did not
send are someone else's: a CAN controller does not hear its own frames (nor does SocketCAN's
socket, nor python-can's virtual bus), so each is counted (``foreign_frames``) and reported,
and with ``gateway.on_foreign_frame: stop`` it ends the run.
"""

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Literal

import can
import numpy as np

from thmas_hil.algorithm.cleader import MAX as CLEADER_MAX
from thmas_hil.algorithm.cleader import CLeader
from thmas_hil.algorithm.leader import Decision
from thmas_hil.algorithm.liveness import Liveness
from thmas_hil.apps.broadcast import Broadcaster
from thmas_hil.apps.clock import RealTime, clock_for
from thmas_hil.apps.cloop import LOOK, CLoop, Delivered, Hand, Ran, Reader, Wakeup
from thmas_hil.apps.commands import CommandDesk, CommandSource, Limits, ProfileSource
from thmas_hil.apps.fastpath import FastPath
from thmas_hil.apps.listen import Listener
from thmas_hil.apps.pacing import TimingReport
from thmas_hil.apps.realtime import below
from thmas_hil.apps.roster import Roster
from thmas_hil.apps.sender import BusCounters, Sender
from thmas_hil.apps.watch import SupervisorWatch
from thmas_hil.config import MmcPlant
from thmas_hil.errors import HaltError, ThmasError
from thmas_hil.link.messages import Action, Command, Event, Level, StepTelemetry
from thmas_hil.link.presence import RUN_END
from thmas_hil.protocol.bustime import BitRates, RoundTrip
from thmas_hil.protocol.codec import Rejected, RejectReason
from thmas_hil.protocol.frames import (
    GATEWAY_SENDS,
    NmtCommand,
    State,
)
from thmas_hil.protocol.rx import RxGuard
from thmas_hil.results.collect import Hook, TrajectoryCollector
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.system import ResolvedSystem
from thmas_hil.transport.evidence import BoardsEvidence
from thmas_hil.transport.memory import room_for

log = logging.getLogger(__name__)

EventHook = Callable[[Event], None]
__all__ = ["BusCounters", "CommandSource", "Gateway", "ProfileSource"]


class Gateway:
    """The leader of one TH-MAS on one bus (see the module's docstring).

    Parameters
    ----------
    system : ResolvedSystem
        The resolved config.
    bus : can.BusABC
        The bus the modules are on.
    source : CommandSource
        The higher layer (default: the config's profile).
    mode : {"lockstep", "realtime"}, optional
        Override ``gateway.mode``.
    rates : BitRates, optional
        The bus's bit rates, for the real-time period check; ``None``: a bus without wire
        time (python-can virtual).
    boards : BoardsEvidence, optional
        Evidence of how far the boards have got, when the rig emulates them: lockstep then
        charges them only with waits they are to blame for (:mod:`thmas_hil.apps.clock`).

    Raises
    ------
    ConfigError
        In real time, when the period cannot carry a step's frames at ``rates`` or is
        shorter than the loop measurably needs here.
    """

    def __init__(
        self,
        system: ResolvedSystem,
        bus: can.BusABC,
        source: CommandSource | None = None,
        mode: Literal["lockstep", "realtime"] | None = None,
        rates: BitRates | None = None,
        boards: BoardsEvidence | None = None,
    ) -> None:
        cfg = system.config
        gw = cfg.gateway
        self.system = system
        self.cfg = cfg
        self.mode = mode or gw.mode
        self.N, self.M = system.N, system.M
        self.codec = system.codec
        self.counters = BusCounters()
        self.events: deque[Event] = deque(maxlen=1000)
        self._emitting = threading.RLock()  # (events come from the reader's thread too)
        self.event_hooks: list[EventHook] = []
        self.hooks: list[Hook] = []
        self.k = 0
        self.boards = boards
        #: the frames most of a step is, in C (gateway.impl: c, on a socket it can use)
        self.fast: FastPath | None = None
        unbuilt = None
        try:
            self.fast = FastPath.on(bus, self.codec, gw.impl == "c")
        except ThmasError as e:  # (no C compiler here): the reference path, said before step 0
            unbuilt = (
                f"gateway.impl: c: {str(e).splitlines()[0]}; the Python path takes every frame"
            )
        sender = Sender(bus, self.codec, gw.send_attempts, self.counters, self.emit,
                        self.fast.send if self.fast is not None else None)  # fmt: skip
        self.out = Broadcaster(sender, self.N, self.M, system.topology, cfg.control.quantised)
        self.watch = SupervisorWatch(gw.supervisor_timeout, self.out, self.counters, self.emit)
        self.desk = CommandDesk(source if source is not None else ProfileSource(system.decisions))
        self.roster = Roster(self.N, self.M, gw.lost_after, gw.rejoin_after, self.out, self.emit)
        self.roster.paused = lambda: not self.running or self.held is not None or self.watch.lost
        self.guard = RxGuard(self.codec, on_reject=self._on_reject)
        own = frozenset(self.codec.ids(*GATEWAY_SENDS))
        self.listener = Listener(
            bus, self.guard, own, self.roster, self.out, self.counters, self.emit,
            rejoin_grace=gw.rejoin_grace, stop_on_foreign=gw.on_foreign_frame == "stop",
            fast=self.fast, stale_unreported=self.stale_unreported,
        )  # fmt: skip
        self.listener.halting = lambda: self.halted is not None
        self.collector = TrajectoryCollector(
            self.N, self.M, system.w_max, cfg.control.quantised, system.plant
        )
        if gw.keep_trajectory:  # (5N + 8) B a step, doubling; x, n, u as float64 at the end
            room_for(
                system.steps * (34 * self.N + 32),
                f"keeping the trajectory of K = {system.steps} steps of N = {self.N}",
                "gateway.keep_trajectory",
                "gateway.keep_trajectory: false (telemetry and the recorder still see every step)",
            )
            self.hooks.append(self.collector)
        #: an operator's stop / safe command holds until a start command: no automatic START
        self.held: Action | None = None
        #: why the run could not go on (see :class:`HaltError`), or None
        self.halted: str | None = None
        self.running = True
        self._stop: Callable[[], bool] = lambda: False
        trip = self.fast.round_trip if self.fast is not None else RoundTrip.python(self.codec)
        self.clock = clock_for(cfg, self.mode, self.codec, rates, boards, trip)
        #: a boundary b is decided once step b - ahead is done (0: at b; see RealTime.ahead),
        #: by the thread that delivers that step; the decisions taken, until their boundary
        self.ahead = self.clock.ahead(self.M)
        self._decided: dict[int, tuple[Decision | None, list[Command]]] = {}
        self._next_ahead = self.M  # (the next boundary to decide ahead: b = 0 is at 0)
        self._deciding = threading.Condition()
        self._reader: Reader | None = None
        #: the real-time steps in C (gateway.impl: c, in real time, on a socket it can use),
        #: with the leader in C
        in_c = self.fast is not None and isinstance(self.clock, RealTime) and self.N <= CLEADER_MAX
        self.leader = system.leader(float32=True, nan_heard=True, impl="c" if in_c else "python")
        self.loop: CLoop | None = None
        if in_c:
            assert self.fast is not None and isinstance(self.clock, RealTime)
            assert isinstance(self.leader, CLeader)
            self.loop = CLoop(self.fast, self.leader, self.clock, self.out, self.roster,
                              self.listener, self.counters, gw.rejoin_grace)  # fmt: skip
        #: what is said before step 0 (event kind, warning): the timing's, the C path's
        self.said_first = [("timing", w) for w in self.clock.warnings] + (
            [("gateway_impl", unbuilt)] if unbuilt else []
        )

    @property
    def warnings(self) -> list[str]:
        """Warnings about this run (its timing, its C path), said before step 0."""
        return [w for _, w in self.said_first]

    @property
    def source(self) -> CommandSource:
        """Where the commands come from."""
        return self.desk.source

    @source.setter
    def source(self, source: CommandSource) -> None:
        self.desk.source = source

    @property
    def liveness(self) -> Liveness:
        """Which modules are alive."""
        return self.roster.liveness

    # -- events -------------------------------------------------------------------------------
    def emit(self, level: Level, kind: str, text: str, /, **data: object) -> None:
        """An event of step k (see :meth:`emit_at`)."""
        self.emit_at(self.k, level, kind, text, **data)

    def emit_at(self, k: int, level: Level, kind: str, text: str, /, **data: object) -> None:
        """An event of step ``k``: the run's record (``events``, the hooks, in the order they
        came: the reader's thread says the decisions it takes ahead), and a line of this
        module's logger (``thmas-hil -v``)."""
        ev = Event(k, level, kind, text, dict(data))
        with self._emitting:
            log.info("k=%d %s %s: %s", k, level.name.lower(), kind, text)
            self.events.append(ev)
            for hook in self.event_hooks:
                hook(ev)

    def stale_unreported(self, k: int) -> bool:
        """Whether :meth:`_on_reject` would say nothing of a STATE of another step rejected
        at step k (one was rejected already, and k is no period boundary): the receive path in
        C then rejects it itself."""
        return self.guard.counts[RejectReason.STALE_STEP] > 0 and k % self.M != 0

    def _on_reject(self, r: Rejected) -> None:
        if r.reason == RejectReason.STALE_STEP:
            self.counters.stale_states += 1
        # reported the first time of each reason and at a period boundary (k = mM, where the
        # supervisor looks), counted always (guard.counts)
        if self.guard.counts[r.reason] == 1 or self.k % self.M == 0:
            self.emit(Level.WARNING, "frame_rejected", str(r), reason=r.reason.value)

    # -- life cycle -----------------------------------------------------------------------------
    def start(self) -> None:
        """Bring every module to operational."""
        self.out.command(NmtCommand.START)

    def safe_stop(self, reason: str) -> None:
        """Command every module into safe state (Ctrl-C, SIGTERM, fatal error, end of run)."""
        self.out.safe()
        self.emit(Level.INFO, "safe_state", f"all modules commanded to safe state: {reason}")

    # -- the step -------------------------------------------------------------------------------
    def step(self) -> StepTelemetry:
        """Run step k (see the module's docstring); returns its telemetry."""
        handed: list[Iterable[Delivered]] = []
        self._steps(1, handed.append)
        return [rec for steps in handed for rec in self._deliver(steps)][-1]

    def _steps(self, most: int, hand: Hand) -> None:
        """Up to ``most`` steps from k on, each to its hand-off (more than one in C alone, up
        to the next period boundary); what they handed off to ``hand``, in their order."""
        k = self.k
        self.watch.before_step(k, self.source.silent_for, self.clock.holds, self._stop,
                               self._resume)  # fmt: skip
        self.clock.admit(k, self._stop)
        if self.loop is None or self.loop.fast.closed:
            hand(self._handoff(self._step(k)))
            return
        decision = self._due(k) if k % self.M == 0 else None
        stretch = self.loop.run(k, decision, most, self._say, self._changed, hand, self._reader)
        self.k = stretch.k
        with self._deciding:  # (the boundaries C went past with the decisions offered it)
            for b in [b for b in self._decided if b <= stretch.k - (stretch.ran is None)]:
                del self._decided[b]
        if stretch.ran is not None:
            hand(self._handoff(stretch.ran))

    def _say(self, k: int, nobody: bool, clipped: bool, sigma: int, scheduled: int) -> None:
        """Roster.say_schedule for step k (C's)."""
        self.k = k
        self.roster.say_schedule(nobody, clipped, sigma, scheduled)

    def _handoff(self, ran: Ran) -> list[Delivered]:
        """Step k from its answers on: who is alive, its telemetry, its timing."""
        st, (leader, began, sent, heard) = ran.st, ran.times
        if not ran.alive_updated:
            self._alive(ran.answered)
        rec = self._telemetry(self.k, st.sigma, st.x_leader_heard, ran.answered, ran.active)
        end = time.perf_counter()
        self._timed(ran.late, end - began)
        self.k += 1
        return [(rec, ran.late, end - began, (leader, sent - began, heard - sent, end - heard))]

    def _deliver(self, steps: Iterable[Delivered]) -> list[StepTelemetry]:
        """Handed-off steps to whoever listens (the hooks) and to the timing report; after
        step b - ahead, boundary b is decided (:meth:`_decide_ahead`)."""
        out = []
        for rec, late, loop, phases in steps:
            for hook in self.hooks:
                hook(rec)
            self.clock.times.record(late, loop, phases)
            if self.ahead and (rec.k + self.ahead) % self.M == 0:
                self._decide_ahead(rec.k + self.ahead, len(rec.alive), rec.k)
            out.append(rec)
        return out

    def _decide_ahead(self, b: int, n_alive: int, at: int) -> None:
        """Boundary b decided once step ``at`` is done (``n_alive`` modules alive then), on
        whichever thread gets there first (the reader's, or the loop's when the reader cannot
        any more); offered to the C loop unless it carries actions for the Python path."""
        with self._deciding:
            if b != self._next_ahead:
                return  # (decided already)
            self._next_ahead += self.M
            self._decided[b] = decided = self._decide(b, n_alive, at)
            self._deciding.notify_all()
        if self.loop is not None and not decided[1]:
            self.loop.offer(b, decided[0])

    def _step(self, k: int) -> Ran:
        """Step k up to its hand-off, the Python path: the boundary's decisions, the leader's
        step, the period, the frames out, the answers."""
        t0 = time.perf_counter()
        decision = self._due(k) if k % self.M == 0 else None
        st = self.leader.step(k, decision, self.roster.x)
        leader = time.perf_counter() - t0
        self.roster.say_schedule(not self.leader.available, st.clipped, st.ctx.sigma, st.sigma)
        active = tuple(int(i) + 1 for i in st.active)
        late = self.clock.pace(k, self._stop)
        began = time.perf_counter()
        self.out.parameters(k, st.ctx.x_leader, st.sigma or st.ctx.sigma, st.ctx.k_fb)
        self.out.sync(k, active)
        sent = time.perf_counter()
        answered = self._answers(k)
        return Ran(st, active, late, (leader, began, sent, time.perf_counter()), answered, False)

    def _due(self, k: int) -> Decision | None:
        """At k = mM: the decision of period m, its actions sent. Decided here in lockstep
        and at k = 0; in real time taken ahead (waited for while the reader is on its way
        to it)."""
        if self.ahead == 0 or k == 0:
            decision, actions = self._decide(k, len(self.leader.available), self.k)
        else:
            with self._deciding:
                while k not in self._decided and self._reader_on_its_way():
                    self._deciding.wait(LOOK)
            self._decide_ahead(k, len(self.leader.available), self.k)  # (if it could not)
            with self._deciding:
                decision, actions = self._decided.pop(k)
        for cmd in actions:
            self._act(cmd, k)
        return decision

    def _reader_on_its_way(self) -> bool:
        """Whether the reader will deliver the step a boundary is decided after (it has not
        failed, and no step's record was dropped)."""
        if self._reader is None:
            return False
        self._reader.check()
        return not self.counters.handoff_dropped

    def _decide(self, b: int, n_alive: int, at: int) -> tuple[Decision | None, list[Command]]:
        """The commands for boundary b = mM, checked (``n_alive`` modules alive), said as
        events of step ``at``: the decision and the actions to send at b."""
        lim = Limits(
            self.N, n_alive, self.leader.layer.sigma, self.leader.layer.k_fb,
            self.system.w_max, self.system.topology, isinstance(self.cfg.plant, MmcPlant),
            self.cfg.control.allow_unstable_gain,
        )  # fmt: skip

        def emit(level: Level, kind: str, text: str, /, **data: object) -> None:
            self.emit_at(at, level, kind, text, **data)

        return self.desk.boundary(b, b // self.M, lim, emit)

    def _act(self, cmd: Command, k: int) -> None:
        assert cmd.action is not None
        self.held = None if cmd.action == Action.START else cmd.action
        what = self.out.act(cmd.action)
        self.emit(Level.INFO, "command_applied", f"{what} sent to all modules at k = {k}",
                  id=cmd.id, k=k, source=cmd.source)  # fmt: skip

    def _resume(self) -> None:
        """The supervisor is back: every module started again, unless an operator holds."""
        if self.held is None:
            self.start()

    def _alive(self, answered: set[int]) -> None:
        """Who is alive after this step's answers; the schedule runs over them from the next
        step on."""
        lost, back = self.roster.liveness.update(answered)
        if lost or back:
            self.leader.set_available([i - 1 for i in self.roster.liveness.alive])
        self._changed(self.k, lost, back)

    def _changed(self, k: int, lost: list[int], back: list[int]) -> None:
        """The modules lost and back after step k's answers (the liveness and the leader's
        followers updated: here, or by the loop in C): their events; the alive tracking of
        each one back starts again."""
        self.k = k
        self.roster.report(lost, back)
        for i in back:
            self.guard.forget(State, i)

    def _timed(self, late: float, loop: float) -> None:
        self.counters.overruns = self.clock.overruns
        if self.clock.period is not None and late > self.clock.period:
            self.counters.late_steps += 1
        self.counters.loop_us = round(loop * 1e6)
        self.counters.start_error_us = round(late * 1e6)

    def timing(self) -> TimingReport:
        """How this run kept time (start error in real time, loop time, overruns)."""
        return self.clock.report()

    def _telemetry(
        self, k: int, sigma: int, x_leader: float, answered: set[int], active: tuple[int, ...]
    ) -> StepTelemetry:
        return StepTelemetry(
            k=k,
            m=k // self.M,
            sigma=sigma,
            x_leader=x_leader,
            x=self.roster.reported(answered),
            n_prev=self.roster.n_prev.copy(),
            active=active,
            alive=tuple(i + 1 for i in self.leader.available),
            wall=time.time(),
            counters=self.counters.as_dict() | {"rejected": self.guard.rejected},
        )

    @property
    def answers(self) -> int:
        """STATE frames of operational modules taken, over the run."""
        return self.roster.answers

    def _answers(self, k: int) -> set[int]:
        """The modules that answered the SYNC of step k just sent (:mod:`.clock`'s budget)."""
        budget = self.clock.budget(self.out.sync_sent_at, self.out.syncs, self._heard)
        answered = self.listener.collect(k, budget, self.clock.keepalive)
        if self.boards is not None:
            self.boards.settle(self._heard())
            self.counters.lost_in_transit = self.boards.lost
        return answered

    def _heard(self) -> int:
        """Frames received that can be the boards': not what the guard drops for what the
        frame is alone (ID, length, CRC, ranges), which a board's sound frame never is."""
        c = self.counters
        return c.rx_frames - c.foreign_frames - c.error_frames - self.guard.undecoded

    # -- the run --------------------------------------------------------------------------------
    def finish(self) -> Trajectory:
        """Read x(K) with one more SYNC (nobody active) and return the run's trajectory."""
        k = self.k
        x_leader = float(np.float32(self.leader.final(k).x_leader))
        self.out.sync(k, [])
        final = self._telemetry(k, 0, x_leader, self._answers(k), ())
        for hook in self.hooks:
            if hook is not self.collector:
                hook(final)
        traj = self.collector.trajectory(final)
        traj.config = self.cfg.model_dump(mode="json")
        traj.warnings = list(self.system.warnings)
        return traj

    def verdict(self) -> str | None:
        """Why the run cannot be called a success (``None`` when it can): it was halted, no
        module ever answered, none was alive at the end, steps' telemetry was lost, or real
        time overran."""
        if self.halted is not None:
            return self.halted
        if self.counters.handoff_dropped:
            return (f"{self.counters.handoff_dropped} steps' telemetry lost: the thread that "
                    "reads the C loop's hand-off fell behind it")  # fmt: skip
        if self.k == 0:  # stopped before step 0: nothing to judge
            return None
        if self.answers == 0:
            return f"no module answered in {self.k} steps (are the boards on the bus and running?)"
        if not self.roster.liveness.alive:
            return f"every module was lost by the end (k = {self.k}); see the events"
        return self.clock.verdict(self.k)

    def _run(self, steps: int, stop: Callable[[], bool], signals: Wakeup) -> None:
        """The steps of :meth:`run`; in C, in stretches that the reader's thread delivers
        and calls back to stop or for the supervisor's watch (or on a signal)."""
        # (the reader's thread begins before the loop's is made real time, below it and
        # below the emulated boards, whose priority is one below the loop's)
        reader = None
        if self.loop is not None:
            loop = self.loop

            def look() -> None:
                silent_for = self.source.silent_for
                if stop() or self.watch.due(silent_for) or signals.rang():
                    loop.call_back()

            reader = Reader(self._deliver, below(self.cfg.gateway.realtime.priority, 2),
                            loop.clock.thread.housekeeping, look)  # fmt: skip
        self._reader = reader
        for note in self.clock.enter() + ([reader.note] if reader and reader.note else []):
            self.emit(Level.INFO, "realtime", note)
        try:
            while self.k < steps and not stop():
                if reader is None:  # (a step at a time, delivered at once)
                    self._steps(1, self._deliver)
                else:
                    self._steps(steps - self.k, reader.put)
                    reader.check()
        except HaltError as e:  # ends the run (safe state, the final states read), said
            self.halted = str(e)
            self.emit(Level.ERROR, "run_halted", f"the run cannot go on: {e}")
        finally:
            if reader is not None:  # (every step delivered before the last one's read)
                reader.close()
            self._reader = None

    def run(self, steps: int, stop: Callable[[], bool] = lambda: False) -> Trajectory:
        """start, ``steps`` steps (or until ``stop()``), finish, safe state; never leaves the
        modules running."""
        reason = "end of run"
        self._stop = stop
        try:
            for kind, w in self.said_first:
                self.emit(Level.WARNING, kind, w)
            self.start()
            with Wakeup(self.loop is not None) as signals:
                self._run(steps, stop, signals)
            if stop() or self.halted is not None:
                reason = "stopped" if self.halted is None else f"halted: {self.halted}"
            return self.finish()
        except BaseException as e:
            reason = f"{type(e).__name__}: {e}"
            raise
        finally:
            self.clock.leave()
            self.running = False
            self.safe_stop(reason)
            self.emit(Level.INFO, RUN_END, f"run ended at k = {self.k}: {reason}", k=self.k)
