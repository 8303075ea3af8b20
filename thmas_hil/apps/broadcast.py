"""What the leader puts on the bus: REF and GAIN (the higher layer's decisions in force, on
change and every M steps), SYNC (the active set q(k) of each step) and NMT commands, each
through the :class:`~thmas_hil.apps.sender.Sender` (retries with backoff, never raises), with
their alive counters. NMT goes to the system's modules node by node (CiA 301's node 0 would
reach every node on the bus, another system's too); safe state is the E2E-protected SAFE."""

import time

from thmas_hil.algorithm.topology import Topology
from thmas_hil.apps.sender import Sender
from thmas_hil.link.messages import Action
from thmas_hil.protocol.frames import (
    ALIVE_MODULO,
    M_MODULO,
    Gain,
    Nmt,
    NmtCommand,
    Reference,
    Safe,
    sync_frames,
    topology_code,
)


class Broadcaster:
    """The gateway's frames out (one per gateway)."""

    def __init__(
        self, sender: Sender, n_modules: int, M: int, topology: Topology, quantised: bool
    ) -> None:
        self.sender = sender
        self.N = n_modules
        self.M = M
        self.topology = topology_code(topology.name)
        self.quantised = quantised
        self._last_ref: tuple[float, int] | None = None
        self._last_gain: float | None = None
        self._ref_alive = 0
        self._gain_alive = 0
        #: monotonic time when the last step's SYNC had been sent, and SYNC frames sent so far
        #: (the emulated boards count those they handled: :mod:`thmas_hil.transport.evidence`)
        self.sync_sent_at = 0.0
        self.syncs = 0

    def parameters(self, k: int, x_leader: float, sigma: int, k_fb: float) -> None:
        """REF and GAIN at step k: each when it changed, and both every M steps (eqs. 3-6:
        what the boards hear of the leader)."""
        periodic = k % self.M == 0
        if periodic or self._last_ref != (x_leader, sigma):
            self._reference(k, x_leader, sigma)
        if periodic or self._last_gain != k_fb:
            self._gain_alive = (self._gain_alive + 1) % ALIVE_MODULO
            self.sender.send(Gain(k_fb, self.N, self.topology, self.quantised, self._gain_alive))
            self._last_gain = k_fb

    def state(self) -> tuple[tuple[float, int] | None, float | None, int, int]:
        """What decides the next REF and GAIN: the last REF's (x_L, sigma) and GAIN's k_fb
        (``None``: none yet) and their alive counters (a loop in C takes it on, gives it back
        with :meth:`restore`)."""
        return self._last_ref, self._last_gain, self._ref_alive, self._gain_alive

    def restore(
        self, ref: tuple[float, int] | None, gain: float | None, ref_alive: int, gain_alive: int
    ) -> None:
        """The state of :meth:`state`, as a loop in C left it."""
        self._last_ref, self._last_gain = ref, gain
        self._ref_alive, self._gain_alive = ref_alive, gain_alive

    def keepalive(self, k: int) -> bool:
        """REF again (same values, the next alive counter) while a step waits: the boards see
        a live gateway. False before the first REF."""
        if self._last_ref is None:
            return False
        self._reference(k, *self._last_ref)
        return True

    def _reference(self, k: int, x_leader: float, sigma: int) -> None:
        self._ref_alive = (self._ref_alive + 1) % ALIVE_MODULO
        self.sender.send(Reference(x_leader, (k // self.M) % M_MODULO, sigma, self._ref_alive))
        self._last_ref = (x_leader, sigma)

    def sync(self, k: int, active: tuple[int, ...] | list[int]) -> None:
        """SYNC of step k with the active set q(k) (module ids), every segment."""
        for seg in sync_frames(k, active, self.N):
            self.syncs += self.sender.send(seg)
        self.sync_sent_at = time.monotonic()

    def command(self, command: NmtCommand, module: int = 0) -> bool:
        """An NMT command to ``module`` (0: each module of the system); whether the bus took
        every frame."""
        modules = [module] if module else range(1, self.N + 1)
        node = self.sender.codec.node
        return all([self.sender.send(Nmt(command, node(m))) for m in modules])

    def act(self, action: Action) -> str:
        """An operator's action to every module: NMT START or STOP, or SAFE; what was sent."""
        if action == Action.SAFE:
            self.safe()
            return "SAFE"
        command = NmtCommand.START if action == Action.START else NmtCommand.STOP
        self.command(command)
        return f"NMT {command.name}"

    def safe(self, module: int = 0) -> bool:
        """Safe state for ``module`` (0: every module of the system); whether the bus took it."""
        return self.sender.send(Safe(module))
