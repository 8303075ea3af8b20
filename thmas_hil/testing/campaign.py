"""The fault campaign: scripted runs of the HIL system under faults, bad input and load, each
returning its figures. ``tools/fault_campaign`` runs the full version; ``tests/test_campaign.py``
runs a short one in CI and asserts the figures (no crash, every bad input refused, safe state
within the watchdog time, nothing lost silently).

Everything stays on this machine: python-can virtual buses and Zenoh sessions on 127.0.0.1.
"""

import errno
import os
import random
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import rerun as rr
import zenoh

from thmas_hil.apps.bridge import GatewayBridge
from thmas_hil.apps.clock import Lockstep
from thmas_hil.apps.commands import CommandSource
from thmas_hil.apps.gateway import Gateway
from thmas_hil.assembly import (
    GATEWAY,
    ModuleRack,
    hil_rig,
    loopback_deployment,
)
from thmas_hil.config import BusSpec, Config
from thmas_hil.errors import ZenohError
from thmas_hil.link.keys import GatewayKeys
from thmas_hil.link.messages import Command
from thmas_hil.link.wire import command_json
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import (
    FRAME_TYPES,
    FaultCode,
    NmtState,
    Reference,
    State,
    Sync,
)
from thmas_hil.results.link_recorder import LinkRecorder, RecorderPace
from thmas_hil.results.rerun_recorder import open_stream
from thmas_hil.system import codec_for, resolve
from thmas_hil.transport.canbus import open_bus
from thmas_hil.transport.files import Folder
from thmas_hil.transport.zenoh_roles import (
    RECORDER_USER,
    SUPERVISOR_USER,
    client_spec,
    gateway_spec,
)
from thmas_hil.transport.zenoh_session import Credentials, SessionSpec, open_session

Figures = dict[str, Any]
_runs = iter(range(10**9))


@dataclass
class CampaignRig:
    gateway: Gateway
    rack: ModuleRack
    bus: BusSpec
    codec: Codec


@contextmanager
def emulated_rig(
    cfg: Config,
    steps: int,
    wrap: Callable[[can.BusABC], can.BusABC] | None = None,
    filtered: bool = True,
    source: CommandSource | None = None,
    linked: bool = True,
) -> Iterator[CampaignRig]:
    """Gateway (this thread) and every emulated board (a thread) on a fresh virtual bus;
    ``wrap`` wraps the gateway's bus handle, ``source`` replaces the config's profile;
    unlinked boards keep time as real ones (their watchdog sees a silent gateway)."""
    with hil_rig(
        resolve(cfg, steps),
        BusSpec("virtual", f"campaign-{next(_runs)}"),
        boards="thread",  # the campaign looks into the boards
        wrap=wrap,
        filtered=filtered,
        source=source,
        linked=linked,
    ) as rig:
        assert rig.rack is not None
        yield CampaignRig(rig.gateway, rig.rack, rig.bus, rig.codec)


