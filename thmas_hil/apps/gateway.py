"""The gateway: the paper's leader agent running against a CAN bus.

Each step k it takes the higher layer's decisions at k = mM (checked, with the core timing),
chooses the active set with the scheduler over the modules that are alive, sends REF / GAIN
when they change and every M steps, sends SYNC with the active set, and collects every live
module's STATE for step k; then telemetry goes to whoever listens.

Lockstep mode starts the next step as soon as every live module answered; real-time mode keeps
a fixed period and counts overruns. Bad frames are counted and dropped, failed sends retried
with backoff, lost modules taken out of Phi(m) and let back in when they answer again; on stop
every module is commanded into safe state.
"""

import time
from collections import deque
from collections.abc import Callable
from typing import Literal

import can
import numpy as np

from thmas_hil.algorithm.liveness import Liveness
from thmas_hil.apps.clock import Lockstep, RealTime, StepClock
from thmas_hil.apps.commands import CommandDesk, CommandSource, Limits, ProfileSource
from thmas_hil.apps.pacing import Pacer, StepTimes, TimingReport
from thmas_hil.apps.realtime import RealtimeThread, loop_floor
from thmas_hil.apps.sender import BusCounters, Sender
from thmas_hil.config import MmcPlant
from thmas_hil.errors import ConfigError, HaltError
from thmas_hil.link.messages import Action, Command, Event, Level, StepTelemetry
from thmas_hil.link.presence import RUN_END
from thmas_hil.protocol.bustime import step_bus_time
from thmas_hil.protocol.codec import Codec, Rejected, RejectReason
from thmas_hil.protocol.frames import (
    K_MODULO,
    M_MODULO,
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
    sync_frames,
)
from thmas_hil.protocol.rx import RxGuard
from thmas_hil.results.collect import Hook, TrajectoryRecorder
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.system import ResolvedSystem
from thmas_hil.transport.evidence import BoardsEvidence
from thmas_hil.transport.memory import room_for

EventHook = Callable[[Event], None]
#: a real-time run with more overruns than this share of its steps did not keep its period
OVERRUN_SHARE = 0.01

__all__ = ["BusCounters", "CommandSource", "Gateway", "ProfileSource"]


