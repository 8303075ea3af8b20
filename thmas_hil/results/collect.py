"""Per-step telemetry of the gateway, and the hook list that carries it to its consumers
(Zenoh bridge, Rerun recorder, the run's own trajectory) at no cost when nobody listens."""

from collections.abc import Callable

import numpy as np

from thmas_hil.algorithm.plant import Plant
from thmas_hil.link.messages import StepTelemetry
from thmas_hil.results.trajectory import Trajectory

Hook = Callable[[StepTelemetry], None]


class TrajectoryCollector:
    """Collects telemetry into a :class:`Trajectory` (x(k), q(k), n(k), sigma(k)), compactly:
    (5N + 8) bytes a step in arrays that double when full (the frames carry float32, so x
    is kept as float32 without loss).

    The applied input ``u`` is the simulator's quantity: n_i(k) as the STATE frames report it
    for quantised runs (exact); for continuous runs, whose frames carry only sign(u_i), it is
    u_i(k) = (x_i(k+1) - x_i(k)) / |w(k)| of eq. (2) from the reported states (equal to the
    board's u_i within the float32 rounding of x)."""

    def __init__(self, n_modules: int, M: int, w: float, quantised: bool, plant: Plant) -> None:
        self.n = n_modules
        self.M = M
        self.w = w
        self.quantised = quantised
        self.plant = plant
        self.steps = 0
        self._x = np.empty((1024, n_modules + 1), dtype=np.float32)
        self._active = np.zeros((1024, n_modules), dtype=bool)
        self._n = np.zeros((1024, n_modules), dtype=np.int8)
        self._sigma = np.zeros(1024, dtype=np.int32)

    def __call__(self, rec: StepTelemetry) -> None:
        i = self.steps
        if i == self._sigma.shape[0]:
            self._x, self._active, self._n, self._sigma = (
                np.concatenate([a, np.zeros_like(a)])
                for a in (self._x, self._active, self._n, self._sigma)
            )
        self._x[i, : self.n] = rec.x
        self._x[i, self.n] = rec.x_leader
        self._active[i, [a - 1 for a in rec.active]] = True
        self._n[i] = rec.n_prev
        self._sigma[i] = rec.sigma
        self.steps += 1

    def trajectory(self, final: StepTelemetry | None = None) -> Trajectory:
        """The run so far; ``final`` supplies x(K) (the states after the last step)."""
        k = self.steps
        x = self._x[:k].astype(np.float64)
        n = self._n[:k].astype(np.float64)
        if final is not None:
            x = np.vstack([x, [*final.x, final.x_leader]])
            n = np.vstack([n, final.n_prev.astype(np.float64)[None]])
        active = self._active[:k].copy()
        u = np.zeros((k, self.n))
        if self.quantised:
            u[: n.shape[0] - 1] = n[1:]
        else:
            gain = np.abs(self.plant.gain(np.arange(k)))
            with np.errstate(divide="ignore", invalid="ignore"):
                u[: x.shape[0] - 1] = np.diff(x[:, : self.n], axis=0) / gain[: x.shape[0] - 1, None]
        u[~active] = 0.0
        return Trajectory(
            x=x,
            active=active,
            u=u,
            sigma=self._sigma[:k].astype(np.int64),
            w=self.w,
            quantised=self.quantised,
            M=self.M,
        )
