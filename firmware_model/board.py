"""The firmware of one module board (a follower agent of the TH-MAS), as a reference for the C
implementation: raw frames in (checked as the C core checks them: :class:`RxGuard`), raw frames
out, no bus I/O and no clock of its own (``now`` is given). A :class:`~firmware_model.interface.
Board`, as the C core in this process is.

A CiA 301 slave: NMT (0x000) boot-up -> pre-operational -> (START) operational; STOP and
ENTER_PREOPERATIONAL as CANopen; the gateway's SAFE frame and the SYNC watchdog lead to safe
state (bypassed, n = 0: still operational for CANopen, it sends STATE); START from any of them
returns to operational; RESET NODE / COMMUNICATION reboot (the capacitor keeps its voltage).
Boot-up and heartbeat on 0x700 + node (every 1017h ms and on every change), EMCY on 0x080 +
node when a fault begins and ends, and an SDO server over :mod:`thmas_hil.protocol.objects`.

Per step, on the SYNC of step k (all its segments) the board broadcasts x_i(k). When active it
then waits for its in-neighbours' STATE frames of step k (ring order from the active set, x_L
from REF), computes u_i with the consensus protocol (eq. 23), quantises it to n_i = sign(u_i)
when told to (eq. 30), and applies it to its plant. Inactive boards hold (bypassed).
"""

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import cast

import can
import numpy as np

from firmware_model.interface import Board, BoardCounters, BoardSpec, Measure
from thmas_hil.algorithm.follower import follower_input, quantise
from thmas_hil.algorithm.topology import Topology, topology
from thmas_hil.protocol.codec import Rejected, RejectReason, signal_range
from thmas_hil.protocol.frames import (
    ALIVE_MODULO,
    K_MODULO,
    MASK_BITS,
    Emcy,
    FaultCode,
    Frame,
    Gain,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    Reference,
    Safe,
    SdoRequest,
    SdoResponse,
    State,
    Sync,
    active_ids,
    topology_name,
)
from thmas_hil.protocol.objects import (
    ABORT_VALUE_LOW,
    HEARTBEAT_TIME,
    WATCHDOG_TIME,
    Entry,
    error_register,
    raw_f32,
    sdo_answer,
)
from thmas_hil.protocol.rx import NO_STEP, RxGuard

LEADER = 0  # in-neighbour id of the leader (module ids are 1..N)
WRONG_FORMAT = RejectReason.WRONG_FORMAT
#: what STATE.X carries (the DBC's range; a float32 on the wire)
X_RANGE = signal_range("STATE", "X")


@dataclass
class _Step:
    """A step waiting for in-neighbour states: k, who is heard in which order, what came."""

    k: int
    order: list[int]
    needed: dict[int, float | None] = field(default_factory=dict)  # module id -> x_j heard


