"""A run's data and metrics: the result object of the simulator and of the HIL gateway."""

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

from thmas_hil.results.metrics import (
    RunMetrics,
    default_tolerance,
    settling_after,
    switch_band,
    tail_length,
)
from thmas_hil.transport.files import new_file


@dataclass
class Trajectory:
    """States, active sets and inputs of a K-step run.

    Attributes
    ----------
    x : (K+1, N+1) float
        x(k) of eq. (12), followers 0..N-1 then the leader (the paper's L = N+1) last.
    active : (K, N) bool
        q_i(k) of eq. (2).
    u : (K, N) float
        The applied input: n_i(k) in {-1, 0, 1} when quantised (eq. 30), u_i(k) (eq. 23)
        otherwise; 0 for inactive followers. The same quantity in simulation and HIL (a HIL
        run derives continuous u_i from the reported states, see
        :class:`thmas_hil.results.collect.TrajectoryCollector`).
    sigma : (K,) int
        sigma(m) in force at step k (eq. 6).
    w : float
        max_k |w(k)|, the size of one quantised step.
    quantised : bool
    M : int
    config : dict
        The resolved config, as JSON-compatible data.
    warnings : list of str
    """

    x: NDArray[np.float64]
    active: NDArray[np.bool_]
    u: NDArray[np.float64]
    sigma: NDArray[np.int64]
    w: float
    quantised: bool
    M: int
    config: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return int(self.active.shape[0])

    @property
    def x_leader(self) -> NDArray[np.float64]:
        return self.x[:, -1]

    @property
    def followers(self) -> NDArray[np.float64]:
        return self.x[:, :-1]

    def deviation(self) -> NDArray[np.float64]:
        """x_i(k) - x_L(k), shape (K+1, N)."""
        return self.followers - self.x_leader[:, None]

    def consensus_error(self) -> NDArray[np.float64]:
        """max_i |x_i(k) - x_L(k)| for k = 0..K (distance to eq. 26's consensus); followers
        with no data at a step (NaN, e.g. a lost module in a HIL run) are left out."""
        with warnings.catch_warnings():  # a step where nobody answered is NaN, as it should
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.asarray(np.nanmax(np.abs(self.deviation()), axis=1), dtype=np.float64)

    def rms_error(self) -> NDArray[np.float64]:
        """sqrt(mean_i (x_i(k) - x_L(k))^2) for k = 0..K."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.asarray(np.sqrt(np.nanmean(self.deviation() ** 2, axis=1)), dtype=np.float64)

    def default_tolerance(self) -> float:
        """:func:`~thmas_hil.results.metrics.default_tolerance` of this run."""
        return default_tolerance(self.quantised, self.w, float(self.x_leader[-1]))

    def settling_step(
        self, tolerance: float | None = None, error: NDArray[np.float64] | None = None
    ) -> int | None:
        """First k from which the consensus error (``error``, when already computed) stays
        within ``tolerance`` to the end."""
        tol = self.default_tolerance() if tolerance is None else tolerance
        err = self.consensus_error() if error is None else error
        outside = np.nonzero(err > tol)[0]
        return settling_after(int(outside[-1]) if outside.size else None, self.steps)

    def tail(self) -> slice:
        """The final window over which limit cycles are measured (:func:`tail_length`)."""
        n = tail_length(self.steps, self.M)
        return slice(self.steps + 1 - n, self.steps + 1)

    def limit_cycle_amplitude(self, error: NDArray[np.float64] | None = None) -> float:
        """max_i |x_i - x_L| over the final window (quantised runs hold about w)."""
        err = self.consensus_error() if error is None else error
        return float(np.max(err[self.tail()]))

    def duty(self) -> NDArray[np.float64]:
        """Fraction of the K steps each follower was active (NaN for a run of no steps)."""
        if not self.active.shape[0]:
            return np.full(self.active.shape[1], np.nan)
        return np.asarray(self.active.mean(axis=0), dtype=np.float64)

    def activations(self) -> NDArray[np.int64]:
        """How often each follower entered the active set."""
        a = self.active.astype(np.int8)
        rises = np.diff(a, axis=0, prepend=np.zeros((1, a.shape[1]), dtype=np.int8)) > 0
        return np.asarray(rises.sum(axis=0), dtype=np.int64)

    def switch_band(self) -> float:
        """:func:`~thmas_hil.results.metrics.switch_band` of this run."""
        return switch_band(float(np.max(np.abs(self.x_leader))))

    def switches(self) -> NDArray[np.int64]:
        """Switching events per follower.

        Quantised: changes of the applied insertion state n_i in {-1, 0, 1} between
        consecutive steps (inserted / bypassed / reversed). Continuous: reversals of the
        applied input's direction, counting only steps that move the state by more than
        :meth:`switch_band` (a sign change of rounding noise is no event).
        """
        if self.quantised:
            return np.asarray((np.diff(self.u, axis=0) != 0).sum(axis=0), dtype=np.int64)
        s = np.sign(self.u) * (np.abs(self.u) * self.w > self.switch_band())
        out = np.zeros(s.shape[1], dtype=np.int64)
        for i in range(s.shape[1]):
            d = s[:, i][s[:, i] != 0]
            out[i] = int(np.count_nonzero(np.diff(d)))
        return out

    def metrics(self, tolerance: float | None = None) -> RunMetrics:
        """The run's metrics: the numpy reference of what the compiled kernel takes on the fly
        (NaN-aware, for HIL runs)."""
        err = self.consensus_error()
        rms = self.rms_error()
        tol = self.default_tolerance() if tolerance is None else tolerance
        with np.errstate(invalid="ignore"):
            tail = self.deviation()[self.tail()]
            tail_rms = float(np.sqrt(np.nanmean(tail**2))) if np.isfinite(tail).any() else np.nan
        return RunMetrics(
            steps=self.steps,
            tolerance=tol,
            settling_step=self.settling_step(tol, err),
            final_error=float(err[-1]),
            final_rms_error=float(rms[-1]),
            tail_max_error=self.limit_cycle_amplitude(err),
            tail_rms=tail_rms,
            active_steps=np.asarray(self.active.sum(axis=0), dtype=np.int64),
            activations=self.activations(),
            switches=self.switches(),
            error=err,
            rms=rms,
        )

    def summary(self, tolerance: float | None = None) -> dict[str, float | int | None]:
        """The headline figures of the run."""
        return self.metrics(tolerance).summary()

    def summary_table(self, tolerance: float | None = None) -> str:
        """The summary as an aligned two-column text table."""
        return self.metrics(tolerance).table(self.config)

    def save(self, file: BinaryIO | str | Path) -> Path | None:
        """Write ``x``, ``active``, ``u``, ``sigma`` and the resolved config (JSON) to .npz:
        to an open file (an output of :mod:`thmas_hil.transport.files`), or to a path, which
        is replaced (``.npz`` added when missing); returns the path written, if it is one."""
        if not isinstance(file, str | Path):
            self._save(file)
            return None
        p = Path(file)
        p = p if p.suffix == ".npz" else p.with_name(p.name + ".npz")
        with new_file(p, force=True, what="trajectory") as out:
            self._save(out.file)
        return p

    def _save(self, file: BinaryIO) -> None:
        meta = {
            "w": self.w,
            "quantised": self.quantised,
            "M": self.M,
            "config": self.config,
            "warnings": self.warnings,
        }
        np.savez_compressed(
            file,
            x=self.x,
            active=self.active,
            u=self.u,
            sigma=self.sigma,
            meta=np.array(json.dumps(meta)),
        )

    @classmethod
    def load(cls, path: str | Path) -> "Trajectory":
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            return cls(
                x=z["x"],
                active=z["active"],
                u=z["u"],
                sigma=z["sigma"],
                w=meta["w"],
                quantised=meta["quantised"],
                M=meta["M"],
                config=meta["config"],
                warnings=meta["warnings"],
            )
