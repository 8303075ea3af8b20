"""The one place that wires the system: bus, codec, rack of boards, gateway, Zenoh bridge,
supervisor and recorder, built from a resolved config.

``thmas-hil run``, ``gateway``, ``modules``, the fault campaign and the tests all build their
rigs here (and only here does :mod:`thmas_hil` import :mod:`firmware_model`, the boards).
:func:`run_system` is the whole HIL system on embedded defaults: gateway (with the emulated
modules on its bus), supervisor (the config's profile) and recorder, each on its own Zenoh
session on loopback with fresh per-run credentials, exactly as they would be across hosts; the
recording goes to ``<run folder>/recording.rrd``.
"""

import json
import secrets
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import can
import numpy as np
import rerun as rr

from firmware_model.cboard import socketcan_command
from firmware_model.rack import (
    ModuleRack,
    RigLink,
    parse_ids,
    rack_process,
    rack_thread,
    receive_ids,
    thread_link,
)
from thmas_hil.apps.bridge import GatewayBridge
from thmas_hil.apps.clock import Lockstep
from thmas_hil.apps.commands import CommandSource
from thmas_hil.apps.gateway import Gateway
from thmas_hil.apps.pacing import TimingReport
from thmas_hil.apps.supervisor import NlmPolicy, ProfilePolicy, Supervisor
from thmas_hil.apps.zenoh_roles import (
    RECORDER_USER,
    ROLES,
    SUPERVISOR_USER,
    client_spec,
    gateway_spec,
    router_spec,
)
from thmas_hil.config import Config
from thmas_hil.errors import BusError, ConfigError, ThmasError
from thmas_hil.link.messages import Event, Level, StepTelemetry
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import FRAME_TYPES, State, Status
from thmas_hil.results.link_recorder import LinkRecorder, RecorderPace
from thmas_hil.results.rerun_recorder import log_series, open_stream
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.system import ResolvedSystem, arm_config, plant_for, resolve
from thmas_hil.transport.canbus import BusSpec, Trace, kernel_filters, open_bus
from thmas_hil.transport.files import Folder, Output
from thmas_hil.transport.loopback import zenoh_endpoint
from thmas_hil.transport.pairbus import PairBus, pair
from thmas_hil.transport.zenoh_session import open_session

__all__ = [
    "GATEWAY",
    "ModuleRack",
    "Rig",
    "RunResult",
    "codec_for",
    "embedded",
    "hil_rig",
    "module_rack",
    "native_boards",
    "open_gateway_bus",
    "parse_ids",
    "rack_thread",
    "receive_ids",
    "run_system",
]

GATEWAY = "gw0"
#: steps of the converter's currents logged at a time
CURRENT_CHUNK = 1 << 20


def codec_for(cfg: Config) -> Codec:
    """The rig's one codec (frame layouts compiled once)."""
    return Codec(cfg.system.N, cfg.can.id_offset)


def gateway_ids(codec: Codec) -> list[int]:
    """The frame IDs a gateway listens to: the boards' STATE and STATUS, and its own frames'
    IDs (a frame there that it did not send is someone else's: counted, reported)."""
    return codec.ids(State, Status, *Gateway.SENDS)


def open_gateway_bus(
    bus: str | None, codec: Codec, *, filtered: bool = True, **kwargs: Any
) -> can.BusABC:
    """The gateway's bus handle: only the frames of :func:`gateway_ids` wake it (unfiltered:
    error frames pass too, which python-can otherwise filters out in software)."""
    return open_bus(bus, filters=gateway_ids(codec) if filtered else None, **kwargs)


def module_rack(
    cfg: Config,
    bus: str | None,
    codec: Codec,
    ids: Iterable[int] | None = None,
    impl: Literal["python", "c"] | None = None,
    rig: RigLink | None = None,
    **kwargs: Any,
) -> ModuleRack:
    """Emulated boards (all of them by default; ``impl`` overrides ``modules.impl``) on a bus
    handle of their own; ``rig`` links them to a gateway of this process."""
    handle = open_bus(bus, filters=receive_ids(codec), **kwargs)
    ids = ids if ids is not None else range(1, cfg.system.N + 1)
    return ModuleRack(cfg, ids, handle, codec=codec, impl=impl, rig=rig)


