"""Real-time pacing: a fixed period with sleep-then-spin, overruns counted, never absorbed."""

import time
from collections import deque
from dataclasses import dataclass, field

#: the last part of each wait is spent spinning, since sleep() wakes up late by up to this
SPIN = 200e-6


@dataclass
class Pacer:
    """Starts step k at t0 + k * period; a step that starts late is an overrun."""

    period: float
    t0: float = field(default_factory=time.perf_counter)
    overruns: int = 0
    k: int = 0
    #: how late the last steps started (s), bounded
    lateness: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))

    def deadline(self) -> float:
        return self.t0 + self.k * self.period

    def wait(self) -> float:
        """Wait for the start of the next step; returns how late it started (s)."""
        target = self.deadline()
        now = time.perf_counter()
        if now > target:  # the last step's work did not fit in its period
            self.overruns += 1
        if target - now > SPIN:
            time.sleep(target - now - SPIN)
        while (now := time.perf_counter()) < target:
            pass
        late = now - target
        if late > self.period:
            # start afresh from now: a late step is reported, not made up for by rushing
            self.t0 = now - self.k * self.period
        self.lateness.append(late)
        self.k += 1
        return late

    def remaining(self) -> float:
        """Time left until the next step should start."""
        return self.deadline() - time.perf_counter()
