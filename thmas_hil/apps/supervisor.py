"""The supervisor: the higher layer's f(m) (eq. 1) on Zenoh, for one or more gateways.

It watches the gateways' liveliness, telemetry, events and acknowledgements, and sends sigma(m)
and reference commands for a period m ahead of it (the gateway applies each at k = mM).
"""

import itertools
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Protocol

import zenoh

from thmas_hil.algorithm.leader import Decision
from thmas_hil.apps.commands import profile_commands
from thmas_hil.config import Config
from thmas_hil.errors import WireError
from thmas_hil.link.keys import SystemKeys
from thmas_hil.link.messages import Command, Event, StepTelemetry
from thmas_hil.link.presence import Presence
from thmas_hil.link.wire import (
    command_json,
    decode_ack,
    decode_event,
    decode_telemetry,
)
from thmas_hil.system import ResolvedSystem

BLOCK = zenoh.CongestionControl.BLOCK
#: telemetry samples waiting for the supervisor at most: this many periods of them (a
#: lockstep gateway is never more than two periods ahead of a policy that decides every
#: period), and at least RING_MIN
RING_PERIODS = 4
RING_MIN = 1000
#: acks and events waiting for the supervisor at most (then Zenoh holds the sender back)
BACKLOG = 1000
#: acks and events kept per gateway (the last ones)
KEEP = 1000
Report = Callable[[str], None]


class Policy(Protocol):
    """How the supervisor decides."""

    #: it decides period m + 1 from the telemetry of period m (a lockstep gateway waits for
    #: each decision at its boundary: :class:`~thmas_hil.apps.bridge.DecisionPace`)
    every_period: bool

    def pending(self, gateway: str) -> int:
        """How many commands ``gateway`` gets as soon as it is alive (before its first step:
        a gateway in lockstep waits for them, so each applies at its boundary)."""

    def on_gateway(self, sup: "Supervisor", gateway: str) -> None:
        """A gateway came alive."""

    def on_period(self, sup: "Supervisor", gateway: str, rec: StepTelemetry) -> None:
        """Telemetry of a new period m arrived from ``gateway`` (``sup.view[gateway].latest``
        is still the sample before it)."""


class ProfilePolicy:
    """Replay the config's ``supervisor.profile``: every command, each for its period."""

    every_period = False

    def __init__(self, decisions: dict[int, Decision]) -> None:
        self.commands = profile_commands(decisions)

    def pending(self, gateway: str) -> int:
        """How many commands ``gateway`` gets before its first step."""
        return len(self.commands)

    def on_gateway(self, sup: "Supervisor", gateway: str) -> None:
        """A gateway new to this supervisor gets every command. One back after a gap holds
        them already (sent before, queued by period): it gets them again only when its
        telemetry shows a new run (:meth:`on_period`)."""
        if sup.view[gateway].latest is None:
            self._send(sup, gateway, after=-1)

    def on_period(self, sup: "Supervisor", gateway: str, rec: StepTelemetry) -> None:
        before = sup.view[gateway].latest
        if before is not None and rec.m < before.m:  # its periods started again: a new run
            self._send(sup, gateway, after=rec.m)

    def _send(self, sup: "Supervisor", gateway: str, after: int) -> None:
        for m, cmd in sorted(self.commands.items()):
            if m > after:
                sup.send(
                    gateway, Command(sigma=cmd.sigma, x_leader=cmd.x_leader, k_fb=cmd.k_fb, m=m)
                )


class DemandPolicy:
    """Meet a total demand (e.g. the pumps' total flow Q*): x_L = total / N; all followers
    active while the error is above ``band``, ``sigma_min`` once it is within."""

    every_period = True

    def __init__(self, cfg: Config) -> None:
        sc = cfg.supervisor
        self.N = cfg.system.N
        self.band = sc.band if sc.band is not None else 0.01
        self.sigma_min = min(sc.sigma_min, self.N)
        self.demand = sorted((cfg.period_of(e), e.total) for e in sc.demand)  # type: ignore[arg-type]

    def total_at(self, m: int) -> float | None:
        total = None
        for start, value in self.demand:
            if start <= m:
                total = value
        return total

    def pending(self, gateway: str) -> int:
        return 0  # it decides as the telemetry comes

    def on_gateway(self, sup: "Supervisor", gateway: str) -> None:
        return

    def on_period(self, sup: "Supervisor", gateway: str, rec: StepTelemetry) -> None:
        total = self.total_at(rec.m + 1)
        x_leader = total / self.N if total is not None else rec.x_leader
        moving = abs(x_leader - rec.x_leader) > self.band or rec.error > self.band
        sigma = min(self.N, len(rec.alive)) if moving else self.sigma_min
        sup.send(gateway, Command(sigma=sigma, x_leader=x_leader, m=rec.m + 1))


