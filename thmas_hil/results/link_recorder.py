"""The recorder on the far side of Zenoh: subscribes to gateways' telemetry and events and logs
them to Rerun (``thmas-hil record``, and the recorder of ``thmas-hil run``)."""

import threading
import time
from collections.abc import Callable

import rerun as rr
import zenoh

from thmas_hil.errors import WireError
from thmas_hil.link.keys import GatewayKeys, SystemKeys
from thmas_hil.link.presence import Presence
from thmas_hil.link.wire import decode_event, decode_telemetry
from thmas_hil.results.rerun_recorder import Recorder


class LinkRecorder:
    """One :class:`Recorder` per gateway (entity prefix ``/<gateway>`` when there are several),
    fed from Zenoh by a polling thread (channels, not callbacks: no exit hang). Pass the
    ``recorders`` of an earlier link to carry on after a restart (gaps are then counted)."""

    def __init__(
        self,
        session: zenoh.Session,
        system: str,
        gateways: list[str],
        stream: rr.RecordingStream,
        n_modules: int,
        Ts: float,
        recorders: dict[str, Recorder] | None = None,
    ) -> None:
        fifo = zenoh.handlers.FifoChannel
        self.recorders: dict[str, Recorder] = {}
        self._subs = []
        for g in gateways:
            keys = GatewayKeys(system, g)
            prefix = f"/{g}" if len(gateways) > 1 else ""
            self.recorders[g] = (
                recorders[g] if recorders else Recorder(stream, n_modules, Ts, prefix=prefix)
            )
            self._subs.append((g, "t", session.declare_subscriber(keys.telemetry, fifo(1_000_000))))
            self._subs.append((g, "e", session.declare_subscriber(keys.events, fifo(100_000))))
        self._token = session.liveliness().declare_token(SystemKeys(system).recorder_alive)
        self.bad = 0
        self.last_k: dict[str, int] = {}
        #: each gateway's presence, as far as its events tell (the caller follows its token)
        self.presence = {g: Presence() for g in gateways}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def poll(self) -> int:
        """Log everything that arrived; returns how many samples."""
        count = 0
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
                        rec.on_event(ev)
                        self.presence[g].event(ev.kind)
                except (WireError, KeyError, ValueError):
                    self.bad += 1
        return count

    def start(self, period: float = 0.005) -> None:
        def loop() -> None:
            while not self._stop.is_set():
                if not self.poll():
                    time.sleep(period)
            self.poll()

        self._thread = threading.Thread(target=loop, name="recorder", daemon=True)
        self._thread.start()

    def wait_for(self, done: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if done():
                return True
            time.sleep(0.01)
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
