"""``thmas-hil run``: the whole HIL system on embedded defaults, and what it leaves behind.

:func:`run_system` runs the gateway (with the emulated modules on its bus), the supervisor (the
config's ``supervisor.policy``) and the recorder, each on its own Zenoh session on loopback with
fresh per-run credentials, exactly as they would be across hosts (wired by
:mod:`thmas_hil.assembly`); the recording goes to ``<run folder>/recording.rrd``, and each
gateway's :class:`RunResult` writes its ``summary.json`` and ``events.log`` beside it.
"""

import json
import threading
from collections import Counter
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from thmas_hil.apps.bridge import GatewayBridge, wait_for
from thmas_hil.apps.clock import Lockstep
from thmas_hil.apps.gateway import Gateway
from thmas_hil.apps.pacing import TimingReport
from thmas_hil.apps.supervisor import Policy, Supervisor, policy_for
from thmas_hil.assembly import CREDENTIALS, arm_buses, hil_rig, loopback_deployment
from thmas_hil.config import BusSpec, Config
from thmas_hil.errors import StoppedError, ThmasError
from thmas_hil.link.messages import Event, Level, StepTelemetry
from thmas_hil.results.link_recorder import LinkRecorder, RecorderPace
from thmas_hil.results.rerun_recorder import Segments, log_currents
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.system import ResolvedSystem, resolve_arms
from thmas_hil.transport.files import Folder, Output
from thmas_hil.transport.zenoh_roles import (
    RECORDER_USER,
    SUPERVISOR_USER,
    client_spec,
    gateway_spec,
    router_spec,
)
from thmas_hil.transport.zenoh_session import open_session

#: the recording's (first) file in the run folder
RECORDING = "recording.rrd"
#: how long (s) the supervisor and the recorder may take to come up on loopback Zenoh
START_TIMEOUT = 30.0


@dataclass
class RunResult:
    """What a run leaves behind."""

    folder: Path
    #: every file of the recording (the first, :data:`RECORDING`, then its segments: one
    #: recording id)
    segments: list[Path]
    trajectory: Trajectory
    events: list[Event]
    counters: dict[str, int]
    recorded_steps: int
    lost_by_recorder: int
    stopped: bool
    #: how the loop kept time
    timing: TimingReport
    #: why the run failed (no module answered, all lost at the end), or None
    failure: str | None = None

    @property
    def recording(self) -> Path:
        """The recording's first file (:data:`RECORDING`)."""
        return self.segments[0]

    @property
    def faults(self) -> dict[str, int]:
        """The run's faults and warnings by kind (a lost module, a board's watchdog trip,
        rejected frames, ...): its events of level warning and above."""
        return dict(Counter(e.kind for e in self.events if e.level >= Level.WARNING))

    def summary(self) -> dict[str, Any]:
        """Its figures, as ``summary.json`` holds them."""
        return {
            "failure": self.failure,
            "faults": self.faults,
            **self.trajectory.summary(),
            "counters": self.counters,
            "recorded_steps": self.recorded_steps,
            "lost_by_recorder": self.lost_by_recorder,
            "stopped": self.stopped,
            "timing": self.timing.as_dict(),
            "recording": str(self.recording),
            "recording_segments": [str(p) for p in self.segments],
        }

    def report(self, title: str, steps: int, tolerance: float | None) -> str:
        """What ``thmas-hil run`` prints of it: the figures, the faults, the counters and
        how the loop kept time."""
        c, faults, traj = self.counters, self.faults, self.trajectory
        kinds = ", ".join(f"{kind} {n}" for kind, n in sorted(faults.items()))
        stopped = " (stopped: modules in safe state)" if self.stopped else ""
        return "\n".join((
            f"{title}: {traj.steps} of {steps} steps{stopped}",
            traj.summary_table(tolerance),
            f"faults and warnings: {sum(faults.values())}{f' ({kinds})' if kinds else ''}; "
            f"frames rejected {c['rejected']}, send failures {c['tx_failed']}, late steps "
            f"{c['late_steps']}, frames lost in transit {c['lost_in_transit']}, telemetry "
            f"dropped {c['telemetry_dropped']}, lost by the recorder {self.lost_by_recorder}",
            str(self.timing),
        ))  # fmt: skip

    def write(self, folder: Folder, suffix: str = "") -> None:
        """``summary<suffix>.json`` and ``events<suffix>.log`` in the run folder."""
        folder.write(
            f"summary{suffix}.json", json.dumps(self.summary(), indent=2, default=str), 0o644
        )
        folder.write(f"events{suffix}.log", "".join(f"{e}\n" for e in self.events), 0o644)


