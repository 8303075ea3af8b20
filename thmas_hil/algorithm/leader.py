"""The leader, written once: the higher layer's timing (eqs. 3-6) and the per-step sequence
that the simulator and the gateway share.

sigma(m) holds from step k = mM itself; the leader state follows x_L(k+1) = u_L(m) at k = mM
(q_L = 1) and x_L(0) = u_L(0), so a new reference is seen by the followers from step mM + 1.
Each step :meth:`Leader.step` applies the decision due at k = mM, clips sigma to the followers
available, picks the active set with the scheduler and says what the followers hear.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from thmas_hil.algorithm.schedulers import Scheduler


@dataclass(frozen=True)
class Decision:
    """What the higher layer's f(m) (eq. 1) decides for period m; ``None`` keeps the value."""

    sigma: int | None = None
    x_leader: float | None = None
    k_fb: float | None = None

    def then(self, later: "Decision") -> "Decision":
        """This decision with ``later``'s values on top (two decisions for one period)."""
        return Decision(
            sigma=later.sigma if later.sigma is not None else self.sigma,
            x_leader=later.x_leader if later.x_leader is not None else self.x_leader,
            k_fb=later.k_fb if later.k_fb is not None else self.k_fb,
        )


def leader_reference(v_c_sum_ref: float, n_followers: int) -> float:
    """x_L = v_C_sum_ref / N, eq. (29): the MMC arm's voltage reference per module."""
    return v_c_sum_ref / n_followers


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
        """Enter step k; ``decision`` is only taken at a boundary k = mM (eqs. 3-6)."""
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


class LeaderStep(NamedTuple):
    """One step of the leader: the context in force, sigma as scheduled (clipped to the
    followers available; 0 when none is) and the active set (0-based follower indices)."""

    k: int
    ctx: StepContext
    sigma: int
    active: NDArray[np.intp]
    #: x_L and k_fb as the followers hear them (float32 on a bus)
    x_leader_heard: float
    k_fb_heard: float

    @property
    def clipped(self) -> bool:
        return self.sigma < self.ctx.sigma


_NOBODY = np.empty(0, dtype=np.intp)


def _float32(v: float) -> float:
    return float(np.float32(v))


class Leader:
    """The leader's per-step sequence over a scheduler.

    Parameters
    ----------
    M : int
        Steps per higher-layer period.
    first : Decision
        The decisions of period 0 (sigma and x_L set).
    k_fb : float
        The initial feedback gain.
    scheduler : Scheduler
        Chooses the active set.
    float32 : bool
        Whether the followers hear x_L, k_fb and each other as float32 (the CAN frames).
    nan_heard : bool
        Whether ``heard`` may hold NaN (a follower never heard, on a bus); it counts as at x_L.
    """

    def __init__(
        self,
        M: int,
        first: Decision,
        k_fb: float,
        scheduler: Scheduler,
        *,
        float32: bool,
        nan_heard: bool = False,
    ) -> None:
        assert first.sigma is not None and first.x_leader is not None
        self.layer = LeaderLayer(M, first.sigma, first.x_leader, k_fb)
        self.scheduler = scheduler
        self.M = M
        self.hear = _float32 if float32 else float
        self.nan_heard = nan_heard
        n = scheduler.n_followers
        self._available: tuple[int, ...] = tuple(range(n))
        self._x = np.empty(n + 1)
        self._heard_ctx: tuple[StepContext, float, float] | None = None

    @property
    def available(self) -> tuple[int, ...]:
        return self._available

    def set_available(self, followers: Sequence[int]) -> None:
        """Schedule over these followers (0-based) from now on; none: schedule nobody."""
        av = tuple(sorted(followers))
        if av != self._available:
            self._available = av
            if av:
                self.scheduler.set_available(av)

    def step(self, k: int, decision: Decision | None, heard: NDArray[np.float64]) -> LeaderStep:
        """Step k: the decision due at k = mM (else ``None``), then the active set chosen from
        ``heard`` (the followers' states as heard; NaN, never heard, counts as at x_L)."""
        ctx = self.layer.begin_step(k, decision)
        cached = self._heard_ctx
        if cached is None or cached[0] is not ctx:  # the context is one object until it changes
            cached = self._heard_ctx = (ctx, self.hear(ctx.x_leader), self.hear(ctx.k_fb))
        xl = cached[1]
        sigma = min(ctx.sigma, len(self._available))
        if sigma == 0:
            active = _NOBODY
        else:
            x = self._x
            if self.scheduler.state_dependent:
                x[:-1] = heard
                x[-1] = xl
                if self.nan_heard:
                    np.nan_to_num(x, copy=False, nan=xl)
            active = self.scheduler.next(sigma, x)
        return LeaderStep(k, ctx, sigma, active, xl, cached[2])

    def final(self, k: int) -> StepContext:
        """The context after the last step (x_L(K) for the trajectory's last row)."""
        return self.layer.begin_step(k)