class Gateway:
    """The leader of one TH-MAS on one bus.

    Frames on the IDs it sends (:attr:`SENDS`) that it did not send are someone else's: a
    CAN controller does not hear its own frames (nor does SocketCAN's socket, nor python-can's
    virtual bus), so each is counted (``foreign_frames``) and reported, and with
    ``gateway.on_foreign_frame: stop`` it ends the run (modules in safe state).

    Parameters
    ----------
    system : ResolvedSystem
        The resolved config.
    bus : can.BusABC
        The bus the modules are on.
    source : CommandSource
        The higher layer (default: the config's profile).
    mode : {"lockstep", "realtime"}, optional
        Override ``gateway.mode``.
    codec : Codec, optional
        The rig's codec (default: one for this system).
    bitrate : int, optional
        The bus's bit rate, for the real-time period check; ``None``: a bus without wire
        time (python-can virtual).
    boards : BoardsEvidence, optional
        Evidence of how far the boards have got, when the rig emulates them: lockstep then
        charges them only with waits they are to blame for (:mod:`thmas_hil.apps.clock`).

    Raises
    ------
    ConfigError
        In real time, when the period cannot carry a step's frames at ``bitrate`` or is
        shorter than the loop measurably needs here.
    """

    #: the frames a gateway sends
    SENDS = (Sync, Nmt, Reference, Gain)

    def __init__(
        self,
        system: ResolvedSystem,
        bus: can.BusABC,
        source: CommandSource | None = None,
        mode: Literal["lockstep", "realtime"] | None = None,
        codec: Codec | None = None,
        bitrate: int | None = None,
        boards: BoardsEvidence | None = None,
    ) -> None:
        cfg = system.config
        self.system = system
        self.cfg = cfg
        self.gw = cfg.gateway
        self.bus = bus
        self.mode = mode or self.gw.mode
        self.N = system.N
        self.M = system.M
        self.codec = codec if codec is not None else Codec(self.N, cfg.can.id_offset)
        self.counters = BusCounters()
        self.events: deque[Event] = deque(maxlen=1000)
        self.event_hooks: list[EventHook] = []
        self.hooks: list[Hook] = []
        self.guard = RxGuard(self.codec, on_reject=self._on_reject)
        self._own_ids = frozenset(self.codec.ids(*self.SENDS))
        self.sender = Sender(bus, self.codec, self.gw.send_attempts, self.counters, self.emit)
        self.desk = CommandDesk(
            source if source is not None else ProfileSource(system.decisions), self.emit
        )
        self.topology = system.topology
        self.w_max = system.w_max
        self.leader = system.leader(float32=True, unheard=True)
        self.liveness = Liveness(
            list(range(1, self.N + 1)), self.gw.lost_after, self.gw.rejoin_after
        )
        self.x = np.full(self.N, np.nan)  # last heard x_i (float32 values)
        self.n_prev = np.zeros(self.N, dtype=np.int8)
        self.nmt: dict[int, NmtState] = {}
        self._faults: dict[int, FaultCode] = {}
        self._last_ref: tuple[float, int] | None = None
        self._last_gain: float | None = None
        self._ref_alive = 0
        self._gain_alive = 0
        self._clipped = False
        self._restart_at: dict[int, int] = {}
        #: an operator's stop / safe command holds until a start command: no automatic START
        self.held: Action | None = None
        #: the command source's sender (the supervisor) gone past gateway.supervisor_timeout
        self.supervisor_lost = False
        self._lost_at = 0.0
        self._stop: Callable[[], bool] = lambda: False
        self._nobody = False
        #: STATE frames of operational modules taken, over the run
        self.answers = 0
        self.k = 0
        #: why the run could not go on (see :class:`HaltError`), or None
        self.halted: str | None = None
        #: warnings about this run's timing, said before step 0
        self.warnings: list[str] = []
        self.times = StepTimes()
        self.realtime: RealtimeThread | None = None
        #: monotonic time when this step's last SYNC segment had been sent
        self._sync_sent_at = 0.0
        #: SYNC frames sent (the emulated boards count those they handled)
        self.syncs_sent = 0
        self.clock: StepClock
        if self.mode == "realtime":
            period = self.gw.period or cfg.system.Ts
            self._check_period(period, bitrate)
            self.realtime = RealtimeThread(self.gw.realtime)
            self.clock = RealTime(Pacer(period, self.realtime.housekeeping))
        else:
            self.clock = Lockstep(self.gw.step_timeout, cfg.modules.watchdog / 4, boards)
        self.recorder = TrajectoryRecorder(
            self.N, self.M, self.w_max, cfg.control.quantised, system.plant
        )
        if self.gw.keep_trajectory:  # (5N + 8) B a step, doubling; x, n, u as float64 at the end
            room_for(
                system.steps * (34 * self.N + 32),
                f"keeping the trajectory of K = {system.steps} steps of N = {self.N}",
                "gateway.keep_trajectory",
                "gateway.keep_trajectory: false (telemetry and the recorder still see every step)",
            )
            self.hooks.append(self.recorder)
        self.running = True

    def _check_period(self, period: float, bitrate: int | None) -> None:
        key = "gateway.period" if self.gw.period else "system.Ts"
        bus = step_bus_time(self.codec, self.N, bitrate or self.cfg.can.bitrate)
        if bitrate is not None:
            refusal, warning = bus.verdict(period)
            if refusal is not None:
                raise ConfigError(f"{key} = {period:g} s: {refusal}", key=key)
            if warning is not None:
                self.warnings.append(f"{key} = {period:g} s: {warning}")
        floor = loop_floor(self.codec, bus.frames)
        if period < floor:
            raise ConfigError(
                f"{key} = {period:g} s: the gateway's loop needs at least {floor * 1e6:.0f} us "
                f"a step for {bus.frames} frames on this machine (measured: encoding and "
                "decoding them); use a longer period or lockstep",
                key=key,
            )

    @property
    def source(self) -> CommandSource:
        """Where the commands come from."""
        return self.desk.source

    @source.setter
    def source(self, source: CommandSource) -> None:
        self.desk.source = source

    # -- events -------------------------------------------------------------------------------
    def emit(self, level: Level, kind: str, text: str, **data: object) -> None:
        ev = Event(self.k, level, kind, text, dict(data))
        self.events.append(ev)
        for hook in self.event_hooks:
            hook(ev)

    def _on_reject(self, r: Rejected) -> None:
        if r.reason == RejectReason.STALE_STEP:
            self.counters.stale_states += 1
        # reported at most once per reason per M steps, counted always (guard.counts)
        if self.guard.counts[r.reason] == 1 or self.k % self.M == 0:
            self.emit(Level.WARNING, "frame_rejected", str(r), reason=r.reason.value)

    # -- sending ------------------------------------------------------------------------------
    def send(self, frame: Frame) -> bool:
        """Send one frame, retrying with backoff when the bus refuses it; never raises."""
        return self.sender.send(frame)

    def command_all(self, command: NmtCommand) -> None:
        self.send(Nmt(command, 0))

    # -- life cycle -----------------------------------------------------------------------------
    def start(self) -> None:
        """Bring every module to operational."""
        self.command_all(NmtCommand.START)

    def safe_stop(self, reason: str) -> None:
        """Command every module into safe state (Ctrl-C, SIGTERM, fatal error, end of run)."""
        self.command_all(NmtCommand.ENTER_SAFE_STATE)
        self.emit(Level.INFO, "safe_state", f"all modules commanded to safe state: {reason}")

    # -- the step -------------------------------------------------------------------------------
    def _limits(self) -> Limits:
        return Limits(
            self.N,
            len(self.leader.available),
            self.leader.layer.sigma,
            self.leader.layer.k_fb,
            self.w_max,
            self.topology,
            isinstance(self.cfg.plant, MmcPlant),
            self.cfg.control.allow_unstable_gain,
        )

    def _act(self, cmd: Command, k: int) -> None:
        assert cmd.action is not None
        nmt = {
            Action.START: NmtCommand.START,
            Action.STOP: NmtCommand.STOP,
            Action.SAFE: NmtCommand.ENTER_SAFE_STATE,
        }[cmd.action]
        self.held = None if cmd.action == Action.START else cmd.action
        self.command_all(nmt)
        self.emit(
            Level.INFO,
            "command_applied",
            f"{nmt.name} sent to all modules at k = {k}",
            id=cmd.id,
            k=k,
            source=cmd.source,
        )

    def _watch_supervisor(self, k: int) -> None:
        """Before each step: past ``gateway.supervisor_timeout`` without the supervisor, every
        module to safe state until it is back; in lockstep the step is held meanwhile."""
        timeout = self.gw.supervisor_timeout
        if timeout is None:
            return
        silence = self.source.silent_for()
        if not self.supervisor_lost and silence is not None and silence > timeout:
            self.supervisor_lost = True
            self.counters.supervisor_gaps += 1
            self._lost_at = time.monotonic() - silence
            self.command_all(NmtCommand.ENTER_SAFE_STATE)
            self.emit(
                Level.ERROR,
                "supervisor_lost",
                f"no supervisor for {silence:.1f} s (gateway.supervisor_timeout = {timeout:g} "
                "s): every module in safe state until it is back"
                + (f"; step k = {k} held" if self.clock.holds else ""),
            )
            held = self.clock.holds  # lockstep: the step waits for the supervisor
            while held and self.source.silent_for() is not None and not self._stop():
                time.sleep(0.05)
        if self.supervisor_lost and self.source.silent_for() is None:
            self.supervisor_lost = False
            away = time.monotonic() - self._lost_at
            self.emit(
                Level.WARNING,
                "supervisor_back",
                f"the supervisor is back at k = {k} after {away:.1f} s away (modules in safe "
                + ("state, step held)" if self.clock.holds else "state)"),
                away_s=round(away, 3),
            )
            if self.held is None:
                self.start()

    def step(self) -> StepTelemetry:
        """Run step k; returns its telemetry."""
        k = self.k
        decision = None
        self._watch_supervisor(k)
        if k % self.M == 0:
            decision, actions = self.desk.boundary(k, k // self.M, self._limits())
            for cmd in actions:
                self._act(cmd, k)
        st = self.leader.step(k, decision, self.x)
        ctx, sigma = st.ctx, st.sigma
        if not self.leader.available and not self._nobody:
            self.emit(
                Level.ERROR,
                "no_module_alive",
                "no module is alive: scheduling nobody until one answers again",
            )
        self._nobody = not self.leader.available
        if st.clipped and not self._clipped and self.leader.available:
            self.emit(
                Level.WARNING,
                "sigma_clipped",
                f"sigma = {ctx.sigma} clipped to N_alive = {sigma}",
                sigma=sigma,
            )
        self._clipped = st.clipped
        active = tuple(int(i) + 1 for i in st.active)
        late = self.clock.pace(k, self._stop)
        self.counters.overruns = self.clock.overruns
        if self.clock.period is not None and late > self.clock.period:
            self.counters.late_steps += 1
        began = time.perf_counter()
        self._send_parameters(k, ctx.x_leader, sigma or ctx.sigma, ctx.k_fb)
        self._send_sync(k, active)
        answered = self._collect(k)
        lost, back = self.liveness.update(answered)
        if lost or back:  # schedule over the modules alive from the next step on
            self.leader.set_available([i - 1 for i in self.liveness.alive])
        for i in lost:
            self.emit(
                Level.WARNING,
                "module_lost",
                f"module {i} missed {self.gw.lost_after} states: out of Phi",
                module=i,
            )
        for i in back:
            self.guard.forget(State, i)
            self.emit(
                Level.INFO,
                "module_rejoined",
                f"module {i} answered {self.gw.rejoin_after} steps: back in Phi",
                module=i,
            )
        rec = self._telemetry(k, sigma, st.x_leader_heard, answered, active)
        for hook in self.hooks:
            hook(rec)
        loop = time.perf_counter() - began
        self.times.record(late, loop)
        self.counters.loop_us = round(loop * 1e6)
        self.counters.start_error_us = round(late * 1e6)
        self.k += 1
        return rec

    def timing(self) -> TimingReport:
        """How this run kept time (start error in real time, loop time, overruns)."""
        return self.times.report(self.clock.period, self.counters.overruns)

    def _telemetry(
        self, k: int, sigma: int, x_leader: float, answered: set[int], active: tuple[int, ...]
    ) -> StepTelemetry:
        return StepTelemetry(
            k=k,
            m=k // self.M,
            sigma=sigma,
            x_leader=x_leader,
            x=self._reported(answered),
            n_prev=self.n_prev.copy(),
            active=active,
            alive=tuple(i + 1 for i in self.leader.available),
            wall=time.time(),
            counters=self.counters.as_dict() | {"rejected": self.guard.rejected},
        )

    def _send_reference(self, k: int, x_leader: float, sigma: int) -> None:
        self._ref_alive = (self._ref_alive + 1) % 16
        self.send(Reference(x_leader, (k // self.M) % M_MODULO, sigma, self._ref_alive))
        self._last_ref = (x_leader, sigma)

    def _send_parameters(self, k: int, x_leader: float, sigma: int, k_fb: float) -> None:
        periodic = k % self.M == 0
        if periodic or self._last_ref != (x_leader, sigma):
            self._send_reference(k, x_leader, sigma)
        if periodic or self._last_gain != k_fb:
            self._gain_alive = (self._gain_alive + 1) % 16
            self.send(
                Gain(
                    k_fb,
                    self.N,
                    TopologyCode.of(self.topology.name),
                    self.cfg.control.quantised,
                    self._gain_alive,
                )
            )
            self._last_gain = k_fb

    def _send_sync(self, k: int, active: tuple[int, ...] | list[int]) -> None:
        for seg in sync_frames(k, active, self.N):
            self.syncs_sent += self.send(seg)
        self._sync_sent_at = time.monotonic()

    def _collect(self, k: int) -> set[int]:
        """Receive until every live module sent its STATE of step k (or its budget is spent:
        :mod:`thmas_hil.apps.clock` says what time counts)."""
        k_wire = k % K_MODULO
        answered: set[int] = set()
        waiting = set(self.liveness.alive)  # (when every module is lost, nobody is waited for)
        budget = self.clock.budget(self._sync_sent_at, self.syncs_sent)
        # lost modules are not waited for, but their answers are taken for a short grace after
        # the live ones (else a lost module whose frame comes last could never rejoin)
        lost = set(range(1, self.N + 1)) - waiting
        # lockstep: while it waits longer than a quarter of the boards' watchdog, the gateway
        # repeats REF (same values), which tells the boards it is alive: a slow step or a host
        # stall never trips them; a gateway that is gone stops repeating and they do trip
        keepalive = self.clock.keepalive
        refresh = time.perf_counter() + keepalive
        grace = False
        # once time is up, the frames already received are still taken (at most this many):
        # when the host stalled rather than the modules, their answers are there, on time
        overdue = 2 * self.N + 16
        while True:
            now = time.perf_counter()
            if not waiting:
                if not lost - answered:
                    break
                if not grace:
                    budget.grace(self.gw.rejoin_grace)
                    grace = True
            wait = 0.0
            if budget.expired:
                if overdue == 0:
                    break
                overdue -= 1
            else:
                wait = budget.next_wait(max(refresh - now, 0.0))
            if now >= refresh and self._last_ref is not None:
                self._send_reference(k, *self._last_ref)
                self.counters.keepalives += 1
                refresh = now + keepalive
            msg = self.bus.recv(timeout=wait)
            budget.waited(wait, time.perf_counter() - now)
            if msg is None:
                if wait == 0.0 and budget.expired:
                    break
                continue
            self.counters.rx_frames += 1
            if msg.arbitration_id in self._own_ids and not msg.is_extended_id:
                self._on_foreign(msg, k)
                continue
            if msg.is_error_frame:
                self.counters.error_frames += 1
                if self.counters.error_frames == 1 or k % self.M == 0:
                    self.emit(
                        Level.ERROR,
                        "bus_error",
                        f"error frame (bus-off / error-passive / ...): {msg}; "
                        f"{self.counters.error_frames} so far",
                    )
                continue
            frame = self.guard.accept(msg, step=k_wire)
            if isinstance(frame, State):
                self._on_state(frame, k)
                if frame.operational:
                    self.answers += 1
                    answered.add(frame.module)
                    waiting.discard(frame.module)
            elif isinstance(frame, Status):
                self._on_status(frame, k)
        if waiting:
            self.counters.late_steps += 1
        return answered

    def _on_foreign(self, msg: can.Message, k: int) -> None:
        """A frame on one of this gateway's own IDs that it did not send (a forged SYNC, REF,
        GAIN or NMT, well formed or not): counted, reported (the first, then once per M
        steps), and with ``gateway.on_foreign_frame: stop`` the end of the run."""
        self.counters.foreign_frames += 1
        n = self.counters.foreign_frames
        text = (
            f"a frame on this gateway's own ID 0x{msg.arbitration_id:03X} that it did not send "
            f"(data [{bytes(msg.data).hex(' ')}]): another node sends as the gateway; {n} so far"
        )
        if n == 1 or k % self.M == 0:
            self.emit(Level.ERROR, "foreign_frame", text, id=msg.arbitration_id, count=n)
        if self.gw.on_foreign_frame == "stop" and self.halted is None:
            raise HaltError(f"gateway.on_foreign_frame = stop: {text}")

    def _reported(self, answered: set[int]) -> np.ndarray:
        """x_i as heard this step; NaN for the modules that did not answer."""
        x = np.full(self.N, np.nan)
        idx = [i - 1 for i in answered]
        x[idx] = self.x[idx]
        return x

    def _on_state(self, st: State, k: int) -> None:
        i = st.module - 1
        self.x[i] = st.x
        self.n_prev[i] = st.n_applied
        if not st.operational:
            self._restart(st.module, k, "safe" if st.safe else "not operational")

    def _on_status(self, st: Status, k: int) -> None:
        self.nmt[st.module] = st.nmt_state
        if st.fault_code != self._faults.get(st.module, FaultCode.NONE):
            self._faults[st.module] = st.fault_code
            if st.fault_code != FaultCode.NONE:  # a fault of the board's own (its watchdog...)
                self.emit(
                    Level.WARNING,
                    "module_fault",
                    f"module {st.module} reports {st.fault_code.name} "
                    f"({st.nmt_state.name.lower()})",
                    module=st.module,
                    fault=st.fault_code.name,
                )
        if st.nmt_state == NmtState.BOOT_UP:
            self.guard.forget(State, st.module)
            self.emit(Level.INFO, "module_boot", f"module {st.module} booted", module=st.module)
        if st.nmt_state in (NmtState.PRE_OPERATIONAL, NmtState.SAFE, NmtState.STOPPED):
            self._restart(st.module, k, st.nmt_state.name.lower())

    def _restart(self, module: int, k: int, why: str) -> None:
        """Bring a module that is not operational back, at most once per M steps (a START the
        bus refused is tried again at the next step)."""
        if (
            not self.running
            or self.held is not None
            or self.supervisor_lost
            or k - self._restart_at.get(module, -self.M) < self.M
        ):
            return
        if self.send(Nmt(NmtCommand.START, module)):
            self._restart_at[module] = k
            self.emit(
                Level.INFO,
                "module_restart",
                f"module {module} was {why}: NMT START sent",
                module=module,
            )

    def finish(self) -> Trajectory:
        """Read x(K) with one more SYNC (nobody active) and return the run's trajectory."""
        k = self.k
        x_leader = float(np.float32(self.leader.final(k).x_leader))
        self._send_sync(k, [])
        final = self._telemetry(k, 0, x_leader, self._collect(k), ())
        for hook in self.hooks:
            if hook is not self.recorder:
                hook(final)
        traj = self.recorder.trajectory(final)
        traj.config = self.cfg.model_dump(mode="json")
        traj.warnings = list(self.system.warnings)
        return traj

    def verdict(self) -> str | None:
        """Why the run cannot be called a success (``None`` when it can): no module ever
        answered, or none was alive at the end."""
        if self.halted is not None:
            return self.halted
        if self.k == 0:  # stopped before step 0: nothing to judge
            return None
        if self.answers == 0:
            return f"no module answered in {self.k} steps (are the boards on the bus and running?)"
        if not self.liveness.alive:
            return f"every module was lost by the end (k = {self.k}); see the events"
        overran = self.counters.overruns > OVERRUN_SHARE * max(self.k, 1)
        if self.clock.period is not None and overran:
            return (
                f"the loop did not keep its period: {self.counters.overruns} of {self.k} steps "
                f"overran; {self.timing()}"
            )
        return None

    def run(self, steps: int, stop: Callable[[], bool] = lambda: False) -> Trajectory:
        """start, ``steps`` steps (or until ``stop()``), finish, safe state; never leaves the
        modules running."""
        reason = "end of run"
        self._stop = stop
        try:
            for w in self.warnings:
                self.emit(Level.WARNING, "timing", w)
            self.start()
            if self.realtime is not None and isinstance(self.clock, RealTime):
                for note in self.realtime.enter():
                    self.emit(Level.INFO, "realtime", note)
                self.clock.pacer.t0 = time.perf_counter()
            try:
                while self.k < steps and not stop():
                    self.step()
            except HaltError as e:  # ends the run (safe state, the final states read), said
                self.halted = str(e)
                self.emit(Level.ERROR, "run_halted", f"the run cannot go on: {e}")
            if stop() or self.halted is not None:
                reason = "stopped" if self.halted is None else f"halted: {self.halted}"
            return self.finish()
        except BaseException as e:
            reason = f"{type(e).__name__}: {e}"
            raise
        finally:
            if self.realtime is not None:
                self.realtime.leave()
            self.running = False
            self.safe_stop(reason)
            self.emit(Level.INFO, RUN_END, f"run ended at k = {self.k}: {reason}", k=self.k)
