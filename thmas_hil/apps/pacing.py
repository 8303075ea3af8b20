"""Real-time pacing and the loop's timing report.

The pacer starts step k at t0 + k * period with sleep-then-spin (as cyclictest measures it),
counts overruns and never absorbs them; in its slack it runs the caller's housekeeping (the
garbage collector, see :mod:`thmas_hil.apps.realtime`). :class:`StepTimes` keeps the start
error, the loop time and where it went (:data:`PHASES`) of the last steps in preallocated
arrays (nothing grows per step).
"""

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

#: the last part of each wait is spent spinning, since sleep() wakes up late by up to this
SPIN = 200e-6
#: ... but no more than this share of the period: a real-time thread that spins its whole
#: slack is throttled by the kernel (``sched_rt_runtime_us``: 950 ms a second), a 50 ms
#: stall (at 250 us, a step of ~120 us and 200 us of spin overran 14 % of the steps)
SPIN_SHARE = 0.2
#: housekeeping runs in a wait only when at least this much time is left before the spin
SLACK = 500e-6
#: steps whose times are kept for the report (a ring: the last ones)
KEEP = 1 << 17
#: where a step's time goes: the leader's step (eq. 1 at k = mM, the scheduler, what the
#: followers hear; in real time before the period starts), sending REF/GAIN/SYNC (encoding
#: and the bus), collecting the STATEs (waiting on the bus and decoding), handing the step
#: off (liveness, telemetry, the hooks); the loop time is the last three
PHASES = ("leader", "send", "collect", "hand-off")


def spin(period: float) -> float:
    """How much of a wait for a step (or for what a step sends) is spent spinning at
    ``period`` (s): :data:`SPIN`, at most :data:`SPIN_SHARE` of the period."""
    return min(SPIN, SPIN_SHARE * period)


def sync_wait(period: float | None) -> tuple[float, float]:
    """How emulated boards wait for each SYNC in a rig whose gateway keeps ``period`` (s;
    ``None``: lockstep): the period after the last SYNC it is due (0: as soon as they have
    answered it) and the spin around it (s)."""
    return (0.0, SPIN) if period is None else (period, spin(period))


@dataclass(frozen=True)
class Spread:
    """p50 / p99 / max of a time (s)."""

    p50: float
    p99: float
    max: float

    @classmethod
    def of(cls, values: np.ndarray) -> "Spread":
        if not values.size:
            return cls(0.0, 0.0, 0.0)
        p50, p99 = np.percentile(values, [50, 99])
        return cls(float(p50), float(p99), float(values.max()))

    def us(self) -> dict[str, float]:
        return {
            "p50_us": round(self.p50 * 1e6, 1),
            "p99_us": round(self.p99 * 1e6, 1),
            "max_us": round(self.max * 1e6, 1),
        }

    def __str__(self) -> str:
        return (
            f"p50 {self.p50 * 1e6:.1f} us, p99 {self.p99 * 1e6:.1f} us, max {self.max * 1e6:.1f} us"
        )


@dataclass(frozen=True)
class TimingReport:
    """How the loop kept time: start error (real time only), loop time per step, overruns."""

    steps: int
    period: float | None
    overruns: int
    start_error: Spread | None
    loop: Spread
    #: each of :data:`PHASES` over the steps, and in the step of the longest loop time (s)
    phases: dict[str, Spread] = field(default_factory=dict)
    worst: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return {
            "steps": self.steps,
            "mode": "lockstep" if self.period is None else "realtime",
            "period_us": None if self.period is None else round(self.period * 1e6, 3),
            "overruns": self.overruns,
            "start_error": None if self.start_error is None else self.start_error.us(),
            "loop_time": self.loop.us(),
            "phases": {name: s.us() for name, s in self.phases.items()},
            "worst_step_us": {name: round(v * 1e6, 1) for name, v in self.worst.items()},
        }

    def breakdown(self) -> str:
        """Where the longest step's time went, phase by phase."""
        if not self.worst:
            return ""
        parts = ", ".join(f"{name} {v * 1e6:.0f}" for name, v in self.worst.items())
        return f"; the longest step: {parts} us"

    def __str__(self) -> str:
        loop = f"loop time per step {self.loop}{self.breakdown()}"
        if self.period is None:
            return f"timing: lockstep, {self.steps} steps; {loop}"
        assert self.start_error is not None
        share = 100 * self.overruns / max(self.steps, 1)
        return (
            f"timing: real time, period {self.period * 1e6:g} us, {self.steps} steps, "
            f"{self.overruns} overruns ({share:.2f} % of the steps did not fit); start error "
            f"{self.start_error}; {loop}"
        )


