"""Real-time hygiene for the gateway's loop thread, as Linux real-time practice does it
(rt-tests' cyclictest is the anchor): SCHED_FIFO priority, locked memory, optional CPU
affinity, and the garbage collector kept off the hot loop (heap frozen after setup, young
objects collected only in the pacer's slack).

Each measure is applied when permitted; what was refused is said in one line, never raised
(a laptop without real-time rights still runs, only less punctually).
"""

import ctypes
import gc
import os
from dataclasses import dataclass, field

from thmas_hil.apps.hygiene import libc
from thmas_hil.config import RealtimeConfig

#: mlockall flags; ONFAULT (Linux >= 4.4) locks pages as they are touched instead of faulting
#: in every mapped page at once (Zenoh's and python-can's threads reserve large stacks and
#: arenas: prefaulting them made a gateway's resident memory 1.6 GB)
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


def below(priority: int | None, levels: int) -> int | None:
    """The SCHED_FIFO priority ``levels`` below ``priority`` (the threads that serve the loop:
    emulated boards one below, the hand-off's reader two); ``None`` without a priority or
    room below it."""
    return priority - levels if priority is not None and priority > levels else None


@dataclass
class RealtimeThread:
    """The calling thread made real time by :meth:`enter`, put back by :meth:`leave`."""

    rt: RealtimeConfig
    #: what was applied and what was refused, one line each
    notes: list[str] = field(default_factory=list)
    _policy: tuple[int, int] | None = None
    _affinity: set[int] | None = None
    _locked: bool = False
    _gc: bool = False

    def enter(self) -> list[str]:
        rt = self.rt
        if rt.priority is not None:
            try:
                old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.priority))
                self._policy = old
                self.notes.append(f"loop thread at SCHED_FIFO priority {rt.priority}")
            except (PermissionError, OSError) as e:
                self.notes.append(
                    f"SCHED_FIFO priority {rt.priority} not permitted ({e.strerror}): the loop "
                    "runs at normal priority (needs root, CAP_SYS_NICE or an rtprio limit)"
                )
        if rt.cpus is not None:
            try:
                self._affinity = os.sched_getaffinity(0)
                os.sched_setaffinity(0, rt.cpus)
                self.notes.append(f"loop thread on CPU {','.join(map(str, rt.cpus))}")
            except OSError as e:
                self._affinity = None
                self.notes.append(f"gateway.realtime.cpus {rt.cpus} refused ({e.strerror})")
        if rt.lock_memory:
            c = libc()
            if c is not None and c.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0:
                self._locked = True
                self.notes.append("memory locked (mlockall)")
            else:
                err = ctypes.get_errno()
                self.notes.append(
                    f"mlockall refused ({os.strerror(err) if err else 'no libc'}): pages may "
                    "fault in the loop (raise RLIMIT_MEMLOCK or run as root)"
                )
        if rt.gc_in_slack:
            gc.collect()
            gc.freeze()  # setup's objects are never scanned again
            gc.disable()
            self._gc = True
            self.notes.append("garbage collector off the loop (heap frozen, collected in slack)")
        return self.notes

    def housekeeping(self) -> None:
        """The pacer's slack: the collection the interpreter would have made by now (the
        oldest generation whose count passed its threshold), so garbage of every age is
        still collected, only never inside a step."""
        if not self._gc:
            return
        counts, limits = gc.get_count(), gc.get_threshold()
        for generation in (2, 1, 0):
            if counts[generation] > limits[generation]:
                gc.collect(generation)
                return

    def leave(self) -> None:
        if self._gc:
            gc.enable()
            gc.unfreeze()
            self._gc = False
        if self._locked:
            c = libc()
            if c is not None:
                c.munlockall()
            self._locked = False
        if self._affinity is not None:
            os.sched_setaffinity(0, self._affinity)
            self._affinity = None
        if self._policy is not None:
            os.sched_setscheduler(0, self._policy[0], os.sched_param(self._policy[1]))
            self._policy = None
