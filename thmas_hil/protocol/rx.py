"""The receive path's guard: decode, check alive counters, count and report what is dropped.

Nothing raises out of :meth:`RxGuard.accept`: a bad frame is counted by reason, reported (with
its ID and data) to the ``on_reject`` callback and kept in a short history, and dropped.
"""

from collections import Counter, deque
from collections.abc import Callable

import can

from thmas_hil.errors import FrameError
from thmas_hil.protocol.codec import Codec, Rejected, RejectReason
from thmas_hil.protocol.frames import ALIVE_MODULO, Frame, State

#: The step a receiver passes before any SYNC: none is in progress, so every STATE is stale
#: (one taken then would set its sender's alive counter, and a forged one would cost the
#: genuine first STATE after it)
NO_STEP = -1
#: A jump of the alive counter by more than this is taken as an old (stale) frame, unless the
#: next frame follows on from it (the sender was silent for a while, e.g. a dropout).
MAX_ALIVE_GAP = ALIVE_MODULO // 2


def stale(arbitration_id: int, data: bytes, module: int, k: int, step: int) -> Rejected:
    """The rejection of module ``module``'s STATE for step ``k`` while ``step`` is on the wire
    (or :data:`NO_STEP`)."""
    expected = f"expected {step}" if step != NO_STEP else "before the first SYNC"
    return Rejected(
        RejectReason.STALE_STEP,
        arbitration_id,
        data,
        f"STATE of module {module} for step {k}, {expected}",
    )


class RxGuard:
    """Decodes received frames and drops the bad ones, counting each kind."""

    def __init__(
        self, codec: Codec, on_reject: Callable[[Rejected], None] | None = None, history: int = 64
    ) -> None:
        self.codec = codec
        self.on_reject = on_reject
        self.counts: Counter[RejectReason] = Counter()
        self.accepted = 0
        #: frames dropped for what they are alone (:meth:`decode`: ID, length, CRC, ranges),
        #: not by this receiver's step and alive checks
        self.undecoded = 0
        self.alive_gaps = 0
        self.recent: deque[Rejected] = deque(maxlen=history)
        self._alive: dict[tuple[type, int], int] = {}
        self._candidate: dict[tuple[type, int], int] = {}
        #: changes of STATE's alive-counter tracking made here (a mirror knows when to look)
        self.version = 0

    def accept(self, msg: can.Message, step: int | None = None) -> Frame | None:
        """The frame, or ``None`` when it was rejected (and counted). With ``step`` (the
        step on the wire, k mod 4096, or :data:`NO_STEP`) a STATE of another step is rejected
        as stale.

        Every check comes first; only a frame that passes them all updates the sender's
        alive-counter tracking, so a rejected frame never costs the genuine one after it."""
        return self.check(msg, self.decode(msg), step)

    def decode(self, msg: can.Message) -> Frame | Rejected:
        """The checks that depend on the frame alone (format, ID, length, CRC, ranges): its
        frame, or why it is rejected. The same for every receiver: several guards may share
        one decoding (:meth:`check` each)."""
        try:
            return self.codec.decode(msg)
        except FrameError as e:
            assert isinstance(e.rejected, Rejected)
            return e.rejected

    def check(
        self, msg: can.Message, decoded: Frame | Rejected, step: int | None = None
    ) -> Frame | None:
        """This receiver's checks of a decoded frame (step, alive counters): see
        :meth:`accept`."""
        if isinstance(decoded, Rejected):
            self.undecoded += 1
            self.reject(decoded)
            return None
        frame = decoded
        if step is not None and isinstance(frame, State) and frame.k != step:
            self.reject(stale(msg.arbitration_id, bytes(msg.data), frame.module, frame.k, step))
            return None
        alive = getattr(frame, "alive", None)
        if isinstance(frame, State):
            self.version += 1
        if alive is not None:
            key = (type(frame), getattr(frame, "module", 0))
            last = self._alive.get(key)
            if last is not None:
                step = (alive - last) % ALIVE_MODULO
                resync = self._candidate.pop(key, None) == (alive - 1) % ALIVE_MODULO
                if step == 0 or (step > MAX_ALIVE_GAP and not resync):
                    if step == 0:
                        reason = RejectReason.REPEATED_ALIVE
                    else:
                        reason = RejectReason.STALE_ALIVE
                        self._candidate[key] = alive
                    detail = f"{frame.MESSAGE} alive {alive} after {last}"
                    self.reject(Rejected(reason, msg.arbitration_id, bytes(msg.data), detail))
                    return None
                if not resync:
                    self.alive_gaps += step - 1
            self._alive[key] = alive
        self.accepted += 1
        return frame

    def reject(self, rejected: Rejected) -> None:
        """Count and report a dropped frame (also for checks made by the caller)."""
        self.counts[rejected.reason] += 1
        self.recent.append(rejected)
        if self.on_reject is not None:
            self.on_reject(rejected)

    def rejected_elsewhere(self, reason: RejectReason, count: int, last: list[Rejected]) -> None:
        """``count`` frames rejected for ``reason`` by the same checks elsewhere
        (:mod:`thmas_hil.apps.fastpath`), where the ``on_reject`` callback would have said
        nothing of them: counted, the ``last`` of them (the latest at most) kept in the
        history."""
        self.counts[reason] += count
        self.recent.extend(last)

    def forget(self, cls: type, module: int) -> None:
        """Restart alive tracking of one sender (e.g. after it rebooted)."""
        self._alive.pop((cls, module), None)
        self._candidate.pop((cls, module), None)
        self.version += 1

    def tracking(self, cls: type) -> tuple[dict[int, int], dict[int, int]]:
        """The alive counter last taken of each sender of ``cls`` frames, and the counters
        of those whose resynchronisation is pending."""
        return (
            {m: a for (c, m), a in self._alive.items() if c is cls},
            {m: a for (c, m), a in self._candidate.items() if c is cls},
        )

    def taken_states(self, alive: dict[int, int], count: int, gaps: int) -> None:
        """``count`` STATE frames that passed every check elsewhere
        (:mod:`thmas_hil.apps.fastpath`), each with its alive counter on by 1 to
        :data:`MAX_ALIVE_GAP` and no resynchronisation pending (``gaps``: the counts they
        skipped), the last of each module with ``alive[module]``: what :meth:`check` would
        have done with them."""
        for m, a in alive.items():
            self._alive[(State, m)] = a
        self.accepted += count
        self.alive_gaps += gaps

    def describe(self) -> str:
        """``accepted A, rejected R (reason n, ...)`` for reports."""
        kinds = ", ".join(
            f"{r.value} {n}" for r, n in sorted(self.counts.items(), key=lambda i: i[0].value)
        )
        return f"accepted {self.accepted}, rejected {self.rejected}" + (
            f" ({kinds})" if kinds else ""
        )

    @property
    def rejected(self) -> int:
        return sum(self.counts.values())