@dataclass
class _Arms:
    """The gateways of one run (one, or one per arm) and their Zenoh bridges."""

    systems: dict[str, ResolvedSystem]
    gateways: dict[str, Gateway]
    bridges: dict[str, GatewayBridge]


def run_system(
    cfg: Config,
    folder: Folder | Path,
    *,
    bus: BusSpec,
    bus_kwargs: dict[str, Any] | None = None,
    log: Output | None = None,
    boards: Literal["thread", "process"] | None = None,
    steps: int | None = None,
    connect: str | None = None,
    progress: Callable[[StepTelemetry], None] | None = None,
    stop: Callable[[], bool] = lambda: False,
    warn: Callable[[str], None] = lambda w: None,
) -> dict[str, RunResult]:
    """Run gateway, modules, supervisor and recorder; returns when the run ended or stopped,
    the results by gateway name. With ``cfg.arms`` every arm of a three-phase converter (each
    its own bus, gateway and boards; one supervisor doing nearest-level modulation; all
    through a Zenoh router), stepping side by side, each in lockstep. ``warn`` gets the
    resolved configs' warnings (Theorem 1, Remark 2) before step 0. ``folder``: the run
    folder (made with :class:`Folder`; a path is made so, replacing what is in it)."""
    if isinstance(folder, Path):
        with Folder.create(folder, force=True) as made:
            return run_system(
                cfg, made, bus=bus, bus_kwargs=bus_kwargs, log=log, boards=boards, steps=steps,
                connect=connect, progress=progress, stop=stop, warn=warn,
            )  # fmt: skip
    if log is not None and len(cfg.arms) > 1:
        raise ThmasError("--log: one trace per bus; a three-phase run has one bus per arm")
    cfg = loopback_deployment(cfg, folder)
    systems = resolve_arms(cfg, steps)
    arms = list(systems)
    for w in dict.fromkeys(w for s in systems.values() for w in s.warnings):
        warn(w)
    with ExitStack() as stack:
        sup_session, link, segments = _sessions(stack, cfg, folder, systems, connect)
        policy = policy_for(cfg, systems)
        run = _wire(stack, cfg, systems, link, bus, policy, log=log, boards=boards, stop=stop,
                    progress=progress, bus_kwargs=bus_kwargs or {}, warn=warn)  # fmt: skip
        supervisor = Supervisor(sup_session, cfg, arms, policy=policy, report=lambda s: None)
        stack.callback(supervisor.close)
        begun = _started(run, {name: policy.pending(name) for name in arms}, supervisor, stop)
        stop_supervisor = supervisor.start()  # it takes in telemetry all along (bounded)
        trajectories, errors = _step_side_by_side(run.gateways, systems, stop)
        for b in run.bridges.values():
            b.close()
        if begun:  # every step's telemetry (x(K) too), as long as the recorder progresses
            link.wait_until({name: gw.k for name, gw in run.gateways.items()})
        stop_supervisor()
        if errors:
            raise errors[0]
    results = {
        name: _result(run, name, trajectories[name], link, begun, folder, segments) for name in arms
    }
    for name, result in results.items():
        result.write(folder, "" if len(arms) == 1 else f"-{name}")
    return results


def _sessions(
    stack: ExitStack,
    cfg: Config,
    folder: Folder,
    systems: dict[str, ResolvedSystem],
    connect: str | None,
) -> tuple[Any, LinkRecorder, Segments]:
    """The router (when the config has one: every app is its client), the supervisor's
    session, and the recorder (for a viewer at ``connect`` too) on its own session, started,
    with the recording it writes (:func:`_recording`)."""
    segments = _recording(cfg, folder, systems, connect)
    stack.callback(segments.stream.disconnect)
    if cfg.zenoh.router is not None:
        stack.enter_context(open_session(router_spec(cfg)))
    sup_session = stack.enter_context(open_session(client_spec(cfg, SUPERVISOR_USER)))
    rec_session = stack.enter_context(open_session(client_spec(cfg, RECORDER_USER)))
    link = LinkRecorder(
        rec_session,
        cfg.system.name,
        list(systems),
        segments.stream,
        cfg.system.N,
        cfg.system.Ts,
        live=connect is not None,
        segments=segments,
    )
    stack.callback(link.close)
    link.start()
    return sup_session, link, segments


def _recording(
    cfg: Config, folder: Folder, systems: dict[str, ResolvedSystem], connect: str | None
) -> Segments:
    """``config.json`` (the credentials by their file's name) and the recording's stream in
    segments of the run folder, the converter's currents logged already."""
    record = cfg.model_dump(mode="json")
    record["zenoh"]["credentials"] = str(folder.path / CREDENTIALS)
    folder.write("config.json", json.dumps(record, indent=2), 0o644)
    segments = Segments.open(
        folder.output(RECORDING),
        lambda path: folder.output(path.name),
        connect=connect,
        recording_id=folder.path.name,
        n_modules=cfg.system.N,
        groups=list(systems) if cfg.arms else None,
    )
    log_currents(segments.stream, systems)
    return segments


