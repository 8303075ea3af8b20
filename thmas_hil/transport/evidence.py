"""Evidence, not the wall clock, of whether the other side of a rig could have acted.

On a busy host one thread or process of a rig can wait seconds for the CPU while the other
runs; a wall-clock timeout then blames a healthy board (or a healthy gateway). Where both sides
are ours (the boards a rig emulates, in a thread or a process of their own), each side tells
the other what it has done instead:

- :class:`RackProgress`, shared memory written by the boards' rack: when it last found its
  receive queue empty *after having handled everything before* (so every frame sent before that
  moment has been handled and answered), how many SYNC frames it has handled, when its
  earliest delayed answer falls due, and how many frames it has sent (and when it last did).
  The gateway charges waiting time to the boards only while they have nothing left to do and
  nothing they sent is still on its way (a busy kernel delivers a frame late: its soft
  interrupts wait for the CPU like any process).
- :func:`process_halted`: whether a process is stopped (SIGSTOP), ended or gone, read from
  ``/proc``. A halted side is charged: that is a board (or gateway) that really stopped.

Real boards on a real bus give no such evidence: there the wall clock is right, less the
gateway's own stalls (see :mod:`thmas_hil.apps.waiting`).
"""

import ctypes
import logging
import math
import mmap
import multiprocessing
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

#: /proc states of a process that cannot act: stopped, traced-stopped, zombie, dead
HALTED_STATES = frozenset("TtZX")
#: a SYNC that the rack has not seen this long (s) after it was sent, while the rack was idle,
#: was lost on the way (a kernel bus delivers in microseconds, but a busy kernel may delay
#: its soft interrupts): waiting is charged again
TRANSIT = 5.0

log = logging.getLogger(__name__)


def process_halted(pid: int) -> bool:
    """Whether process ``pid`` is stopped, ended or gone (its ``/proc/<pid>/stat`` state)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return True
    # the state follows the command name, which is in parentheses and may hold anything
    state = stat[stat.rfind(b")") + 2 : stat.rfind(b")") + 3].decode("ascii", "replace")
    return state in HALTED_STATES


#: RackProgress's five doubles at the start (drained, owes, synced, sent, sent at)
FRESH = (-math.inf, math.inf, 0.0, 0.0, -math.inf)


class RackProgress:
    """How far emulated boards have got: five doubles in shared memory (a thread rack, a
    process rack and the C boards' own program alike), written by the rack, read by the
    gateway. Single aligned 8-byte stores: no lock needed on the platforms this runs on."""

    def __init__(self, values: "ctypes.Array[ctypes.c_double] | None" = None) -> None:
        self._v = multiprocessing.RawArray(ctypes.c_double, FRESH) if values is None else values

    @classmethod
    def in_file(cls) -> tuple["RackProgress", int]:
        """Progress in a memory file of its own, for a program that inherits its descriptor
        (returned; the caller closes it) and maps it: the C boards' program (``--progress``)."""
        fd = os.memfd_create("thmas-rack-progress")
        size = len(FRESH) * ctypes.sizeof(ctypes.c_double)
        os.ftruncate(fd, size)
        values = (ctypes.c_double * len(FRESH)).from_buffer(mmap.mmap(fd, size))
        values[:] = list(FRESH)
        return cls(values), fd

    # -- the rack's side -------------------------------------------------------------------
    def drained(self, since: float) -> None:
        """Every frame that reached the rack before monotonic time ``since`` is handled and
        answered (``since`` is taken before a receive that then found nothing)."""
        self._v[0] = since

    def owes(self, due: float) -> None:
        """The earliest delayed answer falls due at ``due`` (monotonic s; inf: none)."""
        self._v[1] = due

    def synced(self, count: int) -> None:
        """``count`` more SYNC frames handled."""
        self._v[2] += count

    def sending(self, sound: bool) -> None:
        """One more frame about to be handed to the bus, counted when ``sound`` (it passes a
        receiver's checks as the board's: a frame a fault corrupted does not). Counted before
        it is sent, so that the gateway never hears a frame not yet counted."""
        self._v[3] += sound
        self._v[4] = time.monotonic()

    def refused(self, sound: bool) -> None:
        """The bus refused the frame just counted by :meth:`sending`."""
        self._v[3] -= sound

    # -- the gateway's side -----------------------------------------------------------------
    def behind(self, sent_at: float, syncs: int) -> bool:
        """Whether the boards still have something to do of what was sent to them by
        monotonic time ``sent_at`` (``syncs`` SYNC frames in all): not drained since, a SYNC
        not yet handled (unless lost on the way), or a delayed answer overdue."""
        drained, due, handled, _, _ = self._v
        if drained < sent_at or due <= time.monotonic():
            return True
        return handled < syncs and drained < sent_at + TRANSIT

    def frames_sent(self) -> tuple[int, float]:
        """How many frames the rack has sent, and when it sent the last (monotonic s)."""
        return int(self._v[3]), self._v[4]


@dataclass
class BoardsEvidence:
    """What the gateway knows of the boards a rig emulates: their progress, and whether their
    thread or process has halted (then waiting for them is charged to them)."""

    progress: RackProgress
    halted: Callable[[], bool]
    #: frames the rack sent that never reached the gateway: written off once the rack has
    #: sent nothing for TRANSIT s (a frame dropped on the way, or filtered out)
    lost: int = 0
    #: frames heard as the boards' that they never sent: another node on their IDs whose
    #: frames pass the CRC (1 random frame in 256); taken off as soon as they show (more
    #: heard than sent), so that they hide no frame on its way for long
    foreign: int = 0

    @classmethod
    def of_process(cls, progress: RackProgress, pid: int) -> "BoardsEvidence":
        """The evidence of boards in process ``pid`` (a rack's, or the C boards' program):
        halted when that process is (:func:`process_halted`)."""
        return cls(progress, lambda: process_halted(pid))

    def behind(self, sent_at: float, syncs: int, heard: int) -> bool:
        """Whether a wait for the boards since ``sent_at`` (``syncs`` SYNC frames sent by
        then; ``heard``: frames of the boards the gateway has received in all) is the host's
        doing (they are runnable and have work left, or what they sent is on its way), not
        theirs."""
        busy = self.progress.behind(sent_at, syncs) or self._in_transit(heard)
        return busy and not self.halted()

    def settle(self, heard: int) -> None:
        """``heard`` frames of the boards received in all, at the end of a step: what was
        heard beyond what they sent was another node's (see :attr:`foreign`)."""
        self._missing(heard, self.progress.frames_sent()[0])

    def _missing(self, heard: int, sent: int) -> int:
        missing = sent - self.lost - heard + self.foreign
        if missing < 0:
            self.foreign -= missing
            return 0
        return missing

    def _in_transit(self, heard: int) -> bool:
        sent, last = self.progress.frames_sent()
        missing = self._missing(heard, sent)
        if missing == 0:
            return False
        if time.monotonic() - last < TRANSIT:
            return True
        self.lost += missing
        log.warning(
            "%d frames the boards sent never reached the gateway (written off after %.0f s)",
            missing,
            TRANSIT,
        )
        return False