def rss_mb() -> float:
    """Resident memory of this process (MB), from /proc."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


# -- 1. module drop-out and return ---------------------------------------------------------------
def dropout(cfg: Config, n_drop: int, seed: int, steps: int = 1200) -> Figures:
    """``n_drop`` modules stop sending at random steps and come back later."""
    rng = random.Random(seed)
    ids = rng.sample(range(1, cfg.system.N + 1), n_drop)
    faults: list[dict[str, Any]] = []
    for i in ids:
        start = rng.randrange(100, steps // 3)
        faults.append(
            {
                "module": i,
                "kind": "dropout",
                "from_step": start,
                "to_step": start + rng.randrange(steps // 6, steps // 3),
            }
        )
    cfg = cfg.derive(
        modules={"faults": faults},
        gateway={"step_timeout": 0.5, "lost_after": 3, "rejoin_after": 5},
    )
    with emulated_rig(cfg, steps) as r:
        traj = r.gateway.run(steps)
    ev = list(r.gateway.events)
    detect, rejoin, rest_error = [], [], []
    for f in faults:
        lost = [e.k for e in ev if e.kind == "module_lost" and e.data["module"] == f["module"]]
        back = [e.k for e in ev if e.kind == "module_rejoined" and e.data["module"] == f["module"]]
        detect.append(lost[0] - f["from_step"] if lost else None)
        rejoin.append(back[0] - f["to_step"] if back else None)
        # the modules sending at the step before this one returns: have they reached x_L?
        k = f["to_step"] - 1
        sending = [
            j - 1
            for j in range(1, cfg.system.N + 1)
            if not any(g["module"] == j and g["from_step"] <= k < g["to_step"] for g in faults)
        ]
        rest_error.append(float(np.max(np.abs(traj.x[k, sending] - traj.x_leader[k]))))
    return {
        "modules": ids,
        "detect_steps": detect,
        "rejoin_steps": rejoin,
        "rest_error_at_return": rest_error,
        "final_error": float(traj.consensus_error()[-1]),
        "steps": traj.steps,
    }


# -- 2. random and corrupt frames ------------------------------------------------------------------
class Injector:
    """Sends frames nobody must accept, on its own handle of the bus, while sniffing it (for
    replays and for SYNC steps that would follow on)."""

    KINDS = (
        "unknown_id",
        "wrong_length",
        "other_format",
        "extended",
        "nan",
        "inf",
        "out_of_range",
        "replay",
        "forged_sync",
        "random",
    )

    def __init__(self, cfg: Config, codec: Codec, bus: BusSpec, seed: int) -> None:
        self.rng = random.Random(seed)
        self.codec = codec
        self.n = cfg.system.N
        self.bus = open_bus(bus, fd=True)  # frames of either format
        self.system_ids = set(self.codec.ids(*FRAME_TYPES))
        self.gateway_ids = set(self.codec.gateway_ids())
        self.rack_ids = set(codec.board_ids())
        self.last: dict[int, bytes] = {}
        self.last_k = 0
        self.last_forged = -10
        self.sent: dict[str, int] = dict.fromkeys(self.KINDS, 0)
        self.to_gateway = 0  # frames that pass the gateway's filter
        self.to_rack = 0
        self.forged_syncs = 0

    def sniff(self) -> None:
        while (m := self.bus.recv(0)) is not None:
            self.last[m.arbitration_id] = bytes(m.data)
            if m.arbitration_id == self.codec.frame_id(Sync):
                self.last_k = int.from_bytes(m.data[:2], "little") >> 4

    def frame(self) -> tuple[can.Message, str]:
        rng = self.rng
        kind = rng.choice(self.KINDS)
        state_id = self.codec.frame_id(State, rng.randrange(1, self.n + 1))
        data = bytes(rng.getrandbits(8) for _ in range(8))
        fd = self.codec.is_fd(State)  # the network's format, and the other one
        std = {"is_extended_id": False, "is_fd": fd, "bitrate_switch": fd}
        if kind == "replay" and state_id not in self.last:
            kind = "wrong_length"
        if kind == "unknown_id":
            ident = rng.choice([i for i in range(0x7FF) if i not in self.system_ids])
            return can.Message(arbitration_id=ident, data=data[: rng.randrange(9)], **std), kind
        if kind == "wrong_length":
            return can.Message(arbitration_id=state_id, data=data[: rng.randrange(8)], **std), kind
        if kind == "other_format":
            return can.Message(
                arbitration_id=state_id, data=data, is_extended_id=False, is_fd=not fd
            ), kind
        if kind == "extended":
            ext = can.Message(arbitration_id=state_id, data=data, is_extended_id=True, is_fd=fd)
            return ext, kind
        if kind in ("nan", "inf", "out_of_range"):
            value = {"nan": float("nan"), "inf": float("inf"), "out_of_range": 3.0e7}[kind]
            ident = rng.choice([state_id, self.codec.frame_id(Reference)])
            raw = bytearray(data)
            raw[0:4] = struct.pack("<f", value)
            # sealed with a valid CRC, so the value checks behind it are what catches it
            sealed = self.codec.seal(ident, bytes(raw))
            return can.Message(arbitration_id=ident, data=sealed, **std), kind
        if kind == "random":  # random bytes on a frame ID of the system: the CRC catches it
            return can.Message(arbitration_id=state_id, data=data, **std), kind
        if kind == "replay":
            return can.Message(arbitration_id=state_id, data=self.last[state_id], **std), kind
        # a SYNC whose step does not follow on from the real one, nor from the last forged one
        while True:
            k = rng.randrange(4096)
            if (k - self.last_k) % 4096 > 16 and k != (self.last_forged + 1) % 4096:
                break
        self.last_forged = k
        mask = rng.getrandbits(self.n)
        return self.codec.encode(Sync(0, k, mask)), kind

    def send(self, count: int) -> None:
        for _ in range(count):
            msg, kind = self.frame()
            self.bus.send(msg)
            self.sent[kind] += 1
            if not msg.is_extended_id:
                self.to_gateway += msg.arbitration_id in self.gateway_ids
                self.to_rack += msg.arbitration_id in self.rack_ids
            self.forged_syncs += kind == "forged_sync"


def frame_flood(cfg: Config, n_frames: int, seed: int, steps: int = 600) -> Figures:
    """``n_frames`` random and corrupt frames injected during a run, compared with a clean run
    of the same config: who dropped what, and whether the trajectory changed."""
    cfg = cfg.derive(gateway={"step_timeout": 5.0})
    with emulated_rig(cfg, steps) as r:
        clean = r.gateway.run(steps)
    with emulated_rig(cfg, steps) as r:
        inj = Injector(cfg, r.codec, r.bus, seed)
        done = threading.Event()
        per_step = max(1, n_frames // steps)

        def inject() -> None:
            while inj.last_k < 2 and not done.is_set():  # the boards are counting steps
                inj.sniff()
                time.sleep(0.0005)
            while sum(inj.sent.values()) < n_frames and not done.is_set():
                inj.sniff()
                inj.send(min(per_step, n_frames - sum(inj.sent.values())))
                time.sleep(0.0002)

        thread = threading.Thread(target=inject, daemon=True)
        t0 = time.perf_counter()
        thread.start()
        faulty = r.gateway.run(10**9, stop=lambda: not thread.is_alive() and r.gateway.k >= steps)
        elapsed = time.perf_counter() - t0
        done.set()
        thread.join(30)
        inj.bus.shutdown()
        boards = r.rack.boards
        sync_rejected = {b.counters.sync_rejected for b in boards}
        # what each board's own checks dropped of what reached it (they all heard the same)
        dropped = max(sum(b.counters.rejected.values()) + b.counters.sync_rejected for b in boards)
        figures = {
            "injected": sum(inj.sent.values()),
            "by_kind": dict(inj.sent),
            "kept_away_by_filters": sum(inj.sent.values()) - max(inj.to_gateway, inj.to_rack),
            "reached_gateway": inj.to_gateway,
            # (a frame on the gateway's own IDs is foreign to it: counted apart)
            "gateway_rejected": r.gateway.guard.rejected + r.gateway.counters.foreign_frames,
            "gateway_foreign": r.gateway.counters.foreign_frames,
            "gateway_reasons": {k.value: v for k, v in r.gateway.guard.counts.items()},
            "reached_boards": inj.to_rack,
            "boards_rejected": dropped + r.rack.superseded,
            "forged_syncs": inj.forged_syncs,
            "each_board_dropped_syncs": sorted(sync_rejected),
            "steps": faulty.steps,
            "seconds": elapsed,
        }
    n = min(clean.steps, steps)
    figures["trajectory_unchanged"] = bool(
        np.array_equal(clean.x[: n + 1].astype(np.float32), faulty.x[: n + 1].astype(np.float32))
    )
    return figures


def forged_states(cfg: Config, count: int, seed: int, steps: int = 600) -> Figures:
    """The account of harm: an attacker on the bus who knows the step (it counts up) sends a
    well-formed STATE of module 2 for it, with the next alive counter and x + 5, as the SYNC
    goes out (:class:`ForgingBus`). CAN has no sender authentication: whichever of the forged
    and the real frame comes first is taken, the other is dropped as a repeated alive counter;
    here the forged one is always first (on the bus before the SYNC that makes the board
    answer). This measures what that does."""
    cfg = cfg.derive(gateway={"step_timeout": 5.0})
    with emulated_rig(cfg, steps) as r:
        clean = r.gateway.run(steps)
    forger: list[ForgingBus] = []

    def wrap(bus: can.BusABC) -> can.BusABC:
        forger.append(ForgingBus(bus, codec_for(cfg), random.Random(seed), count))
        return forger[0]

    with emulated_rig(cfg, steps, wrap=wrap) as r:
        (attacker,) = forger
        attacker.tap = open_bus(r.bus)
        try:
            faulty = r.gateway.run(steps)
        finally:
            attacker.tap.shutdown()
        reasons = {k.value: v for k, v in r.gateway.guard.counts.items()}
    n = min(clean.steps, faulty.steps)
    diff = np.abs(clean.x[: n + 1] - faulty.x[: n + 1])
    return {
        "forged": attacker.forged,
        "gateway_dropped": reasons,
        "max_state_deviation": float(np.nanmax(diff)),
        "steps_with_a_difference": int(np.sum(np.nanmax(diff, axis=1) > 1e-6)),
        "final_error": float(faulty.consensus_error()[-1]),
    }


class ForgingBus(can.BusABC):
    """The gateway's bus handle beside the attacker of :func:`forged_states`: after step 100,
    at one SYNC in five (``count`` at most), module 2's last STATE heard with that step, the
    next alive counter and x + 5 is sent from ``tap`` (another node on the bus) just before
    the SYNC itself."""

    def __init__(self, inner: can.BusABC, codec: Codec, rng: random.Random, count: int) -> None:
        self.inner, self.codec, self.rng, self.count = inner, codec, rng, count
        self.tap: can.BusABC | None = None
        self.last: State | None = None
        self.forged = 0
        self._sync, self._state = codec.frame_id(Sync), codec.frame_id(State, 2)
        super().__init__(channel=inner.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == self._sync and self.forged < self.count:
            sync, last = self.codec.decode(msg), self.last
            if (
                self.tap is not None and last is not None and isinstance(sync, Sync)
                and sync.k > 100 and self.rng.random() < 0.2
            ):  # fmt: skip
                alive = (last.alive + 1) % 16
                forged = State(2, last.x + 5.0, sync.k, last.n_applied, True, False, False, alive)
                self.tap.send(self.codec.encode(forged))
                self.forged += 1
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self.inner.recv(timeout)
        if msg is not None and msg.arbitration_id == self._state:
            frame = self.codec.decode(msg)
            if isinstance(frame, State):
                self.last = frame
        return msg, False

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


# -- 3. bus errors ---------------------------------------------------------------------------------
class FlakyBus(can.BusABC):
    """A bus handle whose sends fail as the kernel's do when the transmit queue is full
    (ENOBUFS) or the controller is bus-off, at the calls ``fail`` picks."""

    def __init__(self, inner: can.BusABC, fail: Callable[[int], bool]) -> None:
        self.inner = inner
        self.fail = fail
        self.calls = 0
        super().__init__(channel=inner.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.calls += 1
        if self.fail(self.calls):
            raise can.CanOperationError("No buffer space available", error_code=errno.ENOBUFS)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


def bus_errors(cfg: Config, seed: int, steps: int = 800) -> Figures:
    """ENOBUFS now and then, a bus-off burst (every send fails for a while) and error frames
    on the bus: the loop goes on, everything is counted."""
    rng = random.Random(seed)
    burst = rng.randrange(200, 400)
    cfg = cfg.derive(gateway={"step_timeout": 0.3, "send_attempts": 4})

    def fail(n: int) -> bool:
        return n % 37 == 0 or burst <= n < burst + 30

    with emulated_rig(cfg, steps, wrap=lambda b: FlakyBus(b, fail), filtered=False) as r:
        tap = open_bus(r.bus)
        errors = 0

        def hook(t: Any) -> None:
            nonlocal errors
            if t.k % 50 == 25:
                tap.send(
                    can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8))
                )  # CAN_ERR_BUSOFF in the id
                errors += 1

        r.gateway.hooks.append(hook)
        traj = r.gateway.run(steps)
        tap.shutdown()
        c = r.gateway.counters
    return {
        "steps": traj.steps,
        "send_retries": c.tx_retries,
        "sends_given_up": c.tx_failed,
        "error_frames_sent": errors,
        "error_frames_counted": c.error_frames,
        "bus_error_events": sum(1 for e in r.gateway.events if e.kind == "bus_error"),
        "final_error": float(traj.consensus_error()[-1]),
    }


# -- 4. bad supervisor commands, 5. unauthenticated peers (over Zenoh) ----------------------------
def _bad_commands(rng: random.Random, n_modules: int) -> list[bytes]:
    bad: list[bytes] = [
        b"\xff\xfe\x00",
        b"",
        b"[]",
        b'{"schema": 2, "id": 1, "sigma": 1}',
        b'{"schema": 1, "sigma": 1}',
        b'{"schema": 1, "id": 1, "x_L": NaN}',
        b'{"schema": 1, "id": 1, "x_L": Infinity}',
        b'{"schema": 1, "id": 1, "x_L": 1e300}',
        b'{"schema": 1, "id": 1, "k_fb": 0.5}',
        b'{"schema": 1, "id": 1, "k_fb": -1}',
        b'{"schema": 1, "id": 1, "sigma": 0}',
        b'{"schema": 1, "id": 1, "sigma": 999}',
        b'{"schema": 1, "id": 1, "sigma": "2"}',
        b'{"schema": 1, "id": 1, "action": "fire"}',
        b'{"schema": 1, "id": 1, "v_C_sum_ref": 400}',
        b'{"schema": 1, "id": 1, "bogus": 1}',
    ]
    bad += [bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 40))) for _ in range(20)]
    bad.append(f'{{"schema": 1, "id": 1, "sigma": {n_modules + 1}}}'.encode())
    return bad


def bad_commands(cfg: Config, folder: Path, flood: int, seed: int, steps: int = 800) -> Figures:
    """A flood of malformed, out-of-range and unsafe commands from the supervisor's own
    account, plus a few valid ones: every bad one refused with an event, none applied, the
    valid ones applied at their boundary, and the loop's pace measured against a quiet run."""
    rng = random.Random(seed)
    cfg = loopback_deployment(cfg, Folder.create(folder, force=True)).derive(
        gateway={"step_timeout": 5.0}
    )
    payloads = _bad_commands(rng, cfg.system.N)
    good = [
        Command(sigma=2, x_leader=11.0, m=3, id=100_001),
        Command(sigma=3, x_leader=12.0, m=6, id=100_002),
    ]
    quiet = _command_run(cfg, steps, good, [], 0)
    loud = _command_run(cfg, steps, good, payloads, flood)
    events = loud["events"]
    good_ids = {c.id for c in good}
    refused = [e for e in events if e.kind == "command_refused"]
    applied = [e for e in events if e.kind == "command_applied"]
    return {
        "bad_sent": loud["sent"],
        # refused unread as they arrived (malformed), or at their boundary
        "bad_refused": loud["malformed"]
        + sum(1 for e in refused if e.data.get("id") not in good_ids),
        "refusals_counted": loud["refused"],
        "valid_applied_at": sorted(
            int(e.data["k"]) for e in applied if e.data.get("id") in good_ids
        ),
        "bad_applied": sum(1 for e in applied if e.data.get("id") not in good_ids),
        "sigma_at": {k: int(loud["traj"].sigma[k]) for k in (299, 300, 600)},
        "same_as_quiet_run": bool(
            np.array_equal(
                loud["traj"].x[: steps + 1], quiet["traj"].x[: steps + 1], equal_nan=True
            )
        ),
        "steps_per_s_quiet": quiet["pace"],
        "steps_per_s_flooded": loud["pace"],
    }