def native_boards(
    cfg: Config, bus: str, ids: list[int], impl: str | None, duration: float | None
) -> list[str] | None:
    """The command that runs boards ``ids`` as the standalone C program, when the C core is
    asked for on SocketCAN (``None`` otherwise: the boards run in this process)."""
    spec = BusSpec.parse(bus)
    if (impl or cfg.modules.impl) != "c" or spec.interface != "socketcan" or not spec.channel:
        return None
    cmd = socketcan_command(cfg, spec.channel, ids)
    return cmd + (["--duration", repr(duration)] if duration is not None else [])


@dataclass
class Rig:
    """A gateway and (optionally) the emulated boards on one bus, sharing one codec."""

    system: ResolvedSystem
    codec: Codec
    gateway: Gateway
    #: the boards when they run in a thread of this process
    rack: ModuleRack | None
    bus: str
    #: the boards' process when they run in one of their own
    boards_pid: int | None = None


#: buses without wire time (nothing to check a real-time period against)
UNTIMED = {"virtual"}


@contextmanager
def hil_rig(
    system: ResolvedSystem,
    bus: str,
    *,
    modules: bool = True,
    boards: Literal["thread", "process"] | None = None,
    wrap: Callable[[can.BusABC], can.BusABC] | None = None,
    filtered: bool = True,
    source: CommandSource | None = None,
    mode: Literal["lockstep", "realtime"] | None = None,
    log: Output | None = None,
    linked: bool = True,
    stop: Callable[[], bool] = lambda: False,
    **bus_kwargs: Any,
) -> Iterator[Rig]:
    """Gateway (the caller's thread) and, with ``modules``, every emulated board on ``bus``;
    ``wrap`` wraps the gateway's bus handle, ``source`` replaces the config's profile, ``log``
    is a trace file of every frame on the bus (``can.Logger``, format by suffix).

    The boards run in a thread, or with ``boards="process"`` (the default in real time,
    ``gateway.realtime.boards``) in a process of their own: on a virtual bus they then reach
    the gateway through a socket pair. ``linked`` (the default): the boards and the gateway
    tell each other their progress, so that a busy host never makes either look late
    (:mod:`thmas_hil.apps.clock`, :mod:`firmware_model.rack`); unlinked boards keep time as
    real boards do. Everything is shut down when the block ends."""
    cfg = system.config
    codec = codec_for(cfg)
    mode = mode or cfg.gateway.mode
    if boards is None:
        boards = cfg.gateway.realtime.boards if mode == "realtime" else "thread"
    spec = BusSpec.parse(bus)
    paired = modules and boards == "process" and spec.interface in UNTIMED
    bitrate = (
        None
        if paired or spec.interface in UNTIMED
        else (bus_kwargs.get("bitrate") or cfg.can.bitrate)
    )
    # boards in real time just below the loop's own priority (they stand for hardware)
    rt = cfg.gateway.realtime
    priority = rt.priority - 1 if mode == "realtime" and rt.priority and rt.priority > 1 else None
    with ExitStack() as stack:
        rack = None
        pid = None
        evidence = None
        if log is not None:
            if paired:
                raise BusError(
                    "--log with the boards in a process of their own on a virtual bus: the "
                    "trace cannot hear their socket pair (gateway.realtime.boards: thread, or "
                    "a SocketCAN bus)"
                )
            stack.callback(Trace(bus, log, **bus_kwargs).close)
        if paired:
            mine, theirs = pair()
            handle: can.BusABC = PairBus(mine, bus, can_filters=kernel_filters(gateway_ids(codec)))
            stack.callback(handle.shutdown)
            pid, evidence = stack.enter_context(
                rack_process(
                    cfg, range(1, system.N + 1), theirs, priority, linked=linked, stop=stop
                )
            )
            stack.callback(mine.shutdown, socket.SHUT_WR)  # after the last command: boards end
        else:
            handle = open_gateway_bus(bus, codec, filtered=filtered, **bus_kwargs)
            stack.callback(handle.shutdown)
            if modules and boards == "process":
                ids = range(1, system.N + 1)
                pid, evidence = stack.enter_context(
                    rack_process(cfg, ids, bus, priority, linked=linked, stop=stop, **bus_kwargs)
                )
            elif modules:
                link = thread_link() if linked else None
                rack = module_rack(cfg, bus, codec, rig=link, **bus_kwargs)
                evidence = stack.enter_context(rack_thread(rack))
        if wrap is not None:
            handle = wrap(handle)
            stack.callback(handle.shutdown)
        gateway = Gateway(
            system, handle, source, mode=mode, codec=codec, bitrate=bitrate, boards=evidence
        )
        yield Rig(system, codec, gateway, rack, bus, pid)


