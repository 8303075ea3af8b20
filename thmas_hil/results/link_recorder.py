"""The recorder on the far side of Zenoh: subscribes to gateways' telemetry and events and logs
them to Rerun (``thmas-hil record``, and the recorder of ``thmas-hil run``)."""

import threading
import time
from collections.abc import Callable

import rerun as rr
import zenoh

from thmas_hil.errors import HaltError, WireError
from thmas_hil.link.keys import GatewayKeys, SystemKeys
from thmas_hil.link.messages import Event, Level
from thmas_hil.link.presence import RUN_END, Presence
from thmas_hil.link.wire import decode_event, decode_telemetry
from thmas_hil.results.rerun_recorder import (
    LIVE_LATENCY,
    RerunRecorder,
    Segments,
)

#: events a gateway gets recorded a second at most (its own are far fewer: a flood is not)
EVENTS_PER_S = 200


class LinkRecorder:
    """One :class:`RerunRecorder` per gateway (entity prefix ``/<gateway>`` when there are several),
    fed from Zenoh by a polling thread (channels, not callbacks: no exit hang), in chunks of
    1,000 steps, and at least every :data:`LIVE_LATENCY` s for a ``live`` viewer; with
    ``segments``, in a new file as each fills (:class:`Segments`). Pass the ``recorders`` of
    an earlier link to carry on after a restart (gaps are then counted)."""

    def __init__(
        self,
        session: zenoh.Session,
        system: str,
        gateways: list[str],
        stream: rr.RecordingStream,
        n_modules: int,
        Ts: float,
        recorders: dict[str, RerunRecorder] | None = None,
        live: bool = False,
        segments: Segments | None = None,
    ) -> None:
        fifo = zenoh.handlers.FifoChannel
        self.segments = segments
        self.recorders: dict[str, RerunRecorder] = {}
        self._subs = []
        latency = LIVE_LATENCY if live else None
        for g in gateways:
            keys = GatewayKeys(system, g)
            prefix = f"/{g}" if len(gateways) > 1 else ""
            self.recorders[g] = (
                recorders[g]
                if recorders
                else RerunRecorder(stream, n_modules, Ts, prefix=prefix, latency=latency)
            )
            self._subs.append((g, "t", session.declare_subscriber(keys.telemetry, fifo(1_000_000))))
            self._subs.append((g, "e", session.declare_subscriber(keys.events, fifo(100_000))))
        self._token = session.liveliness().declare_token(SystemKeys(system).recorder_alive)
        self.bad = 0
        #: what the first bad sample was
        self.first_bad: str | None = None
        self.events_dropped = 0
        #: the step at which each gateway said its run ended (its run_end event)
        self.ended_at: dict[str, int] = {}
        self._rate: dict[str, tuple[float, int, int]] = {}
        self.last_k: dict[str, int] = {}
        #: each gateway's presence, as far as its events tell (the caller follows its token)
        self.presence = {g: Presence() for g in gateways}
        #: why the polling thread died (it then records nothing more), or None
        self.failure: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if segments is not None:
            segments.on_new_file.extend(r.log_static for r in self.recorders.values())

    def poll(self) -> int:
        """Log everything that arrived; returns how many samples. A bad sample is counted and
        dropped (``bad``; nothing raises out of here); events beyond :data:`EVENTS_PER_S` a
        second from one gateway are counted, not logged (``events_dropped``, said in the
        recording once a second): what a flood costs is bounded."""
        count = 0
        now = time.monotonic()
        for g, kind, sub in self._subs:
            rec = self.recorders[g]
            while (s := sub.try_recv()) is not None:
                count += 1
                try:
                    if kind == "t":
                        t = decode_telemetry(s.payload.to_bytes())
                        rec.on_telemetry(t)
                        self.last_k[g] = t.k
                    else:
                        ev = decode_event(s.payload.to_bytes())
                        self.presence[g].event(ev.kind)
                        if ev.kind == RUN_END:
                            self.ended_at[g] = ev.k
                        if self._admit(g, now, ev.k):
                            rec.on_event(ev)
                except WireError as e:
                    self.bad += 1
                    self.first_bad = self.first_bad or f"gateway {g}: {e}"
        if self.segments is not None:
            self.segments.sent(sum(r.chunks for r in self.recorders.values()))
        return count

    def _admit(self, g: str, now: float, k: int) -> bool:
        """Whether an event of ``g`` at ``now`` is logged (at most EVENTS_PER_S a second)."""
        start, n, dropped = self._rate.get(g, (now, 0, 0))
        if now - start >= 1.0:
            if dropped:
                self.recorders[g].on_event(
                    Event(k, Level.WARNING, "events_dropped", f"{dropped} events of gateway "
                          f"{g} not recorded: more than {EVENTS_PER_S} a second")
                )  # fmt: skip
            start, n, dropped = now, 0, 0
        admit = n < EVENTS_PER_S
        self._rate[g] = (start, n + admit, dropped + (not admit))
        self.events_dropped += not admit
        return admit

    def start(self, period: float = 0.002) -> None:
        def loop() -> None:
            try:
                while not self._stop.is_set():
                    if not self.poll():
                        time.sleep(period)
                self.poll()
            except BaseException as e:  # said by failure, and by the run that it fails
                self.failure = f"{type(e).__name__}: {e}"

        self._thread = threading.Thread(target=loop, name="recorder", daemon=True)
        self._thread.start()

    def alive(self) -> bool:
        """Whether the polling thread runs (or was never started)."""
        return self.failure is None and (self._thread is None or self._thread.is_alive())

    def wait_for(self, done: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if done():
                return True
            time.sleep(0.01)
        return done()

    def wait_until(self, last: dict[str, int], idle: float = 30.0) -> bool:
        """Wait until every gateway's step ``last[g]`` is heard, as long as the recorder makes
        progress: it gives up once nothing new arrived for ``idle`` s (busy or not, a live
        link delivers within that) or when its thread died."""

        def done() -> bool:
            return all(self.last_k.get(g, -1) >= k for g, k in last.items())

        seen, since = dict(self.last_k), time.monotonic()
        while not done() and self.alive():
            if self.last_k != seen:
                seen, since = dict(self.last_k), time.monotonic()
            elif time.monotonic() - since > idle:
                break
            time.sleep(0.005)
        return done()

    def close(self) -> None:
        """Stop polling, log what is left, flush every recorder."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
        else:
            self.poll()
        for rec in self.recorders.values():
            rec.flush()
        self._token.undeclare()  # type: ignore[no-untyped-call]
        for _, _, sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]


class RecorderPace:
    """A lockstep loop paced by its recorder (bounded backpressure: step k starts once the
    recorder has heard step k - ``window``), so that nothing it records is lost to speed; a
    recorder whose thread died ends the run (:class:`HaltError`)."""

    def __init__(
        self, link: LinkRecorder, gateway: str, window: int = 256, idle: float = 60.0
    ) -> None:
        self.link = link
        self.gateway = gateway
        self.window = window
        #: a recorder that hears nothing new for this long (s) while the loop waits is cut off
        self.idle = idle

    def wait_for(self, k: int, stop: Callable[[], bool]) -> None:
        need = k - self.window
        heard = self.link.last_k.get(self.gateway, -1)
        since = time.monotonic()
        while heard < need and not stop():
            if not self.link.alive():
                raise HaltError(f"the recorder stopped: {self.link.failure or 'its thread ended'}")
            time.sleep(0.001)
            if (now := self.link.last_k.get(self.gateway, -1)) != heard:
                heard, since = now, time.monotonic()
            elif time.monotonic() - since > self.idle:
                raise HaltError(
                    f"the recorder heard nothing for {self.idle:g} s (last step k = {heard}): "
                    "its Zenoh link is cut"
                )