class _Flood:
    """Sends ``count`` payloads in turn (a short pause every 100), then notes the step the
    gateway had reached once they are on their way."""

    def __init__(self, pub: Any, payloads: list[bytes], count: int, gateway: Gateway) -> None:
        self.pub, self.payloads, self.count, self.gateway = pub, payloads, count, gateway
        self.sent = 0
        self.finished_at: int | None = None

    def run(self) -> None:
        while self.sent < self.count:
            self.pub.put(self.payloads[self.sent % len(self.payloads)])
            self.sent += 1
            if self.sent % 100 == 0:
                time.sleep(0.001)
        time.sleep(0.05)  # in flight on loopback
        self.finished_at = self.gateway.k


def _command_run(
    cfg: Config, steps: int, good: list[Command], payloads: list[bytes], flood: int
) -> dict[str, Any]:
    with ExitStack() as stack, emulated_rig(cfg, 10 * steps) as r:
        gw = stack.enter_context(open_session(gateway_spec(cfg, GATEWAY)))
        sup = stack.enter_context(open_session(client_spec(cfg, SUPERVISOR_USER)))
        bridge = GatewayBridge.from_config(gw, cfg, GATEWAY)
        stack.callback(bridge.close)
        bridge.attach(r.gateway)
        refusals: list[Any] = []
        applied: list[Any] = []  # from the hook: the gateway's own event list is bounded

        def keep(e: Any) -> None:
            if e.kind == "command_refused":
                refusals.append(e)
            elif e.kind == "command_applied":
                applied.append(e)

        r.gateway.event_hooks.append(keep)
        pub = sup.declare_publisher(
            GatewayKeys(cfg.system.name, GATEWAY).cmd, congestion_control=GatewayBridge.BLOCK
        )
        time.sleep(0.3)
        for cmd in good:
            pub.put(command_json(cmd))
        deadline = time.monotonic() + 10
        while bridge.poll() < len(good) and time.monotonic() < deadline:
            time.sleep(0.01)
        flooder = _Flood(pub, payloads, flood, r.gateway)

        def done() -> bool:
            # past `steps`, two boundaries after the last bad command went out, and every bad
            # command answered (refused on receipt, or at its boundary)
            return (
                r.gateway.k >= steps
                and flooder.finished_at is not None
                and r.gateway.k >= flooder.finished_at + 2 * r.gateway.M
                and bridge.refusals.malformed + len(refusals) >= flooder.sent
            )

        thread = threading.Thread(target=flooder.run, daemon=True)
        thread.start()
        t0 = time.perf_counter()
        traj = r.gateway.run(10 * steps, stop=done)
        pace = traj.steps / (time.perf_counter() - t0)
        thread.join(60)
        return {
            "traj": traj,
            "pace": pace,
            "sent": flooder.sent,
            "refused": len(refusals) + bridge.refusals.malformed,
            "malformed": bridge.refusals.malformed,
            "events": refusals + applied,
        }


