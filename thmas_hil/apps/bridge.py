"""The gateway's side of Zenoh: telemetry and events out, supervisor commands in.

It plugs into the gateway's telemetry and event hooks and is its command source. Telemetry
goes through a bounded queue to a publishing thread. In real time it never blocks the control
loop: what does not fit is counted (``telemetry_dropped``, in the telemetry itself) and
reported. In lockstep (``lossless``) nothing forces the loop on, so nothing is dropped: the
loop waits while the queue is full and Zenoh blocks rather than drop. Events, acks and
commands use ``CongestionControl.BLOCK``: they must arrive.
"""

import json
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from thmas_hil.apps.clock import Lockstep
from thmas_hil.apps.commands import MAX_PENDING
from thmas_hil.apps.gateway import Gateway
from thmas_hil.config import Config
from thmas_hil.errors import HaltError, StoppedError, WireError
from thmas_hil.link.keys import GatewayKeys, SystemKeys
from thmas_hil.link.messages import Command, Event, Level, StepTelemetry
from thmas_hil.link.wire import (
    MAX_COMMAND_BYTES,
    ack_json,
    command_id,
    decode_command,
    encode_telemetry,
    event_json,
    telemetry_json,
)
from thmas_hil.transport.zenoh_session import matched

BLOCK = zenoh.CongestionControl.BLOCK


class Refusals:
    """Malformed commands refused on Zenoh's receive thread (each answered there when its id
    can be read), said on the loop's thread as one event per period M (the first at once)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.malformed = 0
        #: of them, those of which no id could be read (no ack)
        self.unanswered = 0
        self._first: str | None = None
        self._reported = (0, 0)

    def refused(self, e: WireError, answered: bool) -> None:
        with self._lock:
            self.malformed += 1
            self.unanswered += not answered
            if self._first is None:
                self._first = str(e)

    def report(self, gw: Gateway, k: int) -> None:
        """The refusals since the last report, as an event of ``gw``'s, when one is due."""
        if self.malformed == self._reported[0] or (self._reported[0] and k % gw.M):
            return
        with self._lock:
            total, silent, first = self.malformed, self.unanswered, self._first
            self._first = None
        new, new_silent = total - self._reported[0], silent - self._reported[1]
        self._reported = (total, silent)
        gw.emit(
            Level.WARNING,
            "commands_refused",
            f"{new} malformed command(s) refused since the last report ({new - new_silent} "
            f"answered with an ack, {new_silent} without a readable id, unanswered); "
            f"{total} in all; the first: {first}",
            count=new,
            unanswered=new_silent,
        )


