"""The closed loop's matrix form (eq. 25) and Theorem 1's gain bound (eq. 33); the follower's
law itself (eqs. 23, 30) is :mod:`thmas_hil.algorithm.follower`."""

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from thmas_hil.algorithm.topology import Topology
from thmas_hil.errors import GainBoundError


def transition_matrix(lap: NDArray[np.float64], w: float, k_fb: float) -> NDArray[np.float64]:
    """P(k) = I - w k_fb L(k), eq. (25): the closed loop x(k+1) = P(k) x(k) (eq. 24)."""
    return np.eye(lap.shape[0]) - w * k_fb * lap


@dataclass(frozen=True)
class GainCheck:
    """Outcome of Theorem 1's check over every sigma a run uses."""

    k_fb: float
    w_max: float
    max_degree: int
    bound: float
    sigma_worst: int

    @property
    def holds(self) -> bool:
        """0 < k_fb < 1 / (max_i d_i * w), eq. (33)."""
        return 0.0 < self.k_fb < self.bound

    def message(self) -> str:
        return (
            f"k_fb = {self.k_fb:g} is outside Theorem 1's bound 0 < k_fb < 1/(max d_i * w) = "
            f"1/({self.max_degree} * {self.w_max:g}) = {self.bound:g} "
            f"(max d_i = {self.max_degree} at sigma = {self.sigma_worst})"
        )


def check_gain(k_fb: float, w_max: float, topo: Topology, sigmas: Iterable[int]) -> GainCheck:
    """Theorem 1's condition for the topology actually used, at every sigma of the run."""
    worst = max(sorted(sigmas), key=topo.max_degree)
    d = topo.max_degree(worst)
    return GainCheck(
        k_fb=k_fb, w_max=w_max, max_degree=d, bound=1.0 / (d * w_max), sigma_worst=worst
    )


def require_gain(check: GainCheck, *, allow_violation: bool) -> str | None:
    """Refuse a gain outside Theorem 1, or return the loud warning when the user allowed it."""
    if check.holds:
        return None
    if not allow_violation:
        raise GainBoundError(
            check.message() + "; set control.allow_unstable_gain: true to run it anyway",
            bound=check.bound,
        )
    return "WARNING: " + check.message() + " (allowed by control.allow_unstable_gain)"