def unauthenticated(cfg: Config, folder: Path) -> Figures:
    """Peers without valid credentials try to connect and command; none gets through."""
    cfg = loopback_deployment(cfg, Folder.create(folder, force=True))
    outcome = {}
    with open_session(gateway_spec(cfg, GATEWAY)) as gw:
        sub = gw.declare_subscriber(
            GatewayKeys(cfg.system.name, GATEWAY).cmd, zenoh.handlers.FifoChannel(1000)
        )
        for who, creds in (
            ("no credentials", None),
            ("wrong password", Credentials(SUPERVISOR_USER, "guess")),
        ):
            try:
                with open_session(
                    SessionSpec(
                        listen=(), connect=tuple(cfg.zenoh.gateways.values()), credentials=creds
                    )
                ) as s:
                    time.sleep(0.5)
                    s.put(GatewayKeys(cfg.system.name, GATEWAY).cmd, b'{"schema":1,"id":9}')
                    time.sleep(0.3)
                    linked = bool(list(s.info.peers_zid()))
                outcome[who] = "linked to the gateway" if linked else "refused by the gateway"
            except ZenohError:
                outcome[who] = "could not open a session"
        received = 0
        while sub.try_recv() is not None:
            received += 1
        sub.undeclare()  # type: ignore[no-untyped-call]
    return {"attempts": outcome, "commands_received": received}