class NlmPolicy:
    """Nearest-level modulation of every arm (:mod:`thmas_hil.algorithm.modulation`): each
    arm's gateway gets the sigma_arm(m) and x_L of its arm, for every period, as soon as it is
    alive (they depend on time alone, so each is there before its boundary: in lockstep every
    arm applies the decision of period m at k = mM)."""

    every_period = False

    def __init__(self, systems: dict[str, ResolvedSystem]) -> None:
        self.arms = {name: ProfilePolicy(s.decisions) for name, s in systems.items()}

    def pending(self, gateway: str) -> int:
        """How many commands ``gateway`` gets before its first step."""
        return self.arms[gateway].pending(gateway)

    def on_gateway(self, sup: "Supervisor", gateway: str) -> None:
        if gateway in self.arms:
            self.arms[gateway].on_gateway(sup, gateway)

    def on_period(self, sup: "Supervisor", gateway: str, rec: StepTelemetry) -> None:
        if gateway in self.arms:
            self.arms[gateway].on_period(sup, gateway, rec)


def policy_for(cfg: Config, systems: dict[str, ResolvedSystem]) -> Policy:
    """The higher layer ``supervisor.policy`` names, for every app that decides (the
    supervisor, ``thmas-hil run``, a gateway), over the gateways' resolved ``systems``
    (:func:`~thmas_hil.system.resolve_arms`: their steps bound the periods a timed policy
    lays out)."""
    if cfg.supervisor.policy == "demand":
        return DemandPolicy(cfg)
    if cfg.supervisor.policy == "nlm":
        return NlmPolicy(systems)
    # (every gateway replays the one profile: the arms' systems keep the config's)
    return ProfilePolicy(next(iter(systems.values())).decisions)


#: lines of one kind :class:`Throttle` says in each of its periods before it counts the rest
BURST = 5


class Throttle:
    """Says lines through ``report``, at most ``burst`` of one kind each ``period`` s; what it
    holds back is said as a count once the period is over (a flood of refusals, bad samples
    or events becomes a line a second, not a line each)."""

    def __init__(self, report: Report, burst: int = BURST, period: float = 1.0) -> None:
        self.report = report
        self.burst = burst
        self.period = period
        #: kind -> [start of its period, lines said in it, lines held back, the last held]
        self._kinds: dict[str, list[Any]] = {}

    def say(self, kind: str, text: str, always: bool = False) -> None:
        now = time.monotonic()
        entry = self._kinds.get(kind)
        if entry is None or now - entry[0] > self.period:
            self._settle(kind)
            if len(self._kinds) >= 1000:  # kinds come from the network: bounded too
                self.flush(force=True)
            entry = self._kinds[kind] = [now, 0, 0, ""]
        if always or entry[1] < self.burst:
            entry[1] += 1
            self.report(text)
        else:
            entry[2] += 1
            entry[3] = text

    def _settle(self, kind: str) -> None:
        entry = self._kinds.pop(kind, None)
        if entry is not None and entry[2]:
            self.report(f"{entry[3]} (and {entry[2] - 1} more like it in {self.period:g} s)"
                        if entry[2] > 1 else entry[3])  # fmt: skip

    def flush(self, force: bool = False) -> None:
        """Say the counts of the periods that are over (all of them with ``force``)."""
        now = time.monotonic()
        for kind in [k for k, e in self._kinds.items() if force or now - e[0] > self.period]:
            self._settle(kind)


@dataclass
class GatewayView(Presence):
    """What the supervisor knows of one gateway: its presence and what it said."""

    latest: StepTelemetry | None = None
    samples: int = 0
    #: acks heard, and how many said "applied" (over the whole run)
    acked: int = 0
    applied: int = 0
    #: the last acks and events (bounded: a supervisor runs for as long as the converter)
    acks: deque[dict[str, object]] = field(default_factory=lambda: deque(maxlen=KEEP))
    events: deque[Event] = field(default_factory=lambda: deque(maxlen=KEEP))


