"""The gateway's side of Zenoh: telemetry and events out, supervisor commands in.

It plugs into the gateway's telemetry and event hooks and is its command source. It never
blocks the control loop: telemetry goes through a bounded queue to a publishing thread, and
what does not fit is counted (``telemetry_dropped``, in the telemetry itself) and reported.
Events, acks and commands use ``CongestionControl.BLOCK``: they must arrive.
"""

import json
import threading
import time
from collections import deque
from typing import Any

import zenoh

from thmas_hil.apps.commands import MAX_PENDING
from thmas_hil.apps.gateway import Gateway
from thmas_hil.config import Config
from thmas_hil.errors import WireError
from thmas_hil.link.keys import GatewayKeys, SystemKeys
from thmas_hil.link.messages import Command, Event, Level, StepTelemetry
from thmas_hil.link.wire import (
    MAX_COMMAND_BYTES,
    ack_json,
    decode_command,
    encode_telemetry,
    event_json,
    telemetry_json,
)
from thmas_hil.transport.zenoh_session import matched

BLOCK = zenoh.CongestionControl.BLOCK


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
    ) -> None:
        self.keys = keys
        self.every = telemetry_every
        self.json_every = json_every
        self.limit = queue
        self.gateway: Gateway | None = None
        self.dropped = 0
        self.published = 0
        self.malformed = 0
        #: samples on keys other than exactly this gateway's command key, dropped
        self.foreign = 0
        self._tel = session.declare_publisher(keys.telemetry)
        self._json = session.declare_publisher(keys.telemetry_json)
        self._events = session.declare_publisher(keys.events, congestion_control=BLOCK)
        self._acks = session.declare_publisher(keys.ack, congestion_control=BLOCK)
        self._inbox: list[Command] = []
        self._inbox_lock = threading.Lock()
        self._reported_malformed = 0
        self._cmds = session.declare_subscriber(keys.cmd, self._on_command)
        self._query = session.declare_queryable(keys.status, self._on_query)
        self._token = session.liveliness().declare_token(keys.alive)
        #: when the supervisor's token went (monotonic s); None: it is there, or never was
        self._supervisor_gone: float | None = None
        self._supervisor = session.liveliness().declare_subscriber(
            SystemKeys(keys.system).supervisor_alive, self._on_supervisor, history=True
        )
        self._queue: deque[tuple[str, Any]] = deque()
        self._queued_telemetry = 0
        self._wake = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._publish, name="zenoh-bridge", daemon=True)
        self._thread.start()

    def attach(self, gateway: Gateway) -> None:
        """Become ``gateway``'s command source and listen to its telemetry and events."""
        self.gateway = gateway
        gateway.source = self
        gateway.hooks.append(self.on_telemetry)
        gateway.event_hooks.append(self.on_event)

    # -- in: commands ----------------------------------------------------------------------
    def _on_command(self, sample: zenoh.Sample) -> None:
        """Zenoh's receive thread: every command is decoded as it arrives. A valid one waits
        for the gateway (at most MAX_PENDING); any other is refused and answered right here,
        so a flood is paced by the answers (BLOCK) and never piles up in memory."""
        if str(sample.key_expr) != self.keys.cmd:
            # defence in depth: a put on an overlapping or wildcard key (``**``) that the
            # access control let through is no command for this gateway
            self.foreign += 1
            return
        try:
            payload = sample.payload
            if len(payload) > MAX_COMMAND_BYTES:  # refused before it is even copied
                raise WireError(f"command of {len(payload)} bytes is longer than allowed")
            cmd = decode_command(payload.to_bytes(), source="zenoh")
            with self._inbox_lock:
                if len(self._inbox) >= MAX_PENDING:
                    raise WireError(
                        f"command {cmd.id}: {MAX_PENDING} commands already wait for the "
                        "next boundary",
                        cmd.id,
                    )
                self._inbox.append(cmd)
        except WireError as e:
            self.malformed += 1
            k = self.gateway.k if self.gateway is not None else 0
            text = f"malformed command: {e}"
            ev = Event(k, Level.WARNING, "command_refused", text, {"id": e.command_id})
            self._events.put(event_json(ev, self.keys.gateway))
            if e.command_id is not None:
                self._acks.put(ack_json(e.command_id, False, k, text))

    def poll(self) -> int:
        """How many valid commands wait for the gateway's next boundary."""
        with self._inbox_lock:
            return len(self._inbox)

    def _report_refusals(self, k: int) -> None:
        """Loop thread: the refusals made on the receive thread, as one event per M steps."""
        gw = self.gateway
        new = self.malformed - self._reported_malformed
        if new and gw is not None and (self._reported_malformed == 0 or k % gw.M == 0):
            self._reported_malformed = self.malformed
            gw.emit(
                Level.WARNING,
                "commands_refused",
                f"{new} malformed command(s) refused and answered (ack) since the last report; "
                f"{self.malformed} in all",
                count=new,
            )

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
        elif self._supervisor_gone is None:
            self._supervisor_gone = time.monotonic()

    def silent_for(self) -> float | None:
        """How long (s) the supervisor has been gone; ``None`` while it is there or before it
        ever was (the gateway asks before every step: an attribute read, nothing more)."""
        since = self._supervisor_gone
        return None if since is None else time.monotonic() - since

    def acks_heard(self) -> bool:
        """Whether some subscriber receives this gateway's acks."""
        return matched(self._acks)

    def subscribed(self) -> bool:
        """Whether some subscriber receives this gateway's telemetry."""
        return matched(self._tel)

    # -- out: telemetry and events -------------------------------------------------------------
    def on_telemetry(self, rec: StepTelemetry) -> None:
        self._report_refusals(rec.k)
        if rec.k % self.every:
            return
        with self._wake:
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
                    self._acks.put(
                        ack_json(
                            cid,
                            item.kind == "command_applied",
                            int(item.data.get("k", item.k)),
                            item.text,
                        )
                    )

    @classmethod
    def from_config(cls, session: zenoh.Session, cfg: Config, name: str) -> "GatewayBridge":
        """The bridge of gateway ``name`` with the config's ``zenoh.*`` settings."""
        z = cfg.zenoh
        return cls(
            session,
            GatewayKeys(cfg.system.name, name),
            telemetry_every=z.telemetry_every,
            json_every=z.json_every,
            queue=z.queue,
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
        """Publish what is queued, then undeclare everything (once)."""
        if self._closing:
            return
        with self._wake:
            self._closing = True
            self._wake.notify()
        self._thread.join(10)
        for entity in (
            self._token,
            self._supervisor,
            self._query,
            self._cmds,
            self._tel,
            self._json,
            self._events,
            self._acks,
        ):
            entity.undeclare()  # type: ignore[no-untyped-call]
