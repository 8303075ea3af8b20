"""How the gateway keeps time: lockstep or real time, one strategy object each.

A strategy says how a step starts (:meth:`pace`: real time waits for the period, lockstep for
whatever must keep up with it, such as the recorder of ``thmas-hil run``) and how long the step
waits for its answers (:meth:`budget`). The two differ in what time counts:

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

from thmas_hil.apps.pacing import Pacer
from thmas_hil.transport.evidence import BoardsEvidence

#: lockstep waits in receive for at most this long at a time (s), so that a stall of the
#: gateway's own process shows as a wait that took longer than it asked for
SLICE = 0.05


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
        self, limit: float, boards: BoardsEvidence | None, sent_at: float, syncs: int
    ) -> None:
        self.left = limit
        self.boards = boards
        self.sent_at = sent_at
        self.syncs = syncs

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
            and self.boards.behind(self.sent_at, self.syncs)
        ):
            return  # they are runnable with work left: the host's doing, not theirs
        self.left -= charge

    def grace(self, seconds: float) -> None:
        self.left = min(self.left, seconds)


class DeadlineBudget:
    """Real time's budget: until the next step is due, by the wall clock."""

    def __init__(self, deadline: float) -> None:
        self.deadline = deadline

    @property
    def expired(self) -> bool:
        return time.perf_counter() >= self.deadline

    def next_wait(self, cap: float) -> float:
        return max(min(self.deadline - time.perf_counter(), cap), 0.0)

    def waited(self, asked: float, elapsed: float) -> None:
        pass

    def grace(self, seconds: float) -> None:
        self.deadline = min(self.deadline, time.perf_counter() + seconds)


class Downstream(Protocol):
    """What must keep up with a lockstep loop (the recorder of ``thmas-hil run``)."""

    def wait_for(self, k: int, stop: Callable[[], bool]) -> None:
        """Return once step ``k`` may start (raises when the consumer failed)."""


class Lockstep:
    """The next step as soon as every live module answered (and the downstream keeps up)."""

    mode = "lockstep"
    #: the step is held while the supervisor is gone (the states do not move)
    holds = True

    def __init__(self, step_timeout: float, keepalive: float, boards: BoardsEvidence | None):
        self.step_timeout = step_timeout
        #: REF is repeated this often (s) while a step waits: the boards see a live gateway
        self.keepalive = keepalive
        self.boards = boards
        self.downstream: Downstream | None = None
        self.period: float | None = None
        self.overruns = 0

    def pace(self, k: int, stop: Callable[[], bool]) -> float:
        if self.downstream is not None:
            self.downstream.wait_for(k, stop)
        return 0.0

    def budget(self, sent_at: float, syncs: int) -> Budget:
        return ChargedBudget(self.step_timeout, self.boards, sent_at, syncs)


class RealTime:
    """A fixed period (sleep-then-spin); overruns counted, never made up for."""

    mode = "realtime"
    holds = False
    keepalive = math.inf

    def __init__(self, pacer: Pacer) -> None:
        self.pacer = pacer
        self.period: float | None = pacer.period

    @property
    def overruns(self) -> int:
        return self.pacer.overruns

    def pace(self, k: int, stop: Callable[[], bool]) -> float:
        return self.pacer.wait()

    def budget(self, sent_at: float, syncs: int) -> Budget:
        return DeadlineBudget(time.perf_counter() + max(self.pacer.remaining(), 0.0))


StepClock = Lockstep | RealTime
