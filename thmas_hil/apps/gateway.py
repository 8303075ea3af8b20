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

import errno
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Literal, Protocol

import can
import numpy as np

from thmas_hil.algorithm.leader import Decision, LeaderLayer
from thmas_hil.algorithm.schedulers import scheduler
from thmas_hil.apps.commands import CommandError, Limits, check, profile_commands
from thmas_hil.apps.liveness import Liveness
from thmas_hil.apps.pacing import Pacer
from thmas_hil.apps.telemetry import Hook, TrajectoryRecorder
from thmas_hil.config import MmcPlant
from thmas_hil.protocol.codec import Codec, Rejected, RejectReason
from thmas_hil.protocol.frames import (
    K_MODULO,
    Frame,
    Gain,
    Nmt,
    NmtCommand,
    NmtState,
    Reference,
    State,
    Status,
    TopologyCode,
    sync_frames,
)
from thmas_hil.protocol.messages import Action, Command, Event, Level, StepTelemetry
from thmas_hil.protocol.rx import RxGuard
from thmas_hil.simulation.trajectory import Trajectory
from thmas_hil.system import ResolvedSystem

EventHook = Callable[[Event], None]
#: first wait after a refused send (s); doubles each attempt
BACKOFF = 100e-6


class CommandSource(Protocol):
    """Where the higher layer's commands come from (YAML profile, Zenoh supervisor)."""

    def take(self, m: int) -> list[Command]:
        """Commands to apply at the boundary of period m, oldest first."""


class ProfileSource:
    """The config's ``supervisor.profile``, one command per listed period."""

    def __init__(self, system: ResolvedSystem) -> None:
        self._by_m = profile_commands(system.decisions)

    def take(self, m: int) -> list[Command]:
        cmd = self._by_m.get(m)
        return [cmd] if cmd is not None else []


@dataclass
class BusCounters:
    """Traffic and trouble on the gateway's bus handle."""

    tx_frames: int = 0
    tx_retries: int = 0
    tx_failed: int = 0
    rx_frames: int = 0
    error_frames: int = 0
    stale_states: int = 0
    late_steps: int = 0
    overruns: int = 0

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in _COUNTER_NAMES}


_COUNTER_NAMES = tuple(f.name for f in fields(BusCounters))


