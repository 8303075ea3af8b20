"""The firmware of one module board (a follower agent of the TH-MAS), as a reference for the C
implementation: frames in, frames out, no bus I/O and no clock of its own (``now`` is given).

State machine, as CANopen NMT: boot-up -> pre-operational -> (START) operational; STOP,
ENTER_SAFE_STATE and the SYNC watchdog lead to stopped / safe state (bypassed, n = 0); START
from any of them returns to operational; RESET reboots (the capacitor keeps its voltage).

Per step, on the SYNC of step k (all its segments) the board broadcasts x_i(k). When active it
then waits for its in-neighbours' STATE frames of step k (ring order from the active set, x_L
from REF), computes u_i with the consensus protocol (eq. 23), quantises it to n_i = sign(u_i)
when told to (eq. 30), and applies it to its plant. Inactive boards hold (bypassed).
"""

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from thmas_hil.algorithm.follower import follower_input, quantise
from thmas_hil.algorithm.plant import Plant
from thmas_hil.algorithm.topology import Topology, topology
from thmas_hil.protocol.codec import signal_range
from thmas_hil.protocol.frames import (
    ALIVE_MODULO,
    K_MODULO,
    MASK_BITS,
    FaultCode,
    Frame,
    Gain,
    Nmt,
    NmtCommand,
    NmtState,
    Reference,
    State,
    Status,
    Sync,
    TopologyCode,
    active_ids,
)

LEADER = 0  # in-neighbour id of the leader (module ids are 1..N)
#: what STATE.X carries (the DBC's range; a float32 on the wire)
X_RANGE = signal_range("STATE", "X")


@dataclass
class BoardCounters:
    """What a board counts about its own life (reported by the emulator CLI)."""

    steps: int = 0
    active_steps: int = 0
    neighbour_missing: int = 0
    ignored_states: int = 0
    watchdog_trips: int = 0
    segments_out_of_order: int = 0
    sync_rejected: int = 0
    out_of_range: int = 0


@dataclass
class _Step:
    """A step waiting for in-neighbour states: k, who is heard in which order, what came."""

    k: int
    order: list[int]
    needed: dict[int, float | None] = field(default_factory=dict)  # module id -> x_j heard