# -- 6. gateway killed -----------------------------------------------------------------------------
def gateway_killed(cfg: Config, watchdog: float, steps: int = 200) -> Figures:
    """The gateway stops dead mid-run (no safe-state command, as after SIGKILL): every module
    must reach safe state within its watchdog time (+ one timer tick)."""
    cfg = cfg.derive(modules={"watchdog": watchdog}, gateway={"step_timeout": 5.0})
    # the boards' own watchdog is under test: they keep time as real boards do
    with emulated_rig(cfg, steps, linked=False) as r:
        r.gateway.start()
        boards = r.rack.boards
        for _ in range(steps):
            r.gateway.step()
        # real time, no evidence: a gateway that a busy host starved longer than the watchdog
        # tripped some boards meanwhile; the kill is made once the gateway has them back
        for _ in range(10 * steps):
            if all(b.nmt == NmtState.OPERATIONAL for b in boards):
                break
            r.gateway.step()
        before = [b.counters.watchdog_trips for b in boards]
        killed = time.monotonic()
        safe_at: dict[int, float] = {}
        while len(safe_at) < len(boards) and time.monotonic() - killed < watchdog * 5 + 1:
            for b in boards:
                if b.nmt == NmtState.SAFE and b.module not in safe_at:
                    safe_at[b.module] = time.monotonic() - killed
            time.sleep(0.001)
        r.gateway.running = False
    worst = max(safe_at.values()) if len(safe_at) == len(boards) else float("inf")
    return {
        "watchdog": watchdog,
        "modules_safe": len(safe_at),
        "modules": len(boards),
        "worst_time_to_safe": worst,
        # the watchdog put them there (not anything else), once each
        "by_watchdog": all(
            b.fault == FaultCode.SYNC_WATCHDOG and b.counters.watchdog_trips == n + 1
            for b, n in zip(boards, before, strict=True)
        ),
        "tripped_before_the_kill": sum(before),
    }


