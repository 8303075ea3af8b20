"""``thmas-hil run``: the whole HIL system from one config on embedded defaults.

Gateway (with the emulated modules on its bus), supervisor (the config's profile) and recorder
each open their own Zenoh session on loopback, with fresh per-run credentials, exactly as they
would across hosts; the recording goes to ``<run folder>/recording.rrd``.
"""

import json
import secrets
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_model.rack import rack_thread
from thmas_hil.apps.bridge import GatewayBridge
from thmas_hil.apps.gateway import Gateway
from thmas_hil.apps.link_recorder import LinkRecorder
from thmas_hil.apps.recorder import open_stream
from thmas_hil.apps.supervisor import ProfilePolicy, Supervisor
from thmas_hil.apps.zenoh_roles import SUPERVISOR_USER, client_spec, gateway_spec
from thmas_hil.config import Config
from thmas_hil.errors import ThmasError
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import State, Status
from thmas_hil.protocol.messages import Event, StepTelemetry
from thmas_hil.simulation.trajectory import Trajectory
from thmas_hil.system import resolve
from thmas_hil.transport.canbus import open_bus
from thmas_hil.transport.loopback import zenoh_endpoint
from thmas_hil.transport.zenoh_session import open_session

GATEWAY = "gw0"
ROLES = ("supervisor", "gateway", "recorder")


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

    def summary(self) -> dict[str, Any]:
        return {
            **self.trajectory.summary(),
            "counters": self.counters,
            "recorded_steps": self.recorded_steps,
            "lost_by_recorder": self.lost_by_recorder,
            "stopped": self.stopped,
            "recording": str(self.recording),
        }


def embedded(cfg: Config, folder: Path) -> Config:
    """``cfg`` with a fresh loopback endpoint and fresh credentials in ``folder`` (0600)."""
    creds = folder / "zenoh-users"
    creds.write_text("".join(f"{u}:{secrets.token_urlsafe(18)}\n" for u in ROLES))
    creds.chmod(0o600)
    zenoh = cfg.zenoh.model_copy(
        update={"gateways": {GATEWAY: zenoh_endpoint()}, "credentials": str(creds)}
    )
    return cfg.model_copy(update={"zenoh": zenoh})


def run_system(
    cfg: Config,
    folder: Path,
    *,
    bus: str,
    steps: int | None = None,
    connect: str | None = None,
    progress: Callable[[StepTelemetry], None] | None = None,
    stop: Callable[[], bool] = lambda: False,
) -> RunResult:
    """Run gateway, modules, supervisor and recorder; returns when the run ended or stopped."""
    folder.mkdir(parents=True, exist_ok=True)
    cfg = embedded(cfg, folder)
    system = resolve(cfg, steps)
    (folder / "config.json").write_text(json.dumps(cfg.model_dump(mode="json"), indent=2))
    recording = folder / "recording.rrd"
    stream = open_stream(
        recording, connect=connect, recording_id=folder.name, n_modules=cfg.system.N
    )
    codec = Codec(cfg.system.N, cfg.can.id_offset)
    with ExitStack() as stack:
        stack.callback(stream.disconnect)
        gw_session = stack.enter_context(open_session(gateway_spec(cfg, GATEWAY)))
        sup_session = stack.enter_context(open_session(client_spec(cfg, SUPERVISOR_USER)))
        rec_session = stack.enter_context(open_session(client_spec(cfg, "recorder")))
        link = LinkRecorder(
            rec_session, cfg.system.name, [GATEWAY], stream, cfg.system.N, cfg.system.Ts
        )
        stack.callback(link.close)
        link.start()
        can_bus = open_bus(bus, filters=codec.ids(State, Status))
        stack.callback(can_bus.shutdown)
        stack.enter_context(rack_thread(cfg, bus))
        gateway = Gateway(system, can_bus)
        bridge = GatewayBridge.from_config(gw_session, cfg, GATEWAY)
        bridge.attach(gateway)
        if progress is not None:
            gateway.hooks.append(progress)
        policy = ProfilePolicy(cfg)
        supervisor = Supervisor(sup_session, cfg, [GATEWAY], policy=policy, report=lambda s: None)
        stack.callback(supervisor.close)
        # before step 0: the recorder listens and every profile command has arrived
        deadline = time.monotonic() + 30
        while not (bridge.subscribed() and bridge.poll() >= len(policy.commands)):
            supervisor.poll()
            if time.monotonic() > deadline:
                raise ThmasError(
                    "the supervisor and recorder did not come up within 30 s on loopback Zenoh"
                )
            time.sleep(0.01)
        try:
            traj = gateway.run(system.steps, stop=stop)
        finally:
            bridge.close()
        final_k = gateway.k
        link.wait_for(lambda: link.last_k.get(GATEWAY, -1) >= final_k, 30)
        supervisor.poll()
    rec = link.recorders[GATEWAY]
    result = RunResult(
        folder=folder,
        recording=recording,
        trajectory=traj,
        events=list(gateway.events),
        counters=gateway.counters.as_dict()
        | {"rejected": gateway.guard.rejected, "telemetry_dropped": bridge.dropped},
        recorded_steps=rec.logged,
        lost_by_recorder=rec.lost,
        stopped=traj.steps < system.steps,
    )
    (folder / "summary.json").write_text(json.dumps(result.summary(), indent=2, default=str))
    (folder / "events.log").write_text("".join(f"{e}\n" for e in result.events))
    return result