def _wire(
    stack: ExitStack,
    cfg: Config,
    systems: dict[str, ResolvedSystem],
    link: LinkRecorder,
    bus: BusSpec,
    policy: Policy,
    *,
    log: Output | None,
    boards: Literal["thread", "process"] | None,
    stop: Callable[[], bool],
    progress: Callable[[StepTelemetry], None] | None,
    bus_kwargs: dict[str, Any],
    warn: Callable[[str], None],
) -> _Arms:
    """Each gateway's rig (:func:`~thmas_hil.assembly.hil_rig`) and Zenoh bridge; in lockstep
    the recorder paces the loop (nothing lost to speed), and so does a policy that decides
    every period (each decision applied at its boundary)."""
    run = _Arms(systems, {}, {})
    channels = arm_buses(bus, systems)
    for name, system in systems.items():
        rig = stack.enter_context(
            hil_rig(system, channels[name], log=log, boards=boards, stop=stop, **bus_kwargs)
        )
        for w in rig.gateway.warnings:
            warn(w)
        session = stack.enter_context(open_session(gateway_spec(cfg, name)))
        clock = rig.gateway.clock
        lockstep = isinstance(clock, Lockstep)
        bridge = GatewayBridge.from_config(session, cfg, name, lossless=lockstep)
        if isinstance(clock, Lockstep):
            clock.paced_by.append(RecorderPace(link, name))
        bridge.attach(rig.gateway, policy.every_period)
        if progress is not None and not run.gateways:
            rig.gateway.hooks.append(progress)
        run.gateways[name] = rig.gateway
        run.bridges[name] = bridge
    return run


def _started(
    run: _Arms, wanted: dict[str, int], supervisor: Supervisor, stop: Callable[[], bool]
) -> bool:
    """Before step 0: the recorder and the supervisor listen (their tokens are there) and
    every decision the policy sends ahead has arrived at its gateway. ``False`` when the run
    was stopped meanwhile (nothing ran)."""
    try:
        ready = wait_for(
            lambda: all(
                b.subscribed() and b.supervised and b.poll() >= wanted[g]
                for g, b in run.bridges.items()
            ),
            START_TIMEOUT,
            stop,
            "the supervisor and the recorder",
            tick=supervisor.poll,
        )
    except StoppedError:
        return False
    if not ready:
        raise ThmasError(
            f"the supervisor and recorder did not come up within {START_TIMEOUT:g} s on "
            "loopback Zenoh"
        )
    return True


def _result(
    run: _Arms,
    name: str,
    traj: Trajectory,
    link: LinkRecorder,
    begun: bool,
    folder: Folder,
    segments: Segments,
) -> RunResult:
    """Gateway ``name``'s result; a lockstep run whose recorder lost steps failed."""
    gw = run.gateways[name]
    rec = link.recorders[name]
    lost = rec.lost + max(gw.k - link.last_k.get(name, -1), 0)  # gaps and the tail
    failure = gw.verdict()
    if failure is None and link.failure is not None:
        failure = f"the recorder stopped: {link.failure}"
    if failure is None and lost and begun and isinstance(gw.clock, Lockstep):
        failure = f"the recorder lost {lost} of {gw.k + 1} steps (lockstep loses none)"
    return RunResult(
        folder=folder.path,
        segments=list(segments.paths),
        trajectory=traj,
        events=list(gw.events),
        counters=gw.counters.as_dict()
        | {"rejected": gw.guard.rejected, "telemetry_dropped": run.bridges[name].dropped},
        recorded_steps=rec.logged,
        lost_by_recorder=lost,
        stopped=traj.steps < run.systems[name].steps,
        timing=gw.timing(),
        failure=failure,
    )


def _step_side_by_side(
    gateways: dict[str, Gateway], systems: dict[str, ResolvedSystem], stop: Callable[[], bool]
) -> tuple[dict[str, Trajectory], list[BaseException]]:
    """Every gateway's run, in this thread when there is one, else one thread each."""
    trajectories: dict[str, Trajectory] = {}
    errors: list[BaseException] = []

    def one(name: str) -> None:
        try:
            trajectories[name] = gateways[name].run(systems[name].steps, stop=stop)
        except BaseException as e:  # carried to the caller's thread
            errors.append(e)

    if len(gateways) == 1:
        one(next(iter(gateways)))
        return trajectories, errors
    threads = [threading.Thread(target=one, args=(n,), name=f"gateway-{n}") for n in gateways]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return trajectories, errors