class GatewayBridge:
    """Publishes a gateway's telemetry and events; takes its supervisor's commands."""

    BLOCK = BLOCK

    def __init__(
        self,
        session: zenoh.Session,
        keys: GatewayKeys,
        *,
        telemetry_every: int = 1,
        json_every: int = 50,
        queue: int = 10000,
        lossless: bool = False,
    ) -> None:
        self.keys = keys
        self.lossless = lossless
        self.every = telemetry_every
        self.json_every = json_every
        self.limit = queue
        self.gateway: Gateway | None = None
        self.dropped = 0
        self.published = 0
        #: malformed commands refused (on Zenoh's receive thread), reported per period
        self.refusals = Refusals()
        #: samples on keys other than exactly this gateway's command key, dropped
        self.foreign = 0
        self._tel = session.declare_publisher(
            keys.telemetry,
            congestion_control=BLOCK if lossless else zenoh.CongestionControl.DROP,
        )
        self._json = session.declare_publisher(keys.telemetry_json)
        self._events = session.declare_publisher(keys.events, congestion_control=BLOCK)
        self._acks = session.declare_publisher(keys.ack, congestion_control=BLOCK)
        self._inbox: list[Command] = []
        #: the latest period a valid command was received for (-1: none yet)
        self.decided = -1
        self._inbox_lock = threading.Lock()
        self._cmds = session.declare_subscriber(keys.cmd, self._on_command)
        self._query = session.declare_queryable(keys.status, self._on_query)
        self._token = session.liveliness().declare_token(keys.alive)
        #: when the supervisor's token went (monotonic s); None: it is there, or never was
        self._supervisor_gone: float | None = None
        #: whether the supervisor's token ever reached this session
        self.supervised = False
        self._supervisor = session.liveliness().declare_subscriber(
            SystemKeys(keys.system).supervisor_alive, self._on_supervisor, history=True
        )
        #: recorders whose token reached this session (declared after their subscriptions)
        self._recorders = 0
        self._recorder = session.liveliness().declare_subscriber(
            SystemKeys(keys.system).recorder_alive, self._on_recorder, history=True
        )
        self._queue: deque[tuple[str, Any]] = deque()
        self._queued_telemetry = 0
        self._wake = threading.Condition()
        self._closing = False
        self._gone = False
        self._thread = threading.Thread(target=self._publish, name="zenoh-bridge", daemon=True)
        self._thread.start()

    def attach(self, gateway: Gateway, every_period: bool = False) -> None:
        """Become ``gateway``'s command source and listen to its telemetry and events; with
        ``every_period`` (the supervisor's policy decides each period from the last one's
        telemetry) a lockstep gateway waits for each decision at its boundary
        (:class:`DecisionPace`)."""
        self.gateway = gateway
        gateway.source = self
        gateway.hooks.append(self.on_telemetry)
        gateway.event_hooks.append(self.on_event)
        if every_period and isinstance(gateway.clock, Lockstep):
            gateway.clock.paced_by.append(DecisionPace(self, gateway.M))

    # -- in: commands ----------------------------------------------------------------------
    def _on_command(self, sample: zenoh.Sample) -> None:
        """Zenoh's receive thread: every command is decoded as it arrives. A valid one waits
        for the gateway (at most MAX_PENDING); any other is refused and answered (an ack,
        when its id can be read) right here, so a flood is paced by the answers (BLOCK) and
        never piles up in memory; the refusals are summarised in one event per period M.
        Nothing is published once the bridge closes."""
        if self._closing:
            return
        if str(sample.key_expr) != self.keys.cmd:
            # defence in depth: a put on an overlapping or wildcard key (``**``) that the
            # access control let through is no command for this gateway
            self.foreign += 1
            return
        try:
            payload = sample.payload
            if len(payload) > MAX_COMMAND_BYTES:  # refused with at most its prefix read
                head = payload.to_bytes()[:MAX_COMMAND_BYTES]
                raise WireError(
                    f"command of {len(payload)} bytes is longer than {MAX_COMMAND_BYTES}",
                    command_id(head),
                )
            cmd = decode_command(payload.to_bytes(), source="zenoh")
            with self._inbox_lock:
                if len(self._inbox) >= MAX_PENDING:
                    raise WireError(
                        f"command {cmd.id}: {MAX_PENDING} commands already wait for the "
                        "next boundary",
                        cmd.id,
                    )
                self._inbox.append(cmd)
                if cmd.m is not None:
                    self.decided = max(self.decided, cmd.m)
        except WireError as e:
            k = self.gateway.k if self.gateway is not None else 0
            answered = e.command_id is not None
            if answered:
                assert e.command_id is not None
                self._put(self._acks, ack_json(e.command_id, False, k, f"malformed: {e}"))
            self.refusals.refused(e, answered)

    def _put(self, publisher: zenoh.Publisher, payload: bytes) -> None:
        """Publish unless the publishers are gone (closed under a late command's answer)."""
        if self._gone:
            return
        try:
            publisher.put(payload)
        except zenoh.ZError:
            if not self._gone:
                raise

    def poll(self) -> int:
        """How many valid commands wait for the gateway's next boundary."""
        with self._inbox_lock:
            return len(self._inbox)

    def take(self, m: int) -> list[Command]:
        """The commands that arrived since the last boundary (the gateway checks them)."""
        with self._inbox_lock:
            out, self._inbox = self._inbox, []
        return out

    def _on_supervisor(self, sample: zenoh.Sample) -> None:
        """Zenoh's receive thread: the supervisor's token declared, or gone (undeclared, or
        its link lost)."""
        if sample.kind == zenoh.SampleKind.PUT:
            self._supervisor_gone = None
            self.supervised = True  # (it declares the token after its subscriptions)
        elif self._supervisor_gone is None:
            self._supervisor_gone = time.monotonic()

    def _on_recorder(self, sample: zenoh.Sample) -> None:
        self._recorders += 1 if sample.kind == zenoh.SampleKind.PUT else -1

    def silent_for(self) -> float | None:
        """How long (s) the supervisor has been gone; ``None`` while it is there or before it
        ever was (the gateway asks before every step: an attribute read, nothing more)."""
        since = self._supervisor_gone
        return None if since is None else time.monotonic() - since

    def subscribed(self) -> bool:
        """Whether a recorder receives this gateway's telemetry: its token reached this
        session (a recorder declares it after its subscriptions, so they are known here too)
        and the telemetry publisher matches a subscriber. (Matching alone is not enough: the
        supervisor subscribes to telemetry as well, and may be connected first.)"""
        return self._recorders > 0 and matched(self._tel)

    # -- out: telemetry and events -------------------------------------------------------------
    def on_telemetry(self, rec: StepTelemetry) -> None:
        if self.gateway is not None:
            self.refusals.report(self.gateway, rec.k)
        if rec.k % self.every:
            return
        with self._wake:
            while self.lossless and self._queued_telemetry >= self.limit and not self._closing:
                self._wake.wait(0.05)  # lockstep: the loop waits for the link (bounded)
            if self._queued_telemetry >= self.limit:
                self.dropped += 1
                if self.dropped == 1 or self.dropped % 1000 == 0:
                    self._queue.append(
                        (
                            "e",
                            Event(
                                rec.k,
                                Level.WARNING,
                                "telemetry_dropped",
                                f"{self.dropped} telemetry samples dropped: "
                                "the Zenoh link is slower than the loop",
                            ),
                        )
                    )
            else:
                self._queue.append(("t", rec))
                self._queued_telemetry += 1
            self._wake.notify()

    def on_event(self, ev: Event) -> None:
        with self._wake:
            self._queue.append(("e", ev))
            self._wake.notify()

    def _publish(self) -> None:
        while True:
            with self._wake:
                while not self._queue and not self._closing:
                    self._wake.wait()
                if not self._queue:
                    return
                kind, item = self._queue.popleft()
                self._queued_telemetry -= kind == "t"
                self._wake.notify_all()
            if kind == "t":
                extra = {"telemetry_dropped": self.dropped}
                self._tel.put(encode_telemetry(item, extra))
                if self.published % self.json_every == 0:
                    self._json.put(telemetry_json(item, extra))
                self.published += 1
            else:
                self._events.put(event_json(item, self.keys.gateway))
                cid = item.data.get("id")
                if item.kind in ("command_applied", "command_refused") and cid is not None:
                    self._put(
                        self._acks,
                        ack_json(
                            cid,
                            item.kind == "command_applied",
                            int(item.data.get("k", item.k)),
                            item.text,
                        ),
                    )

    @classmethod
    def from_config(
        cls, session: zenoh.Session, cfg: Config, name: str, lossless: bool = False
    ) -> "GatewayBridge":
        """The bridge of gateway ``name`` with the config's ``zenoh.*`` settings."""
        z = cfg.zenoh
        return cls(
            session,
            GatewayKeys(cfg.system.name, name),
            telemetry_every=z.telemetry_every,
            json_every=z.json_every,
            queue=z.queue,
            lossless=lossless,
        )

    def status(self) -> dict[str, Any]:
        """What the status queryable answers: the attached gateway's step, live modules,
        counters and resolved config."""
        gw = self.gateway
        if gw is None:
            return {"gateway": self.keys.gateway, "attached": False}
        return {
            "gateway": self.keys.gateway,
            "k": gw.k,
            "alive": gw.liveness.alive,
            "counters": gw.counters.as_dict() | {"telemetry_dropped": self.dropped},
            "config": gw.cfg.model_dump(mode="json"),
        }

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status, json.dumps(self.status(), default=str).encode())

    def close(self) -> None:
        """Publish what is queued, then undeclare everything (once): the command subscriber
        first, so that no command is answered after the publishers are gone."""
        if self._closing:
            return
        self._cmds.undeclare()  # type: ignore[no-untyped-call]
        with self._wake:
            self._closing = True
            self._wake.notify()
        self._thread.join(10)
        self._gone = True
        for entity in (
            self._token,
            self._supervisor,
            self._recorder,
            self._query,
            self._tel,
            self._json,
            self._events,
            self._acks,
        ):
            entity.undeclare()  # type: ignore[no-untyped-call]


