"""Whether the higher layer is there: a gateway whose supervisor has been gone for
``gateway.supervisor_timeout`` puts every module in safe state until it is back, then starts
them again (unless an operator's stop or safe holds). The decisions it sent ahead hold
meanwhile; the clock says whether the step is held too (lockstep: the states do not move, so
the run stays the simulation's; real time steps on with no module active)."""

import time
from collections.abc import Callable

from thmas_hil.apps.broadcast import Broadcaster
from thmas_hil.apps.roster import Emit
from thmas_hil.apps.sender import BusCounters
from thmas_hil.link.messages import Level

#: how long a held step sleeps between looks for the supervisor (s)
HOLD_POLL = 0.05


class SupervisorWatch:
    """Looked at before every step (an attribute read of the command source while all is
    well)."""

    def __init__(
        self, timeout: float | None, out: Broadcaster, counters: BusCounters, emit: Emit
    ) -> None:
        self.timeout = timeout
        self.out = out
        self.counters = counters
        self.emit = emit
        #: the supervisor is gone past the timeout (the modules are in safe state)
        self.lost = False
        self._lost_at = 0.0

    def due(self, silent_for: Callable[[], float | None]) -> bool:
        """Whether :meth:`before_step` has something to do: the supervisor gone past the
        timeout, or back."""
        if self.timeout is None:
            return False
        silence = silent_for()
        return silence is None if self.lost else silence is not None and silence > self.timeout

    def before_step(
        self,
        k: int,
        silent_for: Callable[[], float | None],
        holds: bool,
        stop: Callable[[], bool],
        start: Callable[[], None],
    ) -> None:
        """Step k is about to start: ``silent_for()`` is how long the supervisor has been
        gone (None: there); with ``holds`` the step waits for it (or for ``stop()``);
        ``start`` brings the modules back when it is."""
        if self.timeout is None or not self.due(silent_for):
            return
        silence = silent_for()
        if not self.lost and silence is not None and silence > self.timeout:
            self.lost = True
            self.counters.supervisor_gaps += 1
            self._lost_at = time.monotonic() - silence
            self.out.safe()
            self.emit(
                Level.ERROR,
                "supervisor_lost",
                f"no supervisor for {silence:.1f} s (gateway.supervisor_timeout = "
                f"{self.timeout:g} s): every module in safe state until it is back"
                + (f"; step k = {k} held" if holds else ""),
            )
            while holds and silent_for() is not None and not stop():
                time.sleep(HOLD_POLL)
        if self.lost and silent_for() is None:
            self.lost = False
            away = time.monotonic() - self._lost_at
            self.emit(
                Level.WARNING,
                "supervisor_back",
                f"the supervisor is back at k = {k} after {away:.1f} s away (modules in safe "
                + ("state, step held)" if holds else "state)"),
                away_s=round(away, 3),
            )
            start()
