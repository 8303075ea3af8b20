"""What every emulated module board is to the rack that drives it: a CAN node. Raw frames in,
raw frames out, its own checks of what it hears (as a board behind a CAN controller), timers
run when it is told the time. The Python reference (:class:`firmware_model.board.ModuleBoard`)
and the C core in this process (:class:`firmware_model.cboard.CBoard`) are both a
:class:`Board`, made from one :class:`BoardSpec`."""

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cache
from typing import ClassVar

import can

from thmas_hil.algorithm.plant import Plant
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import FaultCode, NmtState

#: a fault injector's view of the measurement: x_i as measured, from x_i and the step index
Measure = Callable[[float, int], float]


@dataclass(frozen=True)
class BoardSpec:
    """How one board's firmware is set up (``modules.*`` of the config, resolved)."""

    module: int
    n_modules: int
    x0: float
    plant: Plant
    #: seconds without a valid SYNC (or REF, NMT) before entering safe state
    watchdog: float
    #: seconds between CANopen heartbeats (object 1017h holds it in ms)
    heartbeat: float
    autostart: bool = False
    id_offset: int = 0
    #: a CAN FD network (``can.fd``): the protocol's own frames are CAN FD frames
    fd: bool = False

    @property
    def codec(self) -> Codec:
        """The codec of its system's frames (one per system for all its boards)."""
        return _codec(self.n_modules, self.id_offset, self.fd)


@cache
def _codec(n_modules: int, id_offset: int, fd: bool) -> Codec:
    """One codec per system (its frame layouts compiled once)."""
    return Codec(n_modules, id_offset, fd=fd)


@dataclass
class BoardCounters:
    """What a board counts about its own life (the same for every implementation)."""

    steps: int = 0
    active_steps: int = 0
    neighbour_missing: int = 0
    ignored_states: int = 0
    watchdog_trips: int = 0
    segments_out_of_order: int = 0
    sync_rejected: int = 0
    out_of_range: int = 0
    #: frames its checks took, and those they dropped (by reason)
    accepted: int = 0
    alive_gaps: int = 0
    rejected: dict[str, int] = field(default_factory=dict)


class Board(ABC):
    """One module board (see the module's docstring)."""

    #: the implementation's name, as ``modules.impl`` says it
    impl: ClassVar[str]

    def __init__(self, spec: BoardSpec, measure: Measure | None = None) -> None:
        self.spec = spec
        self.module = spec.module
        self._measure = measure

    @abstractmethod
    def boot(self, now: float) -> list[can.Message]:
        """Power-on: boot-up, then pre-operational (or operational with autostart)."""

    @abstractmethod
    def receive(self, msg: can.Message, now: float) -> list[can.Message]:
        """One frame off the bus (its checks decide); what the board sends in answer."""

    @abstractmethod
    def tick(self, now: float) -> list[can.Message]:
        """The timers at ``now``: the SYNC watchdog and the heartbeat."""

    @property
    @abstractmethod
    def nmt(self) -> NmtState:
        """Its NMT state."""

    @property
    @abstractmethod
    def fault(self) -> FaultCode:
        """The fault it reports (EMCY.ERROR_CODE)."""

    @property
    @abstractmethod
    def fed_at(self) -> float:
        """When its SYNC watchdog was last fed (a SYNC of the next step, REF, a command): the
        ``now`` it was given with that frame; -inf before the first."""

    @property
    @abstractmethod
    def x(self) -> float:
        """Its plant's state x_i (the capacitor voltage, the flow)."""

    @property
    @abstractmethod
    def step_index(self) -> int:
        """Index of the step in progress, counting every SYNC since power-on from 0 (fault
        windows count these; -1 before the first)."""

    @property
    @abstractmethod
    def counters(self) -> BoardCounters:
        """What it has counted so far."""

    def measured(self, x: float) -> float:
        """x_i as the board measures it (a fault injector's offset, noise, stuck value)."""
        return x if self._measure is None else self._measure(x, self.step_index)

    @classmethod
    def receive_all(
        cls, boards: Sequence["Board"], msg: can.Message, now: float, sender: int
    ) -> list[tuple["Board", list[can.Message]]]:
        """``msg`` handed to each of ``boards`` (of this class) but its sender (a controller
        does not hear itself); each that answered, with its answer, in board order. An
        implementation may do it in one go."""
        answers = []
        for board in boards:
            if board.module != sender and (out := board.receive(msg, now)):
                answers.append((board, out))
        return answers