class Supervisor:
    """The higher layer for the gateways of one system."""

    def __init__(
        self,
        session: zenoh.Session,
        cfg: Config,
        gateways: list[str],
        policy: Policy,
        report: Report = print,
    ) -> None:
        self.keys = SystemKeys(cfg.system.name)
        self.policy = policy
        self.report = report
        self.view = {g: GatewayView() for g in gateways}
        self._ids = itertools.count(1)
        fifo = zenoh.handlers.FifoChannel
        # telemetry in a ring (the oldest dropped when the supervisor falls behind: it decides
        # on the latest, and on the first sample of each period it sees): its memory is
        # bounded and small, and a slow supervisor never holds up Zenoh's receive thread
        ring: zenoh.handlers.RingChannel[zenoh.Sample] = zenoh.handlers.RingChannel(
            max(RING_PERIODS * cfg.system.M, RING_MIN)
        )
        self._tel = session.declare_subscriber(self.keys.all_telemetry, ring)
        self._acks = session.declare_subscriber(self.keys.all_acks, fifo(BACKLOG))
        self._events = session.declare_subscriber(self.keys.all_events, fifo(BACKLOG))
        self._alive = session.liveliness().declare_subscriber(
            self.keys.gateways_alive, fifo(1000), history=True
        )
        self._token = session.liveliness().declare_token(self.keys.supervisor_alive)
        self._pubs = {
            g: session.declare_publisher(self.keys.gateway(g).cmd, congestion_control=BLOCK)
            for g in gateways
        }
        #: commands sent, over the run
        self.sent = 0
        #: samples dropped as bad (or that a policy could not take), over the run
        self.bad = 0
        self.throttle = Throttle(report)

    def send(self, gateway: str, cmd: Command) -> Command:
        """Send ``cmd`` (given a fresh id) to ``gateway``."""
        cmd = Command(
            sigma=cmd.sigma,
            x_leader=cmd.x_leader,
            v_c_sum_ref=cmd.v_c_sum_ref,
            k_fb=cmd.k_fb,
            action=cmd.action,
            m=cmd.m,
            id=next(self._ids),
            source="supervisor",
        )
        self._pubs[gateway].put(command_json(cmd))
        self.sent += 1
        return cmd

    def poll(self) -> None:
        """Take in everything that arrived. Whatever arrives is checked as it is decoded; a
        bad sample is counted and dropped (nothing raises out of here), and what is said of
        it is throttled (:class:`Throttle`): a flood costs neither memory nor log."""
        while (s := self._alive.try_recv()) is not None:
            g = SystemKeys.gateway_of(str(s.key_expr))
            if g not in self.view:
                continue
            alive = s.kind == zenoh.SampleKind.PUT
            self.view[g].token(alive, time.monotonic())
            self.report(f"gateway {g} {'alive' if alive else 'gone'}")
            if alive:
                self._guarded(g, "token", partial(self.policy.on_gateway, self, g))
        for sub, kind in ((self._tel, "telemetry"), (self._acks, "ack"), (self._events, "event")):
            while (s := sub.try_recv()) is not None:
                g = SystemKeys.gateway_of(str(s.key_expr))
                if g in self.view:
                    self._guarded(g, kind, partial(self._take, g, kind, s))
        self.throttle.flush()

    def _guarded(self, g: str, kind: str, take: Callable[[], None]) -> None:
        try:
            take()
        except WireError as e:
            self.bad += 1
            self.throttle.say(f"{g} bad {kind}", f"gateway {g}: bad {kind} dropped: {e}")
        except Exception as e:  # a policy failing on odd but valid input: never the loop
            self.bad += 1
            self.throttle.say(
                f"{g} failed {kind}", f"gateway {g}: {kind} not handled: {type(e).__name__}: {e}"
            )

    def _take(self, g: str, kind: str, s: zenoh.Sample) -> None:
        v = self.view[g]
        data = s.payload.to_bytes()
        if kind == "telemetry":
            rec = decode_telemetry(data)
            if v.latest is None or rec.m != v.latest.m:
                self.policy.on_period(self, g, rec)
            v.latest = rec
            v.samples += 1
        elif kind == "ack":
            ack = decode_ack(data)
            v.acks.append(ack)
            v.acked += 1
            applied = ack["status"] == "applied"
            v.applied += applied
            text = f"gateway {g}: command {ack['id']} {ack['status']} at k = {ack['k']}"
            self.throttle.say(
                f"{g} {ack['status']}", f"{text} {ack.get('reason', '')}".rstrip(), always=applied
            )
        else:
            ev = decode_event(data)
            v.events.append(ev)
            v.event(ev.kind)
            self.throttle.say(f"{g} {ev.kind}", f"gateway {g}: {ev}")

    def run(self, until: Callable[[], bool], period: float = 0.002) -> None:
        while not until():
            self.poll()
            time.sleep(period)
        self.poll()
        self.throttle.flush(force=True)

    def start(self, period: float = 0.002) -> Callable[[], None]:
        """Run in a thread of its own (as it would in a process of its own); returns the
        call that stops it (after a last poll)."""
        done = threading.Event()
        thread = threading.Thread(
            target=self.run, args=(done.is_set, period), name="supervisor", daemon=True
        )
        thread.start()

        def stop() -> None:
            done.set()
            thread.join(10)

        return stop

    def close(self) -> None:
        entities: list[Any] = [
            self._token,
            self._alive,
            self._tel,
            self._acks,
            self._events,
            *self._pubs.values(),
        ]
        for entity in entities:
            entity.undeclare()
