"""How the gateway keeps time: lockstep or real time, one strategy object each.

A strategy says when a step may begin (:meth:`admit`: lockstep waits for whatever paces it,
the recorder of ``thmas-hil run`` or a supervisor deciding as the telemetry comes), when its
frames go out (:meth:`pace`: real time waits for the period), how long the step
waits for its answers (:meth:`budget`), how often REF is repeated meanwhile (``keepalive``),
whether a step is held while the supervisor is gone (``holds``), and how the run kept time
(:meth:`report`, and :meth:`verdict`: a real-time run that overran too often failed). The two
differ in what time counts:

- **Real time** is the wall clock: a step has its period, and an answer after it is late.
- **Lockstep** charges the boards only with time they are to blame for. Each wait in receive
  counts at most what it asked for, so a stall of the gateway's own process (it did not run)
  is never the boards' fault; and when the rig emulates the boards (evidence from
  :mod:`thmas_hil.transport.evidence`), a wait counts only while they had nothing left to do,
  or had halted. A busy host then never makes an emulated board late or lost, while a board
  that really stopped (SIGSTOP, killed, a scripted drop-out) is, once the gateway has waited
  ``gateway.step_timeout`` for it in charged time. Real boards on a real bus are charged the
  wall clock, less the gateway's own stalls.
"""

import math
import time
from collections.abc import Callable
from typing import Protocol

from thmas_hil.apps.pacing import Pacer, StepTimes, TimingReport
from thmas_hil.apps.realtime import RealtimeThread
from thmas_hil.config import Config, RealtimeConfig
from thmas_hil.errors import ConfigError
from thmas_hil.protocol.bustime import BitRates, RoundTrip, loop_floor, step_bus_time
from thmas_hil.protocol.codec import Codec
from thmas_hil.transport.evidence import BoardsEvidence

#: lockstep waits in receive for at most this long at a time (s), so that a stall of the
#: gateway's own process shows as a wait that took longer than it asked for
SLICE = 0.05
#: a real-time run with more overruns than this share of its steps did not keep its period
OVERRUN_SHARE = 0.01
#: real time decides a period boundary this long (s) before it: a command for period m counts
#: if it is there by then (the decision is taken off the loop's path, by the thread that
#: delivers the steps' telemetry)
AHEAD = 0.005
#: real time waits for a step's answers until this share of the period is left: what the
#: step does after them (who is alive, its hand-off, the next step's leader) then fits before
#: the next one is due, and a module that does not answer costs no overrun
GUARD_SHARE = 0.2


class Budget(Protocol):
    """One step's wait for its answers."""

    @property
    def expired(self) -> bool:
        """Whether the boards have had their time."""

    def next_wait(self, cap: float) -> float:
        """How long the next receive may wait (s), at most ``cap``."""

    def waited(self, asked: float, elapsed: float) -> None:
        """A receive that asked for ``asked`` s returned after ``elapsed`` s."""

    def grace(self, seconds: float) -> None:
        """Every live module answered: wait at most ``seconds`` more (for lost ones)."""


class ChargedBudget:
    """Lockstep's budget: ``limit`` s of waiting that the boards are to blame for."""

    def __init__(
        self,
        limit: float,
        boards: BoardsEvidence | None,
        sent_at: float,
        syncs: int,
        heard: Callable[[], int],
    ) -> None:
        self.left = limit
        self.boards = boards
        self.sent_at = sent_at
        self.syncs = syncs
        self.heard = heard

    @property
    def expired(self) -> bool:
        return self.left <= 0.0

    def next_wait(self, cap: float) -> float:
        return max(min(self.left, cap, SLICE), 0.0)

    def waited(self, asked: float, elapsed: float) -> None:
        charge = min(asked, elapsed)
        # (a wait shorter than a millisecond is charged as it is: no evidence needed)
        if (
            charge > 1e-3
            and self.boards is not None
            and self.boards.behind(self.sent_at, self.syncs, self.heard())
        ):
            return  # runnable with work left, or their answers on the way: the host's doing
        self.left -= charge

    def grace(self, seconds: float) -> None:
        self.left = min(self.left, seconds)