class StepTimes:
    """Start error and loop time of the last :data:`KEEP` steps."""

    def __init__(self, keep: int = KEEP) -> None:
        # written once here (np.full, not the lazily mapped np.zeros): the ring's memory is
        # the process's from the start, not a growth over its first KEEP steps
        self.late = np.full(keep, 0.0)
        self.loop = np.full(keep, 0.0)
        self.phases = np.full((keep, len(PHASES)), np.nan, dtype=np.float32)
        self.n = 0

    def record(self, late: float, loop: float, phases: Sequence[float] = ()) -> None:
        """One step: its start error, its loop time and (optionally) each of :data:`PHASES`."""
        i = self.n % self.late.size
        self.late[i] = late
        self.loop[i] = loop
        self.phases[i] = phases if phases else np.nan
        self.n += 1

    def report(self, period: float | None, overruns: int) -> TimingReport:
        kept = min(self.n, self.late.size)
        phases = self.phases[:kept]
        timed = kept > 0 and not np.isnan(phases).any()
        longest = int(np.argmax(self.loop[:kept])) if timed else 0
        return TimingReport(
            self.n,
            period,
            overruns,
            None if period is None else Spread.of(self.late[:kept]),
            Spread.of(self.loop[:kept]),
            {n: Spread.of(phases[:, j]) for j, n in enumerate(PHASES)} if timed else {},
            dict(zip(PHASES, map(float, phases[longest]), strict=True)) if timed else {},
        )


@dataclass
class Pacer:
    """Starts step k at t0 + k * period, t0 when step 0 began; a step that starts late is an
    overrun."""

    period: float
    #: run in the slack of a wait (e.g. a garbage collection), when there is time for it
    housekeeping: Callable[[], object] | None = None
    t0: float = field(default_factory=time.perf_counter)
    overruns: int = 0
    k: int = 0

    def deadline(self) -> float:
        return self.t0 + self.k * self.period

    def wait(self) -> float:
        """Wait for the start of the next step; returns how late it started (s)."""
        target = self.deadline()
        spin = self.spin
        now = time.perf_counter()
        if self.k == 0:  # the pace begins with the first step (before it, no step was late)
            self.t0 = target = now
        elif now > target:  # the last step's work did not fit in its period
            self.overruns += 1
        if self.tidy(now):
            now = time.perf_counter()
        if target - now > spin:
            time.sleep(target - now - spin)
        while (now := time.perf_counter()) < target:
            pass
        late = now - target
        if late > self.period:
            # start afresh from now: a late step is reported, not made up for by rushing
            self.t0 = now - self.k * self.period
        self.k += 1
        return late

    @property
    def spin(self) -> float:
        """How much of each wait is spent spinning (s)."""
        return spin(self.period)

    def tidy(self, now: float) -> bool:
        """The housekeeping, if there is time for it before the next step (``now``: the
        time); whether it ran."""
        if self.housekeeping is None or self.deadline() - now <= self.spin + SLACK:
            return False
        self.housekeeping()
        return True

    def remaining(self) -> float:
        """Time left until the next step should start."""
        return self.deadline() - time.perf_counter()