class Gateway:
    """The leader of one TH-MAS on one bus.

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
    """

    def __init__(
        self,
        system: ResolvedSystem,
        bus: can.BusABC,
        source: CommandSource | None = None,
        mode: Literal["lockstep", "realtime"] | None = None,
    ) -> None:
        cfg = system.config
        self.system = system
        self.cfg = cfg
        self.gw = cfg.gateway
        self.bus = bus
        self.source = source if source is not None else ProfileSource(system)
        self.mode = mode or self.gw.mode
        self.N = system.N
        self.M = system.M
        self.codec = Codec(self.N, cfg.can.id_offset)
        self.counters = BusCounters()
        self.events: deque[Event] = deque(maxlen=1000)
        self.event_hooks: list[EventHook] = []
        self.hooks: list[Hook] = []
        self.guard = RxGuard(self.codec, on_reject=self._on_reject)
        self.topology = system.topology
        self.scheduler = scheduler(cfg.control.scheduler, self.N)
        self.w_max = float(np.max(np.abs(system.w())))
        first = system.decisions[0]
        assert first.sigma is not None and first.x_leader is not None
        self.leader = LeaderLayer(self.M, first.sigma, first.x_leader, cfg.control.k_fb)
        self.liveness = Liveness(
            list(range(1, self.N + 1)), self.gw.lost_after, self.gw.rejoin_after
        )
        self._available = tuple(range(1, self.N + 1))
        self.x = np.full(self.N, np.nan)  # last heard x_i (float32 values)
        self.n_prev = np.zeros(self.N, dtype=np.int8)
        self.nmt: dict[int, NmtState] = {}
        self._queued: list[Command] = []
        self._last_ref: tuple[float, int] | None = None
        self._last_gain: float | None = None
        self._ref_alive = 0
        self._gain_alive = 0
        self._clipped = False
        self._restart_at: dict[int, int] = {}
        self.k = 0
        period = self.gw.period or cfg.system.Ts
        self.pacer = Pacer(period) if self.mode == "realtime" else None
        self.recorder = TrajectoryRecorder(self.N, self.M, self.w_max, cfg.control.quantised)
        if self.gw.keep_trajectory:
            self.hooks.append(self.recorder)
        self.running = True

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
        msg = self.codec.encode(frame)
        delay = BACKOFF
        for attempt in range(self.gw.send_attempts):
            try:
                self.bus.send(msg)
                self.counters.tx_frames += 1
                return True
            except (can.CanError, OSError) as e:
                self.counters.tx_retries += attempt < self.gw.send_attempts - 1
                last = e
                time.sleep(delay)
                delay *= 2
        self.counters.tx_failed += 1
        code = getattr(last, "errno", None) or getattr(last, "error_code", None)
        why = "transmit buffer full (ENOBUFS)" if code == errno.ENOBUFS else str(last)
        self.emit(
            Level.ERROR,
            "bus_error",
            f"{frame.MESSAGE} not sent after {self.gw.send_attempts} attempts: {why}",
        )
        return False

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
    def _boundary(self, k: int) -> Decision | None:
        """At k = mM: check the commands due (those for this period or sooner, and those for
        no particular one) that arrived since the last boundary, in order."""
        m = k // self.M
        self._queued.extend(self.source.take(m))
        due = [c for c in self._queued if c.m is None or c.m <= m]
        if not due:
            return None
        self._queued = [c for c in self._queued if c.m is not None and c.m > m]
        sigma, k_fb = self.leader.sigma, self.leader.k_fb
        decision = Decision()
        for cmd in due:
            if cmd.action is not None:
                self._act(cmd, k)
                continue
            lim = Limits(
                self.N,
                len(self._available),
                sigma,
                k_fb,
                self.w_max,
                self.topology,
                isinstance(self.cfg.plant, MmcPlant),
            )
            try:
                d = check(cmd, lim)
            except CommandError as e:
                self.emit(Level.WARNING, "command_refused", str(e), id=cmd.id, source=cmd.source)
                continue
            decision = Decision(
                sigma=d.sigma if d.sigma is not None else decision.sigma,
                x_leader=d.x_leader if d.x_leader is not None else decision.x_leader,
                k_fb=d.k_fb if d.k_fb is not None else decision.k_fb,
            )
            sigma = d.sigma if d.sigma is not None else sigma
            k_fb = d.k_fb if d.k_fb is not None else k_fb
            self.emit(
                Level.INFO,
                "command_applied",
                f"command {cmd.id} from {cmd.source} applied at k = {k}",
                id=cmd.id,
                k=k,
                source=cmd.source,
            )
        return decision

    def _act(self, cmd: Command, k: int) -> None:
        assert cmd.action is not None
        nmt = {
            Action.START: NmtCommand.START,
            Action.STOP: NmtCommand.STOP,
            Action.SAFE: NmtCommand.ENTER_SAFE_STATE,
        }[cmd.action]
        self.command_all(nmt)
        self.emit(
            Level.INFO,
            "command_applied",
            f"{nmt.name} sent to all modules at k = {k}",
            id=cmd.id,
            k=k,
            source=cmd.source,
        )

    def _update_available(self) -> None:
        alive = tuple(self.liveness.alive)
        if alive != self._available and alive:
            self._available = alive
            self.scheduler.set_available([i - 1 for i in alive])

    def step(self) -> StepTelemetry:
        """Run step k; returns its telemetry."""
        k = self.k
        decision = self._boundary(k) if k % self.M == 0 else None
        ctx = self.leader.begin_step(k, decision)
        self._update_available()
        n_alive = len(self._available)
        sigma = min(ctx.sigma, n_alive)
        if sigma < ctx.sigma and not self._clipped:
            self.emit(
                Level.WARNING,
                "sigma_clipped",
                f"sigma = {ctx.sigma} clipped to N_alive = {n_alive}",
                sigma=sigma,
            )
        self._clipped = sigma < ctx.sigma
        heard = np.append(
            np.nan_to_num(self.x, nan=float(np.float32(ctx.x_leader))),
            float(np.float32(ctx.x_leader)),
        )
        active = tuple(int(i) + 1 for i in self.scheduler.next(sigma, heard))
        if self.pacer is not None:
            late = self.pacer.wait()
            self.counters.overruns = self.pacer.overruns
            if late > self.pacer.period:
                self.counters.late_steps += 1
        self._send_parameters(k, ctx.x_leader, sigma, ctx.k_fb)
        for seg in sync_frames(k, active, self.N):
            self.send(seg)
        answered = self._collect(k)
        lost, back = self.liveness.update(answered)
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
        rec = StepTelemetry(
            k=k,
            m=k // self.M,
            sigma=sigma,
            x_leader=float(np.float32(ctx.x_leader)),
            x=self._reported(answered),
            n_prev=self.n_prev.copy(),
            active=active,
            alive=self._available,
            wall=time.time(),
            counters=self.counters.as_dict() | {"rejected": self.guard.rejected},
        )
        for hook in self.hooks:
            hook(rec)
        self.k += 1
        return rec

    def _send_parameters(self, k: int, x_leader: float, sigma: int, k_fb: float) -> None:
        periodic = k % self.M == 0
        if periodic or self._last_ref != (x_leader, sigma):
            self._ref_alive = (self._ref_alive + 1) % 16
            self.send(Reference(x_leader, (k // self.M) % 65536, sigma, self._ref_alive))
            self._last_ref = (x_leader, sigma)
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

    def _collect(self, k: int) -> set[int]:
        """Receive until every live module sent its STATE of step k (or time is up)."""
        k_wire = k % K_MODULO
        answered: set[int] = set()
        waiting = set(self.liveness.alive)  # (when every module is lost, nobody is waited for)
        if self.pacer is not None:
            deadline = time.perf_counter() + max(self.pacer.remaining(), 0.0)
        else:
            deadline = time.perf_counter() + self.gw.step_timeout
        # lost modules are not waited for, but their answers are taken for a short grace after
        # the live ones (else a lost module whose frame comes last could never rejoin)
        lost = set(range(1, self.N + 1)) - waiting
        while True:
            left = deadline - time.perf_counter()
            if not waiting:
                if not lost - answered:
                    break
                left = min(left, self.gw.rejoin_grace)
            if left <= 0:
                break
            msg = self.bus.recv(timeout=left)
            if msg is None:
                break
            self.counters.rx_frames += 1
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
            frame = self.guard.accept(msg)
            if isinstance(frame, State):
                if frame.k != k_wire:
                    self.guard.reject(
                        Rejected(
                            RejectReason.STALE_STEP,
                            msg.arbitration_id,
                            bytes(msg.data),
                            f"STATE of module {frame.module} for step {frame.k}, expected {k_wire}",
                        )
                    )
                    continue
                self._on_state(frame, k)
                if frame.operational:
                    answered.add(frame.module)
                    waiting.discard(frame.module)
            elif isinstance(frame, Status):
                self._on_status(frame, k)
        if waiting:
            self.counters.late_steps += 1
        return answered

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
        if st.nmt_state == NmtState.BOOT_UP:
            self.guard.forget(State, st.module)
            self.emit(Level.INFO, "module_boot", f"module {st.module} booted", module=st.module)
        if st.nmt_state in (NmtState.PRE_OPERATIONAL, NmtState.SAFE, NmtState.STOPPED):
            self._restart(st.module, k, st.nmt_state.name.lower())

    def _restart(self, module: int, k: int, why: str) -> None:
        """Bring a module that is not operational back, at most once per M steps (a START the
        bus refused is tried again at the next step)."""
        if not self.running or k - self._restart_at.get(module, -self.M) < self.M:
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
        x_leader = self.leader.begin_step(k).x_leader
        for seg in sync_frames(k, [], self.N):
            self.send(seg)
        answered = self._collect(k)
        final = StepTelemetry(
            k=k,
            m=k // self.M,
            sigma=0,
            x_leader=float(np.float32(x_leader)),
            x=self._reported(answered),
            n_prev=self.n_prev.copy(),
            active=(),
            alive=self._available,
            wall=time.time(),
            counters=self.counters.as_dict() | {"rejected": self.guard.rejected},
        )
        for hook in self.hooks:
            if hook is not self.recorder:
                hook(final)
        traj = self.recorder.trajectory(final)
        traj.config = self.cfg.model_dump(mode="json")
        traj.warnings = list(self.system.warnings)
        return traj

    def run(self, steps: int, stop: Callable[[], bool] = lambda: False) -> Trajectory:
        """start, ``steps`` steps (or until ``stop()``), finish, safe state; never leaves the
        modules running."""
        reason = "end of run"
        try:
            self.start()
            while self.k < steps and not stop():
                self.step()
            if stop():
                reason = "stopped"
            return self.finish()
        except BaseException as e:
            reason = f"{type(e).__name__}: {e}"
            raise
        finally:
            self.running = False
            self.safe_stop(reason)