class _Relink:
    """The recorder's session and :class:`LinkRecorder`, closed and opened again; each new one
    goes on counting in the recorders of the first."""

    def __init__(self, cfg: Config, stream: rr.RecordingStream) -> None:
        self.cfg, self.stream = cfg, stream
        self._links: list[tuple[Any, LinkRecorder]] = []

    @property
    def current(self) -> LinkRecorder:
        return self._links[-1][1]

    def open(self) -> None:
        cfg = self.cfg
        ctx = open_session(client_spec(cfg, RECORDER_USER))
        session = ctx.__enter__()
        first = self._links[0][1].recorders if self._links else None
        link = LinkRecorder(
            session, cfg.system.name, [GATEWAY], self.stream, cfg.system.N, cfg.system.Ts,
            recorders=first,
        )  # fmt: skip
        link.start()
        self._links.append((ctx, link))

    def close(self) -> None:
        ctx, link = self._links[-1]
        link.close()
        ctx.__exit__(None, None, None)


# -- 7. recorder / Zenoh link stopped and restarted -----------------------------------------------
def recorder_restart(cfg: Config, folder: Path, steps: int = 1500) -> Figures:
    """The recorder's Zenoh session goes away at a third of the run and comes back at two
    thirds: the gateway goes on; the gap is counted and logged in the recording. (Here the
    recorder's session is closed and opened from the loop's own hook, which holds the loop
    while Zenoh does it, up to a second: the boards' watchdog is set above that, as it would
    not matter for a recorder in a process of its own.)"""
    own = Folder.create(folder, force=True)
    cfg = loopback_deployment(cfg, own).derive(
        gateway={"step_timeout": 5.0}, modules={"watchdog": 5.0}
    )
    path = folder / "restart.rrd"
    stream = open_stream(path, n_modules=cfg.system.N)
    with ExitStack() as stack, emulated_rig(cfg, steps) as r:
        gw = stack.enter_context(open_session(gateway_spec(cfg, GATEWAY)))
        bridge = GatewayBridge.from_config(gw, cfg, GATEWAY)
        stack.callback(bridge.close)
        bridge.attach(r.gateway)
        links = _Relink(cfg, stream)
        links.open()
        while not bridge.subscribed():
            time.sleep(0.01)
        phase = {"down": False, "up": False}

        def hook(t: Any) -> None:
            if t.k == steps // 3 and not phase["down"]:
                phase["down"] = True
                links.close()
            if t.k == 2 * steps // 3 and not phase["up"]:
                phase["up"] = True
                links.open()  # it subscribes while the loop goes on (never blocked by it)

        r.gateway.hooks.append(hook)
        traj = r.gateway.run(steps)
        final = r.gateway.k
        links.current.wait_for(lambda: links.current.last_k.get(GATEWAY, -1) >= final, 10)
        links.close()
        rec = links.current.recorders[GATEWAY]
    stream.disconnect()
    return {
        "steps": traj.steps,
        "recorded": rec.logged,
        "lost_counted": rec.lost,
        "accounted": rec.logged + rec.lost == traj.steps + 1,
        "lost_event_in_recording": any("telemetry_lost" in t for t in recording_texts(path)),
        "gateway_late_steps": r.gateway.counters.late_steps,
        "recording": str(path),
    }