@dataclass
class RunResult:
    """What a run leaves behind."""

    folder: Path
    recording: Path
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
    def faults(self) -> dict[str, int]:
        """The run's faults and warnings by kind (a lost module, a board's watchdog trip,
        rejected frames, ...): its events of level warning and above."""
        return dict(Counter(e.kind for e in self.events if e.level >= Level.WARNING))

    def summary(self) -> dict[str, Any]:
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
        }


CREDENTIALS = "zenoh-users"


def embedded(cfg: Config, folder: Folder) -> Config:
    """``cfg`` with fresh loopback endpoints and fresh credentials in ``folder`` (a 0600 file
    from its first byte, in a 0700 folder of this user's; the sessions read it through the
    folder's descriptor, so renaming the folder changes nothing): one gateway, or with
    ``arms`` one per arm and a Zenoh router they all go through."""
    folder.write(CREDENTIALS, "".join(f"{u}:{secrets.token_urlsafe(18)}\n" for u in ROLES))
    names = [arm.name for arm in cfg.arms] or [GATEWAY]
    update: dict[str, Any] = {
        "gateways": {name: zenoh_endpoint() for name in names},
        "credentials": folder.fd_path(CREDENTIALS),
    }
    if cfg.arms:
        update["router"] = zenoh_endpoint()
    return cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update=update)})