class DeadlineBudget:
    """Real time's budget: until a deadline (:meth:`RealTime.budget`), by the wall clock;
    until ``polled`` the answers are polled for, not waited for asleep."""

    def __init__(self, deadline: float, polled: float) -> None:
        self.deadline = deadline
        self.polled = polled

    @property
    def expired(self) -> bool:
        return time.perf_counter() >= self.deadline

    def next_wait(self, cap: float) -> float:
        now = time.perf_counter()
        return 0.0 if now < self.polled else max(min(self.deadline - now, cap), 0.0)

    def waited(self, asked: float, elapsed: float) -> None:
        pass

    def grace(self, seconds: float) -> None:
        self.deadline = min(self.deadline, time.perf_counter() + seconds)


class Pace(Protocol):
    """What a lockstep loop waits for before a step: the recorder of ``thmas-hil run``
    keeping up, a supervisor's decision of the period that begins."""

    def wait_for(self, k: int, stop: Callable[[], bool]) -> None:
        """Return once step ``k`` may start (raises when the other side failed)."""


class Lockstep:
    """The next step as soon as every live module answered (and what paces it is ready)."""

    mode = "lockstep"
    #: the step is held while the supervisor is gone (the states do not move)
    holds = True

    def __init__(self, step_timeout: float, keepalive: float, boards: BoardsEvidence | None):
        self.step_timeout = step_timeout
        #: REF is repeated this often (s) while a step waits: the boards see a live gateway
        self.keepalive = keepalive
        self.boards = boards
        #: what each step waits for first (:class:`Pace`), in order
        self.paced_by: list[Pace] = []
        self.period: float | None = None
        self.overruns = 0
        self.times = StepTimes()
        self.warnings: list[str] = []

    def enter(self) -> list[str]:
        """Before step 0 (nothing to set up)."""
        return []

    def leave(self) -> None:
        pass

    def admit(self, k: int, stop: Callable[[], bool]) -> None:
        """Step k may begin once what paces the loop is ready (its recorder has kept up, the
        decision of the period it begins is there)."""
        for pace in self.paced_by:
            pace.wait_for(k, stop)

    def pace(self, k: int, stop: Callable[[], bool]) -> float:
        return 0.0

    def ahead(self, M: int) -> int:
        """Lockstep decides a boundary at it: the supervisor may decide from the steps just
        before (and is waited for, see :class:`Pace`)."""
        return 0

    def budget(self, sent_at: float, syncs: int, heard: Callable[[], int]) -> Budget:
        """A step's wait, for the answers to what was sent by ``sent_at`` (``syncs`` SYNCs in
        all; ``heard``: how many frames of the boards the gateway has received)."""
        return ChargedBudget(self.step_timeout, self.boards, sent_at, syncs, heard)

    def report(self) -> TimingReport:
        """How the loop kept time (its loop time per step)."""
        return self.times.report(None, 0)

    def verdict(self, steps: int) -> str | None:
        """Lockstep keeps no period: nothing to fail."""
        return None


