"""Per-step telemetry of the gateway, and the hook list that carries it to its consumers
(Zenoh bridge, Rerun recorder, the run's own trajectory) at no cost when nobody listens."""

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from thmas_hil.simulation.trajectory import Trajectory


@dataclass(frozen=True)
class StepTelemetry:
    """What the gateway knows at the end of step k.

    ``x`` holds x_i(k) as the modules reported it (NaN: no answer), ``n_prev`` the inputs they
    applied in step k-1 (carried by the same frames), ``active`` the module ids of q(k).
    """

    k: int
    m: int
    sigma: int
    x_leader: float
    x: NDArray[np.float64]
    n_prev: NDArray[np.int8]
    active: tuple[int, ...]
    alive: tuple[int, ...]
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def error(self) -> float:
        """max_i |x_i(k) - x_L(k)| over the modules that answered."""
        d = np.abs(self.x - self.x_leader)
        return float(np.nanmax(d)) if np.any(np.isfinite(d)) else float("nan")


Hook = Callable[[StepTelemetry], None]


class TrajectoryRecorder:
    """Collects telemetry into a :class:`Trajectory` (x(k), q(k), n(k), sigma(k))."""

    def __init__(self, n_modules: int, M: int, w: float, quantised: bool) -> None:
        self.n = n_modules
        self.M = M
        self.w = w
        self.quantised = quantised
        self.records: list[StepTelemetry] = []

    def __call__(self, rec: StepTelemetry) -> None:
        self.records.append(rec)

    def trajectory(self, final: StepTelemetry | None = None) -> Trajectory:
        """The run so far; ``final`` supplies x(K) (the states after the last step)."""
        recs = self.records + ([final] if final is not None else [])
        steps = len(self.records)
        x = np.empty((len(recs), self.n + 1))
        for i, r in enumerate(recs):
            x[i, : self.n] = r.x
            x[i, self.n] = r.x_leader
        active = np.zeros((steps, self.n), dtype=bool)
        for i, r in enumerate(self.records):
            active[i, [a - 1 for a in r.active]] = True
        u = np.zeros((steps, self.n))
        for i in range(1, len(recs)):
            u[i - 1] = recs[i].n_prev
        u[~active] = 0.0
        sigma = np.array([r.sigma for r in self.records], dtype=np.int64)
        return Trajectory(
            x=x, active=active, u=u, sigma=sigma, w=self.w, quantised=self.quantised, M=self.M
        )
