"""The modules as the gateway knows them: what each said last (x_i(k) as its STATE carried it,
the input it applied, its NMT state and fault), which are alive (:class:`~thmas_hil.algorithm.
liveness.Liveness`), and bringing back those that are not operational (an NMT START at most
once per M steps, never while an operator's stop or safe holds or the supervisor is gone)."""

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from thmas_hil.algorithm.liveness import Liveness
from thmas_hil.apps.broadcast import Broadcaster
from thmas_hil.link.messages import Level
from thmas_hil.protocol.frames import Emcy, FaultCode, Heartbeat, NmtCommand, NmtState, State

Emit = Callable[..., None]


class Roster:
    """One gateway's view of its N modules."""

    def __init__(
        self, n_modules: int, M: int, lost_after: int, rejoin_after: int, out: Broadcaster,
        emit: Emit,
    ) -> None:  # fmt: skip
        self.N = n_modules
        self.M = M
        self.out = out
        self.emit = emit
        self.liveness = Liveness(list(range(1, n_modules + 1)), lost_after, rejoin_after)
        #: x_i as last heard (float32 values; NaN: never) and the inputs they applied
        self.x = np.full(n_modules, np.nan)
        self.n_prev = np.zeros(n_modules, dtype=np.int8)
        self.nmt: dict[int, NmtState] = {}
        #: changes of :attr:`nmt` (a mirror knows when to look)
        self.nmt_version = 0
        self.faults: dict[int, FaultCode] = {}
        #: STATE frames of operational modules taken, over the run
        self.answers = 0
        #: no automatic START (an operator's stop or safe holds; the supervisor is gone)
        self.paused: Callable[[], bool] = lambda: False
        self._restart_at: dict[int, int] = {}
        self._nobody = self._clipped = False

    def say_schedule(self, nobody: bool, clipped: bool, sigma: int, scheduled: int) -> None:
        """Events when nobody is alive to schedule, and when sigma is clipped to N_alive."""
        if nobody and not self._nobody:
            self.emit(
                Level.ERROR,
                "no_module_alive",
                "no module is alive: scheduling nobody until one answers again",
            )
        self._nobody = nobody
        if clipped and not self._clipped and not nobody:
            self.emit(
                Level.WARNING,
                "sigma_clipped",
                f"sigma = {sigma} clipped to N_alive = {scheduled}",
                sigma=scheduled,
            )
        self._clipped = clipped

    def on_state(self, st: State, k: int) -> bool:
        """A STATE of step k; whether it counts as the module's answer (it is operational)."""
        i = st.module - 1
        self.x[i] = st.x
        self.n_prev[i] = st.n_applied
        if not st.operational:
            self._restart(st.module, k, "safe" if st.safe else "not operational")
            return False
        self.answers += 1
        return True

    def on_heartbeat(self, hb: Heartbeat, k: int) -> bool:
        """A boot-up or heartbeat; whether the module booted (its alive counter tracking
        starts again)."""
        if self.nmt.get(hb.module) != hb.state:
            self.nmt[hb.module] = hb.state
            self.nmt_version += 1
        booted = hb.state == NmtState.BOOT_UP
        if booted:
            self.emit(Level.INFO, "module_boot", f"module {hb.module} booted", module=hb.module)
        if hb.state in (NmtState.PRE_OPERATIONAL, NmtState.STOPPED):
            self._restart(hb.module, k, hb.state.name.lower())
        return booted

    def on_emcy(self, em: Emcy, k: int) -> None:
        """An emergency: a fault of the board's own begins (its watchdog, ...) or ends."""
        if em.error_code == self.faults.get(em.module, FaultCode.NONE):
            return
        self.faults[em.module] = em.error_code
        if em.error_code != FaultCode.NONE:
            self.emit(
                Level.WARNING,
                "module_fault",
                f"module {em.module} reports {em.error_code.name} "
                f"(EMCY 0x{em.error_code:04X}, {em.nmt_state.name.lower()})",
                module=em.module,
                fault=em.error_code.name,
            )
        if em.nmt_state == NmtState.SAFE:
            self._restart(em.module, k, "safe")

    def _restart(self, module: int, k: int, why: str) -> None:
        """Bring a module that is not operational back, at most once per M steps (a START the
        bus refused is tried again at the next step)."""
        if self.paused() or k - self._restart_at.get(module, -self.M) < self.M:
            return
        if self.out.command(NmtCommand.START, module):
            self._restart_at[module] = k
            self.emit(
                Level.INFO,
                "module_restart",
                f"module {module} was {why}: NMT START sent",
                module=module,
            )

    def report(self, lost: list[int], back: list[int]) -> None:
        """The events of the modules newly lost and of those back, once a step's answers
        went into the liveness (the gateway's step, or the loop's in C)."""
        for i in lost:
            self.emit(
                Level.WARNING,
                "module_lost",
                f"module {i} missed {self.liveness.lost_after} states: out of Phi",
                module=i,
            )
        for i in back:
            self.emit(
                Level.INFO,
                "module_rejoined",
                f"module {i} answered {self.liveness.rejoin_after} steps: back in Phi",
                module=i,
            )

    def reported(self, answered: set[int]) -> NDArray[np.float64]:
        """x_i as heard this step; NaN for the modules that did not answer."""
        x = np.full(self.N, np.nan)
        idx = [i - 1 for i in answered]
        x[idx] = self.x[idx]
        return x
