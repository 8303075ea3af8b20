"""The higher layer's timing: leader dynamics (eqs. 3-5) and sigma(m) (eq. 6).

sigma(m) holds from step k = mM itself; the leader state follows x_L(k+1) = u_L(m) at k = mM
(q_L = 1) and x_L(0) = u_L(0), so a new reference is seen by the followers from step mM + 1.
The simulator and the gateway both step this one object.
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class Decision:
    """What the higher layer's f(m) (eq. 1) decides for period m; ``None`` keeps the value."""

    sigma: int | None = None
    x_leader: float | None = None
    k_fb: float | None = None


@dataclass(frozen=True)
class StepContext:
    """What the lower layer works with at a step (the same object until something changes)."""

    sigma: int
    x_leader: float
    k_fb: float


class LeaderLayer:
    """Holds sigma(m), x_L(k) and k_fb and applies decisions with the paper's timing."""

    def __init__(self, M: int, sigma: int, x_leader: float, k_fb: float) -> None:
        self.M = M
        self._sigma = sigma
        self._x_leader = x_leader
        self._k_fb = k_fb
        self._next_x_leader: float | None = None
        self._ctx = StepContext(sigma, x_leader, k_fb)

    def begin_step(self, k: int, decision: Decision | None = None) -> StepContext:
        """Enter step k; ``decision`` is only taken at a boundary k = mM (else ignored: the
        caller queues it). Gains change with sigma, at k = mM."""
        changed = self._next_x_leader is not None or decision is not None
        if self._next_x_leader is not None:
            self._x_leader = self._next_x_leader
            self._next_x_leader = None
        if decision is not None and k % self.M == 0:
            if decision.sigma is not None:
                self._sigma = decision.sigma
            if decision.k_fb is not None:
                self._k_fb = decision.k_fb
            if decision.x_leader is not None:
                if k == 0:
                    self._x_leader = decision.x_leader
                else:
                    self._next_x_leader = decision.x_leader
        if changed:
            self._ctx = StepContext(self._sigma, self._x_leader, self._k_fb)
        return self._ctx

    @property
    def sigma(self) -> int:
        """sigma(m) in force."""
        return self._sigma

    @property
    def k_fb(self) -> float:
        return self._k_fb
