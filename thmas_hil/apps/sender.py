"""The gateway's sending side: one frame at a time onto the bus, retried with backoff when the
bus refuses it (ENOBUFS, bus-off; :func:`thmas_hil.transport.canbus.send`), counted, never
raising."""

import errno
from collections.abc import Callable
from dataclasses import dataclass, fields

import can

from thmas_hil.link.messages import Level
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import Frame
from thmas_hil.transport import canbus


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
    #: REF repeated while a lockstep step waited (keeps the boards' watchdog fed)
    keepalives: int = 0
    #: gauges of the last finished step (us; in step k's telemetry: step k-1's): its loop
    #: time and (real time) how late it started
    loop_us: int = 0
    start_error_us: int = 0
    #: times the supervisor was gone past gateway.supervisor_timeout (modules to safe state)
    supervisor_gaps: int = 0
    #: frames on the gateway's own IDs that it did not send (another node sending as it)
    foreign_frames: int = 0
    #: frames the emulated boards sent that never reached the gateway (lockstep's evidence,
    #: :class:`thmas_hil.transport.evidence.BoardsEvidence`)
    lost_in_transit: int = 0
    #: steps of the real-time loop in C whose record found the hand-off full (their telemetry
    #: lost: the thread that reads it fell behind; :mod:`thmas_hil.apps.cloop`)
    handoff_dropped: int = 0

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in _COUNTER_NAMES}


_COUNTER_NAMES = tuple(f.name for f in fields(BusCounters))


class Sender:
    """Sends frames on ``bus`` with up to ``attempts`` tries each, counting in ``counters``."""

    def __init__(
        self,
        bus: can.BusABC,
        codec: Codec,
        attempts: int,
        counters: BusCounters,
        emit: Callable[..., None],
        fast: Callable[[Frame], bool] | None = None,
    ) -> None:
        self.bus = bus
        self.codec = codec
        self.attempts = attempts
        self.counters = counters
        self.emit = emit
        #: sends a frame in C when it can (:meth:`thmas_hil.apps.fastpath.FastPath.send`,
        #: gateway.impl: c): what it does not send goes this way
        self.fast = fast

    def send(self, frame: Frame) -> bool:
        """Send one frame; ``False`` (counted and reported) when every attempt failed."""
        if self.fast is not None and self.fast(frame):
            self.counters.tx_frames += 1
            return True
        retried, last = canbus.send(self.bus, self.codec.encode(frame), self.attempts)
        self.counters.tx_retries += retried
        if last is None:
            self.counters.tx_frames += 1
            return True
        self.counters.tx_failed += 1
        code = getattr(last, "errno", None) or getattr(last, "error_code", None)
        why = "transmit buffer full (ENOBUFS)" if code == errno.ENOBUFS else str(last)
        self.emit(
            Level.ERROR,
            "bus_error",
            f"{frame.MESSAGE} not sent after {self.attempts} attempts: {why}",
        )
        return False