class RealTime:
    """A fixed period (sleep-then-spin); overruns counted, never made up for. The loop runs as
    Linux real-time practice has it (:class:`~thmas_hil.apps.realtime.RealtimeThread`)."""

    mode = "realtime"
    holds = False
    keepalive = math.inf

    def __init__(self, period: float, realtime: RealtimeConfig) -> None:
        self.thread = RealtimeThread(realtime)
        self.pacer = Pacer(period, self.thread.housekeeping)
        self.period: float | None = period
        #: how long before the next step is due a step's answers stop being waited for (s)
        self.guard = GUARD_SHARE * period
        self.times = StepTimes()
        #: said before step 0 (a period that only worst-case bit stuffing overflows)
        self.warnings: list[str] = []

    @classmethod
    def checked(
        cls, period: float, key: str, realtime: RealtimeConfig, codec: Codec, n_modules: int,
        rates: BitRates | None, configured: BitRates, trip: RoundTrip,
    ) -> "RealTime":  # fmt: skip
        """The clock of ``period`` s, refused (:class:`ConfigError` naming ``key``) when the bus
        cannot carry a step's frames at ``rates`` (``None``: a bus without wire time; the
        ``configured`` rates then count the frames) or the loop measurably needs longer here
        (``trip``: a frame's encode + decode on the path that carries them)."""
        clock = cls(period, realtime)
        bus = step_bus_time(codec, n_modules, rates or configured)
        if rates is not None:
            refusal, warning = bus.verdict(period)
            if refusal is not None:
                raise ConfigError(f"{key} = {period:g} s: {refusal}", key=key)
            if warning is not None:
                clock.warnings.append(f"{key} = {period:g} s: {warning}")
        floor = loop_floor(trip, bus.frames)
        if period < floor:
            raise ConfigError(
                f"{key} = {period:g} s: the gateway's loop needs at least {floor * 1e6:.0f} us "
                f"a step for {bus.frames} frames on this machine (measured: encoding and "
                f"decoding them {trip.where}); use a longer period or lockstep",
                key=key,
            )
        return clock

    @property
    def overruns(self) -> int:
        return self.pacer.overruns

    def enter(self) -> list[str]:
        """The loop thread made real time (what was done, or refused); the pace begins with
        the first step (:meth:`Pacer.wait`)."""
        return self.thread.enter()

    def leave(self) -> None:
        self.thread.leave()

    def admit(self, k: int, stop: Callable[[], bool]) -> None:
        """Every step begins in its period: nothing to wait for before it."""

    def pace(self, k: int, stop: Callable[[], bool]) -> float:
        return self.pacer.wait()

    def ahead(self, M: int) -> int:
        """How many steps before a boundary its decision is taken (once the step that many
        before it is done): :data:`AHEAD` of time, at least 1, at most the period's M."""
        return min(M, max(1, math.ceil(AHEAD / self.pacer.period - 1e-9)))

    def budget(self, sent_at: float, syncs: int, heard: Callable[[], int]) -> Budget:
        """Until :attr:`guard` before the next step is due (now, if that has passed); for the
        pacer's spin after ``sent_at`` the answers are polled for (a thread woken by a frame
        runs tens of microseconds after it came here, as long as twelve answers take)."""
        return DeadlineBudget(self.pacer.deadline() - self.guard, sent_at + self.pacer.spin)

    def report(self) -> TimingReport:
        """Start error, loop time per step and overruns."""
        return self.times.report(self.period, self.overruns)

    def verdict(self, steps: int) -> str | None:
        """Why the run did not keep its period (more than 1 % of its steps overran)."""
        if self.overruns > OVERRUN_SHARE * max(steps, 1):
            return (
                f"the loop did not keep its period: {self.overruns} of {steps} steps "
                f"overran; {self.report()}"
            )
        return None


StepClock = Lockstep | RealTime


def clock_for(
    cfg: Config,
    mode: str,
    codec: Codec,
    rates: BitRates | None,
    boards: BoardsEvidence | None,
    trip: RoundTrip,
) -> StepClock:
    """The strategy of ``mode`` for ``cfg``'s gateway (real time checked against the bus and
    the loop's floor on the path ``trip`` measures: :meth:`RealTime.checked`)."""
    gw = cfg.gateway
    if mode != "realtime":
        return Lockstep(gw.step_timeout, cfg.modules.watchdog / 4, boards)
    key = "gateway.period" if gw.period else "system.Ts"
    configured = BitRates(cfg.can.bitrate, cfg.can.data_bitrate)
    return RealTime.checked(period_of(cfg), key, gw.realtime, codec, cfg.system.N, rates,
                            configured, trip)  # fmt: skip


def period_of(cfg: Config) -> float:
    """The real-time period of ``cfg``'s gateway (s): ``gateway.period``, else ``system.Ts``."""
    return cfg.gateway.period or cfg.system.Ts
