"""Per-step telemetry of the gateway, and the hook list that carries it to its consumers
(Zenoh bridge, Rerun recorder, the run's own trajectory) at no cost when nobody listens."""

from collections.abc import Callable

import numpy as np

from thmas_hil.protocol.messages import StepTelemetry
from thmas_hil.simulation.trajectory import Trajectory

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