class ModuleBoard(Board):
    """One module board, the Python reference (see the module's docstring)."""

    impl = "python"

    def __init__(self, spec: BoardSpec, measure: Measure | None = None) -> None:
        super().__init__(spec, measure)
        self._x = spec.x0
        self.codec = spec.codec
        self.guard = RxGuard(self.codec)
        self._own_ids = frozenset(
            self.codec.frame_id(f, self.module) for f in (State, Emcy, Heartbeat, SdoResponse)
        )
        self.node = self.codec.node(self.module)
        self._objects = _Objects(spec)
        self._out = _Reports(self.module)
        self._nmt = NmtState.BOOT_UP
        self._fault = FaultCode.NONE
        self._counters = BoardCounters()
        self.k_fb: float | None = None
        self.topology: Topology = topology("ring")
        self.quantised = True
        self.x_leader: float | None = None
        self.n_applied = 0
        self._segments: dict[int, Sync] = {}
        self._pending: _Step | None = None
        self._k_abs = 0  # steps applied to the plant (the plant's own time base)
        self.k_wire = 0  # K of the last SYNC
        self._rx_k = NO_STEP  # K of the last SYNC its checks took (STATEs must match)
        self._steps_begun = 0
        self._expect_k: int | None = None  # K of the next SYNC
        self._sync_candidate: int | None = None
        self._last_sync: float | None = None

    # -- the Board interface: raw frames ------------------------------------------------------
    @property
    def x(self) -> float:
        return self._x

    @property
    def nmt(self) -> NmtState:
        return self._nmt

    @property
    def fed_at(self) -> float:
        return -math.inf if self._last_sync is None else self._last_sync

    @property
    def fault(self) -> FaultCode:
        return self._fault

    @property
    def counters(self) -> BoardCounters:
        c = self._counters
        c.accepted, c.alive_gaps = self.guard.accepted, self.guard.alive_gaps
        c.rejected = {r.value: n for r, n in self.guard.counts.items()}
        return c

    def boot(self, now: float) -> list[can.Message]:
        return self._encode(self._boot(now))

    def tick(self, now: float) -> list[can.Message]:
        return self._encode(self._tick(now))

    def receive(self, msg: can.Message, now: float) -> list[can.Message]:
        return self.take(self.guard.decode(msg), msg, now)

    def take(self, decoded: Frame | Rejected, msg: can.Message, now: float) -> list[can.Message]:
        """A frame its decoding already gave (:meth:`RxGuard.decode`): this board's own
        checks (its own IDs, step, alive), then what it answers."""
        own = msg.arbitration_id in self._own_ids and len(msg.data) <= 8
        if own and not (isinstance(decoded, Rejected) and decoded.reason == WRONG_FORMAT):
            decoded = Rejected(
                RejectReason.OWN_ID, msg.arbitration_id, bytes(msg.data),
                f"a frame on module {self.module}'s own ID from another node",
            )  # fmt: skip
        frame = self.guard.check(msg, decoded, step=self._rx_k)
        if frame is None:
            return []
        if isinstance(frame, Sync):
            self._rx_k = frame.k
        return self._encode(self.on_frame(frame, now))

    @classmethod
    def receive_all(
        cls, boards: Sequence[Board], msg: can.Message, now: float, sender: int
    ) -> list[tuple[Board, list[can.Message]]]:
        """Decoded once for all of them; each board's own checks after that."""
        if not boards:
            return []
        decoded = cast(ModuleBoard, boards[0]).guard.decode(msg)
        answers: list[tuple[Board, list[can.Message]]] = []
        for board in boards:
            assert isinstance(board, ModuleBoard)
            if board.module != sender and (out := board.take(decoded, msg, now)):
                answers.append((board, out))
        return answers

    def _encode(self, frames: list[Frame]) -> list[can.Message]:
        return [self.codec.encode(f) for f in frames]

    # -- measurement (fault injection overrides it) -----------------------------------------
    @property
    def step_index(self) -> int:
        """Index of the step in progress, counting every SYNC since power-on from 0 (fault
        windows count these; -1 before the first)."""
        return self._steps_begun - 1

    def carried(self) -> bool:
        """Whether STATE can carry the measured state (float32, within the DBC's range)."""
        with np.errstate(over="ignore"):  # beyond float32 is inf: not carried either
            x = np.float32(self.measured(self._x))
        return bool(X_RANGE[0] <= x <= X_RANGE[1])

    def needs(self) -> tuple[int, ...]:
        """Module ids whose STATE of the current step this board still waits for."""
        p = self._pending
        return () if p is None else tuple(j for j, v in p.needed.items() if v is None)

    # -- life cycle ----------------------------------------------------------------------------
    def _boot(self, now: float) -> list[Frame]:
        """Power-on: send boot-up, enter pre-operational (or operational with autostart)."""
        self._segments.clear()
        self._pending = None
        self._expect_k = None
        self._last_sync = now
        out: list[Frame] = [self._out.heartbeat(NmtState.BOOT_UP, now)]
        self._nmt = NmtState.OPERATIONAL if self.spec.autostart else NmtState.PRE_OPERATIONAL
        out.append(self._out.heartbeat(self.nmt, now))
        return out

    def _tick(self, now: float) -> list[Frame]:
        """Timers: the SYNC watchdog (2003h) and the heartbeat (1017h; 0: none)."""
        if (
            self.nmt == NmtState.OPERATIONAL
            and self._last_sync is not None
            and now - self._last_sync > self._objects.watchdog_ms / 1000
        ):
            self._counters.watchdog_trips += 1
            return self._enter(NmtState.SAFE, FaultCode.SYNC_WATCHDOG, now)
        beat = self._objects.heartbeat_ms
        if beat and now - self._out.last_heartbeat >= beat / 1000:
            return [self._out.heartbeat(self.nmt, now)]
        return []

    def on_frame(self, frame: Frame, now: float) -> list[Frame]:
        """Handle one received (already validated) frame; returns the frames to send."""
        if isinstance(frame, State):
            self._on_state(frame)
            return []
        if isinstance(frame, Sync):
            return self._on_sync(frame, now)
        if isinstance(frame, Reference):
            self.x_leader = frame.x_l
            self._last_sync = now  # the gateway is alive (it repeats REF while it waits)
            return []
        if isinstance(frame, Gain):
            self.k_fb = frame.k_fb
            self.topology = topology(topology_name(frame.topology))
            self.quantised = frame.quantised
            return []
        if isinstance(frame, Nmt) and frame.node in (0, self.node):
            return self._on_nmt(frame.command, now)
        if isinstance(frame, Safe) and frame.target in (0, self.module):
            return self._command(NmtState.SAFE, now)
        if isinstance(frame, SdoRequest) and frame.module == self.module:
            od = self._objects
            return [sdo_answer(self.module, frame, lambda e: od.read(e, self), od.write)]
        return []

    # -- NMT -----------------------------------------------------------------------------------
    def _on_nmt(self, command: NmtCommand, now: float) -> list[Frame]:
        if command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self._objects.reset(command)
            return self._boot(now)
        out_of_range = self._fault == FaultCode.STATE_RANGE and not self.carried()
        if command == NmtCommand.START and out_of_range:
            self._last_sync = now  # still out of range: stays in safe state, says so again
            return [self._out.emcy(self)]
        if command == NmtCommand.START:
            self._expect_k = None  # a (re)started gateway may count from anywhere
        target = {
            NmtCommand.START: NmtState.OPERATIONAL,
            NmtCommand.STOP: NmtState.STOPPED,
            NmtCommand.ENTER_PREOPERATIONAL: NmtState.PRE_OPERATIONAL,
        }[command]
        return self._command(target, now)

    def _command(self, target: NmtState, now: float) -> list[Frame]:
        """A state commanded (NMT, SAFE): the gateway is alive; already there, a repeated
        command changes nothing mid-step."""
        self._last_sync = now
        if target == self.nmt:
            return []
        return self._enter(target, FaultCode.NONE, now)

    def _enter(self, state: NmtState, fault: FaultCode, now: float) -> list[Frame]:
        """Into ``state`` with ``fault``: a heartbeat when CANopen sees another state, an
        EMCY when the fault changed (begins, or ends: error reset)."""
        seen, had = _on_the_wire(self._nmt), self._fault
        self._nmt = state
        self._fault = fault
        self._pending = None
        if state != NmtState.OPERATIONAL:
            self.n_applied = 0
        out: list[Frame] = []
        if _on_the_wire(state) != seen:
            out.append(self._out.heartbeat(state, now))
        if fault != had:
            out.append(self._out.emcy(self))
        return out

    # -- the step --------------------------------------------------------------------------------
    def _on_sync(self, seg: Sync, now: float) -> list[Frame]:
        if self._segments and next(iter(self._segments.values())).k != seg.k:
            self._segments.clear()
        self._segments[seg.segment] = seg
        n_segments = -(-self.spec.n_modules // MASK_BITS)
        if len(self._segments) < n_segments:
            return []
        segments = [self._segments[s] for s in sorted(self._segments)]
        self._segments.clear()
        if [s.segment for s in segments] != list(range(n_segments)):
            self._counters.segments_out_of_order += 1
            return []
        resync = self._sync_candidate is not None and seg.k == (self._sync_candidate + 1) % K_MODULO
        if self._expect_k is not None and seg.k != self._expect_k and not resync:
            # not the next step: a forged or stray SYNC, unless the next one follows on from it
            # (the gateway restarted its count)
            self._sync_candidate = seg.k
            self._counters.sync_rejected += 1
            return []
        self._sync_candidate = None
        self._expect_k = (seg.k + 1) % K_MODULO
        self._last_sync = now
        return self._begin_step(seg.k, active_ids(segments), now)

    def _begin_step(self, k: int, active: list[int], now: float) -> list[Frame]:
        if self._pending is not None:  # the last step's neighbours never all arrived
            self._counters.neighbour_missing += 1
            self._pending = None
            self._apply(0.0)
        self.k_wire = k
        self._steps_begun += 1
        if self.nmt not in (NmtState.OPERATIONAL, NmtState.SAFE):
            return []  # pre-operational and stopped boards send no process data
        self._counters.steps += 1
        out: list[Frame] = []
        if self.carried():
            out.append(self._out.state(self, k))
        elif self._fault != FaultCode.STATE_RANGE:  # a fault: said by EMCY, no STATE
            self._counters.out_of_range += 1
            out += self._enter(NmtState.SAFE, FaultCode.STATE_RANGE, now)
        if (
            self.nmt == NmtState.OPERATIONAL
            and self.module in active
            and self.k_fb is not None
            and self.x_leader is not None
        ):
            pos = active.index(self.module)
            heard = self.topology.heard_by(active, pos, LEADER)
            self._pending = _Step(k, heard, {j: None for j in heard if j != LEADER})
            self._counters.active_steps += 1
            self._try_compute()
        else:
            self.n_applied = 0
            self._k_abs += 1
        return out

    def _on_state(self, st: State) -> None:
        p = self._pending
        if p is None or st.module == self.module:
            return
        if st.module not in p.needed:
            return
        if st.k != p.k:
            self._counters.ignored_states += 1
            return
        p.needed[st.module] = st.x
        self._try_compute()

    def _try_compute(self) -> None:
        p = self._pending
        assert p is not None and self.k_fb is not None and self.x_leader is not None
        if any(v is None for v in p.needed.values()):
            return
        heard = [[self.x_leader if j == LEADER else p.needed[j] or 0.0] for j in p.order]
        applied = follower_input(
            np.array([self.measured(self._x)]), heard, self.k_fb, self.quantised
        )
        self._pending = None
        self._apply(float(applied[0]))

    def _apply(self, applied: float) -> None:
        self._x = float(self.spec.plant.step(self._x, applied, self._k_abs))
        self.n_applied = int(quantise(applied))
        self._k_abs += 1


class _Objects:
    """What an SDO client may change of a board (1017h and 2003h, in ms as the objects hold
    them), its objects as read, and how NMT resets bring them back."""

    def __init__(self, spec: BoardSpec) -> None:
        self.spec = spec
        self.heartbeat_ms = ms(spec.heartbeat)
        self.watchdog_ms = ms(spec.watchdog)

    def reset(self, command: NmtCommand) -> None:
        """Back to their power-on values: the communication objects (1017h) on either reset,
        the manufacturer's (2003h) on a reset of the node (CiA 301)."""
        self.heartbeat_ms = ms(self.spec.heartbeat)
        if command == NmtCommand.RESET_NODE:
            self.watchdog_ms = ms(self.spec.watchdog)

    def read(self, entry: Entry, board: ModuleBoard) -> int:
        values = {
            (0x1001, 0): error_register(board.fault),
            HEARTBEAT_TIME: self.heartbeat_ms,
            (0x1018, 4): board.node,
            (0x2000, 0): raw_f32(board.measured(board.x)),
            (0x2001, 0): int(board.fault),
            (0x2002, 0): int(board.nmt),
            WATCHDOG_TIME: self.watchdog_ms,
        }
        return values.get((entry.index, entry.subindex), entry.default)

    def write(self, entry: Entry, value: int) -> int:
        if (entry.index, entry.subindex) == HEARTBEAT_TIME:
            self.heartbeat_ms = value
            return 0
        if value == 0:  # the watchdog, 2003h
            return ABORT_VALUE_LOW
        self.watchdog_ms = value
        return 0


class _Reports:
    """What a board says of itself: STATE (x_i(k)), boot-up and heartbeat, EMCY, each with
    its alive counter."""

    def __init__(self, module: int) -> None:
        self.module = module
        self.last_heartbeat = 0.0
        self._alive_state = 0
        self._alive_emcy = 0

    def state(self, board: ModuleBoard, k: int) -> State:
        self._alive_state = (self._alive_state + 1) % ALIVE_MODULO
        return State(
            module=self.module,
            x=board.measured(board.x),
            k=k,
            n_applied=board.n_applied,
            operational=board.nmt == NmtState.OPERATIONAL,
            safe=board.nmt == NmtState.SAFE,
            fault=board.fault != FaultCode.NONE,
            alive=self._alive_state,
        )

    def heartbeat(self, state: NmtState, now: float) -> Heartbeat:
        self.last_heartbeat = now
        return Heartbeat(module=self.module, state=_on_the_wire(state))

    def emcy(self, board: ModuleBoard) -> Emcy:
        self._alive_emcy = (self._alive_emcy + 1) % ALIVE_MODULO
        return Emcy(
            module=self.module,
            error_code=board.fault,
            error_register=error_register(board.fault),
            nmt_state=board.nmt,
            k=board.k_wire,
            alive=self._alive_emcy,
        )


def ms(seconds: float) -> int:
    """A time of the config (s) as objects 1017h and 2003h hold it (ms, rounded half up)."""
    return int(seconds * 1000 + 0.5)


def _on_the_wire(state: NmtState) -> NmtState:
    """The state a heartbeat says: safe state is operational for CANopen (STATE goes on)."""
    return NmtState.OPERATIONAL if state == NmtState.SAFE else state