def recording_texts(path: Path) -> list[str]:
    """Every text log line of a recording."""
    out: list[str] = []
    chunks = rr.chunk.RrdReader(str(path)).stream().filter(content="/**", is_static=False)
    for chunk in chunks.to_chunks():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.endswith(":text"):
                out += [str(v) for v in batch.column(name).to_pylist()]
    return out


# -- 8. load -------------------------------------------------------------------------------------
def load(cfg: Config, folder: Path, seconds: float) -> Figures:
    """The loop as fast as it goes for ``seconds`` with telemetry and recording on, paced by
    its recorder as ``thmas-hil run`` is (lockstep): memory, missed steps, drops."""
    own = Folder.create(folder, force=True)
    cfg = loopback_deployment(cfg, own).derive(
        gateway={"step_timeout": 5.0, "keep_trajectory": False}
    )
    steps = 10**9
    stream = open_stream(folder / "load.rrd", n_modules=cfg.system.N)
    samples: list[tuple[float, float]] = []
    with ExitStack() as stack, emulated_rig(cfg, 10**6) as r:
        gw = stack.enter_context(open_session(gateway_spec(cfg, GATEWAY)))
        rec_s = stack.enter_context(open_session(client_spec(cfg, RECORDER_USER)))
        bridge = GatewayBridge.from_config(gw, cfg, GATEWAY)
        stack.callback(bridge.close)
        bridge.attach(r.gateway)
        link = LinkRecorder(rec_s, cfg.system.name, [GATEWAY], stream, cfg.system.N, cfg.system.Ts)
        link.start()
        if isinstance(r.gateway.clock, Lockstep):  # as in run: the recorder keeps up, no backlog
            r.gateway.clock.paced_by.append(RecorderPace(link, GATEWAY))
        while not bridge.subscribed():
            time.sleep(0.01)
        t0 = time.monotonic()

        def hook(t: Any) -> None:
            if t.k % 500 == 0:
                samples.append((time.monotonic() - t0, rss_mb()))

        r.gateway.hooks.append(hook)
        r.gateway.run(steps, stop=lambda: time.monotonic() - t0 > seconds)
        elapsed = time.monotonic() - t0
        bridge.close()
        final = r.gateway.k
        link.wait_for(lambda: link.last_k.get(GATEWAY, -1) >= final, 30)
        link.close()
        c = r.gateway.counters
    stream.disconnect()
    warm = [m for t, m in samples if t > min(10.0, seconds / 3)]
    growth = (warm[-1] - warm[0]) if len(warm) >= 2 else 0.0
    rec = link.recorders[GATEWAY]
    return {
        "seconds": elapsed,
        "steps": final,
        "steps_per_s": final / elapsed,
        "rss_start_mb": samples[0][1] if samples else None,
        "rss_end_mb": samples[-1][1] if samples else None,
        "rss_growth_after_warmup_mb": growth,
        "late_steps": c.late_steps,
        "telemetry_dropped": bridge.dropped,
        "recorder_lost": rec.lost,
        "recorded": rec.logged,
        "pid": os.getpid(),
    }