class ModuleBoard:
    """One module board.

    Parameters
    ----------
    module : int
        Module id, 1..N.
    n_modules : int
        N of the system (how many SYNC segments a step has).
    x0 : float
        Initial state x_i(0) (capacitor voltage, flow).
    plant : Plant
        What an applied input does to the state.
    watchdog : float
        Seconds without a valid SYNC before entering safe state.
    heartbeat : float
        Seconds between STATUS heartbeats.
    """

    def __init__(
        self,
        module: int,
        n_modules: int,
        x0: float,
        plant: Plant,
        *,
        watchdog: float,
        heartbeat: float,
        autostart: bool = False,
        measure: Callable[[float, int], float] | None = None,
    ) -> None:
        self.module = module
        self.n_modules = n_modules
        self.x = x0
        self.plant = plant
        self.watchdog = watchdog
        self.heartbeat = heartbeat
        self.autostart = autostart
        self.nmt = NmtState.BOOT_UP
        self.fault = FaultCode.NONE
        self.counters = BoardCounters()
        self.k_fb: float | None = None
        self.topology: Topology = topology("ring")
        self.quantised = True
        self.x_leader: float | None = None
        self.n_applied = 0
        self._segments: dict[int, Sync] = {}
        self._pending: _Step | None = None
        self._measure = measure
        self._k_abs = 0  # steps applied to the plant (the plant's own time base)
        self._k_wire = 0  # K of the last SYNC
        self._steps_begun = 0
        self._expect_k: int | None = None  # K of the next SYNC
        self._sync_candidate: int | None = None
        self._last_sync: float | None = None
        self._last_status = 0.0
        self._alive_state = 0
        self._alive_status = 0

    # -- measurement (fault injection overrides it) -----------------------------------------
    def measured(self) -> float:
        """x_i as the board measures it: what it reports and uses in its own protocol."""
        return self.x if self._measure is None else self._measure(self.x, self.step_index)

    @property
    def step_index(self) -> int:
        """Index of the step in progress, counting every SYNC since power-on from 0 (fault
        windows count these; -1 before the first)."""
        return self._steps_begun - 1

    def carried(self) -> bool:
        """Whether STATE can carry the measured state (float32, within the DBC's range)."""
        with np.errstate(over="ignore"):  # beyond float32 is inf: not carried either
            x = np.float32(self.measured())
        return bool(X_RANGE[0] <= x <= X_RANGE[1])

    def needs(self) -> tuple[int, ...]:
        """Module ids whose STATE of the current step this board still waits for."""
        p = self._pending
        return () if p is None else tuple(j for j, v in p.needed.items() if v is None)

    # -- life cycle ----------------------------------------------------------------------------
    def boot(self, now: float) -> list[Frame]:
        """Power-on: send boot-up, enter pre-operational (or operational with autostart)."""
        self._segments.clear()
        self._pending = None
        self._expect_k = None
        self._last_sync = now
        out: list[Frame] = [self._status(NmtState.BOOT_UP, now)]
        self.nmt = NmtState.OPERATIONAL if self.autostart else NmtState.PRE_OPERATIONAL
        out.append(self._status(self.nmt, now))
        return out

    def tick(self, now: float) -> list[Frame]:
        """Timers: the SYNC watchdog and the heartbeat."""
        out: list[Frame] = []
        if (
            self.nmt == NmtState.OPERATIONAL
            and self._last_sync is not None
            and now - self._last_sync > self.watchdog
        ):
            self.counters.watchdog_trips += 1
            self._enter(NmtState.SAFE, FaultCode.SYNC_WATCHDOG)
            out.append(self._status(self.nmt, now))
        elif now - self._last_status >= self.heartbeat:
            out.append(self._status(self.nmt, now))
        return out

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
            self.topology = topology(TopologyCode(frame.topology).topology_name)
            self.quantised = frame.quantised
            return []
        if isinstance(frame, Nmt) and frame.node in (0, self.module):
            return self._on_nmt(frame.command, now)
        return []

    # -- NMT -----------------------------------------------------------------------------------
    def _on_nmt(self, command: NmtCommand, now: float) -> list[Frame]:
        if command == NmtCommand.RESET:
            return self.boot(now)
        out_of_range = self.fault == FaultCode.STATE_RANGE and not self.carried()
        if command == NmtCommand.START and out_of_range:
            self._last_sync = now  # still out of range: stays in safe state, says so again
            return [self._status(self.nmt, now)]
        if command == NmtCommand.START:
            self._expect_k = None  # a (re)started gateway may count from anywhere
        target = {
            NmtCommand.START: NmtState.OPERATIONAL,
            NmtCommand.STOP: NmtState.STOPPED,
            NmtCommand.ENTER_PREOPERATIONAL: NmtState.PRE_OPERATIONAL,
            NmtCommand.ENTER_SAFE_STATE: NmtState.SAFE,
        }[command]
        self._last_sync = now
        if target == self.nmt:
            return []  # already there: a repeated command changes nothing mid-step
        self._enter(target, FaultCode.NONE)
        return [self._status(self.nmt, now)]

    def _enter(self, state: NmtState, fault: FaultCode) -> None:
        self.nmt = state
        self.fault = fault
        self._pending = None
        if state != NmtState.OPERATIONAL:
            self.n_applied = 0

    # -- the step --------------------------------------------------------------------------------
    def _on_sync(self, seg: Sync, now: float) -> list[Frame]:
        if self._segments and next(iter(self._segments.values())).k != seg.k:
            self._segments.clear()
        self._segments[seg.segment] = seg
        n_segments = -(-self.n_modules // MASK_BITS)
        if len(self._segments) < n_segments:
            return []
        segments = [self._segments[s] for s in sorted(self._segments)]
        self._segments.clear()
        if [s.segment for s in segments] != list(range(n_segments)):
            self.counters.segments_out_of_order += 1
            return []
        resync = self._sync_candidate is not None and seg.k == (self._sync_candidate + 1) % K_MODULO
        if self._expect_k is not None and seg.k != self._expect_k and not resync:
            # not the next step: a forged or stray SYNC, unless the next one follows on from it
            # (the gateway restarted its count)
            self._sync_candidate = seg.k
            self.counters.sync_rejected += 1
            return []
        self._sync_candidate = None
        self._expect_k = (seg.k + 1) % K_MODULO
        self._last_sync = now
        return self._begin_step(seg.k, active_ids(segments), now)

    def _begin_step(self, k: int, active: list[int], now: float) -> list[Frame]:
        if self._pending is not None:  # the last step's neighbours never all arrived
            self.counters.neighbour_missing += 1
            self._pending = None
            self._apply(0.0)
        self._k_wire = k
        self._steps_begun += 1
        if self.nmt not in (NmtState.OPERATIONAL, NmtState.SAFE):
            return []  # pre-operational and stopped boards send no process data
        self.counters.steps += 1
        out: list[Frame] = []
        if self.carried():
            out.append(self._state(k))
        elif self.fault != FaultCode.STATE_RANGE:  # a fault: said by STATUS, no STATE
            self.counters.out_of_range += 1
            self._enter(NmtState.SAFE, FaultCode.STATE_RANGE)
            out.append(self._status(self.nmt, now))
        if (
            self.nmt == NmtState.OPERATIONAL
            and self.module in active
            and self.k_fb is not None
            and self.x_leader is not None
        ):
            pos = active.index(self.module)
            heard = self.topology.heard_by(active, pos, LEADER)
            self._pending = _Step(k, heard, {j: None for j in heard if j != LEADER})
            self.counters.active_steps += 1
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
            self.counters.ignored_states += 1
            return
        p.needed[st.module] = st.x
        self._try_compute()

    def _try_compute(self) -> None:
        p = self._pending
        assert p is not None and self.k_fb is not None and self.x_leader is not None
        if any(v is None for v in p.needed.values()):
            return
        heard = [[self.x_leader if j == LEADER else p.needed[j] or 0.0] for j in p.order]
        applied = follower_input(np.array([self.measured()]), heard, self.k_fb, self.quantised)
        self._pending = None
        self._apply(float(applied[0]))

    def _apply(self, applied: float) -> None:
        self.x = float(self.plant.step(self.x, applied, self._k_abs))
        self.n_applied = int(quantise(applied))
        self._k_abs += 1

    # -- frames out ------------------------------------------------------------------------------
    def _state(self, k: int) -> State:
        self._alive_state = (self._alive_state + 1) % ALIVE_MODULO
        return State(
            module=self.module,
            x=self.measured(),
            k=k,
            n_applied=self.n_applied,
            operational=self.nmt == NmtState.OPERATIONAL,
            safe=self.nmt == NmtState.SAFE,
            fault=self.fault != FaultCode.NONE,
            alive=self._alive_state,
        )

    def _status(self, state: NmtState, now: float) -> Status:
        self._last_status = now
        self._alive_status = (self._alive_status + 1) % ALIVE_MODULO
        return Status(
            module=self.module,
            nmt_state=state,
            fault_code=self.fault,
            k=self._k_wire,
            alive=self._alive_status,
        )