def run_system(
    cfg: Config,
    folder: Folder | Path,
    *,
    bus: str,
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
    cfg = embedded(cfg, folder)
    arms = {arm.name: arm_config(cfg, arm, steps) for arm in cfg.arms} or {GATEWAY: cfg}
    systems = {name: resolve(arm, steps) for name, arm in arms.items()}
    for w in dict.fromkeys(w for s in systems.values() for w in s.warnings):
        warn(w)
    record = cfg.model_dump(mode="json")  # (the credentials by their name, for the reader)
    record["zenoh"]["credentials"] = str(folder.path / CREDENTIALS)
    folder.write("config.json", json.dumps(record, indent=2), 0o644)
    recording = folder.path / "recording.rrd"
    names = list(arms)
    stream = open_stream(
        folder.output("recording.rrd"),
        connect=connect,
        recording_id=folder.path.name,
        n_modules=cfg.system.N,
        groups=names if cfg.arms else None,
    )
    log_currents(stream, cfg, steps)
    with ExitStack() as stack:
        stack.callback(stream.disconnect)
        if cfg.zenoh.router is not None:  # the router first: every app is its client
            stack.enter_context(open_session(router_spec(cfg)))
        sup_session = stack.enter_context(open_session(client_spec(cfg, SUPERVISOR_USER)))
        rec_session = stack.enter_context(open_session(client_spec(cfg, RECORDER_USER)))
        link = LinkRecorder(
            rec_session, cfg.system.name, names, stream, cfg.system.N, cfg.system.Ts
        )
        stack.callback(link.close)
        link.start()
        gateways: dict[str, Gateway] = {}
        bridges: dict[str, GatewayBridge] = {}
        channels = arm_buses(cfg, bus, systems)
        for name, system in systems.items():
            rig = stack.enter_context(
                hil_rig(
                    system,
                    channels[name],
                    log=log,
                    boards=boards,
                    stop=stop,
                    **(bus_kwargs or {}),
                )
            )
            for w in rig.gateway.warnings:
                warn(w)
            session = stack.enter_context(open_session(gateway_spec(cfg, name)))
            clock = rig.gateway.clock
            lockstep = isinstance(clock, Lockstep)
            bridges[name] = GatewayBridge.from_config(session, cfg, name, lossless=lockstep)
            bridges[name].attach(rig.gateway)
            if isinstance(clock, Lockstep):  # the recorder keeps up: nothing lost to speed
                clock.downstream = RecorderPace(link, name)
            if progress is not None and name == names[0]:
                rig.gateway.hooks.append(progress)
            gateways[name] = rig.gateway
        policy = NlmPolicy(cfg, steps) if cfg.arms else ProfilePolicy(cfg)
        wanted = {name: policy.pending(name) for name in names}
        supervisor = Supervisor(sup_session, cfg, names, policy=policy, report=lambda s: None)
        stack.callback(supervisor.close)
        # before step 0: the recorder listens and every decision has arrived at its gateway
        deadline = time.monotonic() + 30
        while not stop() and not all(
            b.subscribed() and b.poll() >= wanted[g] for g, b in bridges.items()
        ):
            supervisor.poll()
            if time.monotonic() > deadline:
                raise ThmasError(
                    "the supervisor and recorder did not come up within 30 s on loopback Zenoh"
                )
            time.sleep(0.01)
        begun = not stop()  # (stopped before step 0: nothing ran, nothing to record)
        stop_supervisor = supervisor.start()  # it takes in telemetry all along (bounded)
        trajectories, errors = _step_side_by_side(gateways, systems, stop)
        for b in bridges.values():
            b.close()
        if begun:  # every step's telemetry (x(K) too), as long as the recorder progresses
            link.wait_until({name: gw.k for name, gw in gateways.items()})
        stop_supervisor()
        if errors:
            raise errors[0]
    results = {}
    for name, gw in gateways.items():
        rec = link.recorders[name]
        traj = trajectories[name]
        lost = rec.lost + max(gw.k - link.last_k.get(name, -1), 0)  # gaps and the tail
        failure = gw.verdict()
        if failure is None and link.failure is not None:
            failure = f"the recorder stopped: {link.failure}"
        if failure is None and lost and begun and isinstance(gw.clock, Lockstep):
            failure = f"the recorder lost {lost} of {gw.k + 1} steps (lockstep loses none)"
        results[name] = RunResult(
            folder=folder.path,
            recording=recording,
            trajectory=traj,
            events=list(gw.events),
            counters=gw.counters.as_dict()
            | {"rejected": gw.guard.rejected, "telemetry_dropped": bridges[name].dropped},
            recorded_steps=rec.logged,
            lost_by_recorder=lost,
            stopped=traj.steps < systems[name].steps,
            timing=gw.timing(),
            failure=failure,
        )
        suffix = "" if len(arms) == 1 else f"-{name}"
        summary = json.dumps(results[name].summary(), indent=2, default=str)
        folder.write(f"summary{suffix}.json", summary, 0o644)
        folder.write(f"events{suffix}.log", "".join(f"{e}\n" for e in results[name].events), 0o644)
    return results


def arm_buses(cfg: Config, bus: str, systems: dict[str, ResolvedSystem]) -> dict[str, str]:
    """Each arm's bus: its own ``arms[i].bus``, else on the run's virtual default a channel of
    its own (``<bus>-<arm>``), else the run's bus, shared. Arms sharing a bus must use ID
    ranges apart (``arms[i].id_offset``): refused, naming both, when they would not."""
    out: dict[str, str] = {}
    for name in systems:
        arm = next((a for a in cfg.arms if a.name == name), None)
        if arm is not None and arm.bus is not None:
            out[name] = arm.bus
        elif len(systems) > 1 and BusSpec.parse(bus).interface == "virtual":
            out[name] = f"{bus}-{name}"
        else:
            out[name] = bus
    used: dict[str, dict[int, str]] = {}
    for i, (name, system) in enumerate(systems.items()):
        ids = set(codec_for(system.config).ids(*FRAME_TYPES))
        taken = used.setdefault(out[name], {})
        clash = sorted(ids & taken.keys())
        if clash:
            raise ConfigError(
                f"arms {taken[clash[0]]} and {name} share bus {out[name]} and frame ID "
                f"0x{clash[0]:03X}: give them id_offsets apart (arms[{i}].id_offset) or buses "
                "of their own",
                key=f"arms[{i}].id_offset",
            )
        taken.update(dict.fromkeys(ids, name))
    return out


def log_currents(stream: rr.RecordingStream, cfg: Config, steps: int | None = None) -> None:
    """A three-phase converter's currents over the run, from each arm's plant: the arm
    currents ``/currents/i_arm/<arm>`` and each leg's phase current (upper minus lower arm)
    ``/currents/phase/leg<degrees>``. Nothing for a config without arms."""
    if not cfg.arms:
        return
    plants = {arm.name: plant_for(arm_config(cfg, arm, steps)) for arm in cfg.arms}
    total = (steps or cfg.system.steps) + 1
    for start in range(0, total, CURRENT_CHUNK):  # a chunk at a time: memory O(1) in K
        k = np.arange(start, min(start + CURRENT_CHUNK, total))
        current = {name: plant.current(k) for name, plant in plants.items()}
        for name, values in current.items():
            log_series(stream, f"/currents/i_arm/{name}", k, values, cfg.system.Ts)
        for leg in sorted({arm.leg for arm in cfg.arms}):
            sides = {a.side: current[a.name] for a in cfg.arms if a.leg == leg}
            if len(sides) == 2:
                log_series(stream, f"/currents/phase/leg{leg:g}", k,
                           sides["upper"] - sides["lower"], cfg.system.Ts)  # fmt: skip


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