class DecisionPace:
    """A lockstep loop that waits, at each boundary k = mM after the first, for the decision
    of period m from a supervisor that decides as the telemetry comes (``supervisor.policy:
    demand`` decides m from period m - 1): the run then applies each at its own boundary,
    however busy the host, as the simulation would. A supervisor that is gone is the gateway's
    hold to handle (``gateway.supervisor_timeout``); one that is there but sends nothing for
    ``idle`` s ends the run (:class:`HaltError`)."""

    def __init__(self, bridge: GatewayBridge, M: int, idle: float = 60.0) -> None:
        self.bridge = bridge
        self.M = M
        self.idle = idle

    def wait_for(self, k: int, stop: Callable[[], bool]) -> None:
        m, into = divmod(k, self.M)
        since = time.monotonic()
        while m > 0 and not into and self.bridge.decided < m and not stop():
            if self.bridge.silent_for() is not None:
                return
            if time.monotonic() - since > self.idle:
                raise HaltError(
                    f"the supervisor sent no decision for period m = {m} in {self.idle:g} s "
                    "(its policy decides every period)"
                )
            time.sleep(0.001)


def wait_for(
    ready: Callable[[], bool],
    timeout: float,
    stop: Callable[[], bool],
    what: str,
    tick: Callable[[], object] = lambda: None,
) -> bool:
    """Wait (polling every 10 ms, calling ``tick`` each time) until ``ready()``: ``True``;
    ``False`` after ``timeout`` s; :class:`StoppedError` once ``stop()`` (Ctrl-C, SIGTERM),
    within one poll. The one wait of every app for its peers before step 0."""
    deadline = time.monotonic() + timeout
    while not ready():
        if stop():
            raise StoppedError(f"while waiting for {what}")
        if time.monotonic() > deadline:
            return False
        tick()
        time.sleep(0.01)
    return True
