"""Schedulers: which sigma(m) followers are active at step k.

* :class:`PaperScheduler`, the paper's switching algorithm (eqs. 15-22): Phi(m) is every set of
  sigma(m) followers out of the available ones, in lexicographic order of follower index, one
  set per step, i(k) wrapping after p(m) = C(N_available, sigma) (eq. 22), restarting at the
  first set when sigma changes (eq. 21). Phi(m) is never materialised.
* :class:`RotatingScheduler`: windows of sigma consecutive followers covering all of them in
  ceil(N / sigma) steps.
* :class:`SortedScheduler`: the MMC practice, the sigma followers farthest from the leader.

All return the active set as a sorted array of follower indices; the array may be reused by
the next call, so a caller that keeps it must copy it.
"""

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from thmas_hil.algorithm import combinations
from thmas_hil.errors import ConfigError, SchedulerError

IndexArray = NDArray[np.intp]


class Scheduler(ABC):
    """Chooses the active set of each step over the available followers."""

    name: ClassVar[str]
    #: Whether the choice depends on the states (then Phi's union argument does not apply).
    state_dependent: ClassVar[bool] = False

    def __init__(self, n_followers: int) -> None:
        self.n_followers = n_followers
        self._available = np.arange(n_followers, dtype=np.intp)
        self._sigma = 0

    @property
    def available(self) -> IndexArray:
        return self._available

    def set_available(self, available: Sequence[int]) -> None:
        """Run over these followers from now on (e.g. after a module is lost); restarts."""
        av = np.array(sorted(set(available)), dtype=np.intp)
        if av.size == 0:
            raise SchedulerError("no follower is available")
        self._available = av
        self._sigma = 0

    def next(self, sigma: int, x: NDArray[np.float64]) -> IndexArray:
        """The active set of this step; ``x`` is the (N+1,) state vector, leader last."""
        if not 1 <= sigma <= self._available.size:
            raise SchedulerError(
                f"sigma = {sigma} must be in 1..{self._available.size} (available followers)"
            )
        if sigma != self._sigma:
            self._sigma = sigma
            return self._restart(sigma, x)
        return self._advance(sigma, x)

    @abstractmethod
    def _restart(self, sigma: int, x: NDArray[np.float64]) -> IndexArray:
        """First set after a change of sigma or of the available followers."""

    @abstractmethod
    def _advance(self, sigma: int, x: NDArray[np.float64]) -> IndexArray:
        """Next set with the same sigma."""

    def period(self, sigma: int) -> int:
        """Steps for one traversal of the schedule (p(m) for the paper's algorithm)."""
        return -(-self._available.size // sigma)


class PaperScheduler(Scheduler):
    """The paper's switching algorithm over Phi(m), eqs. (15)-(22)."""

    name = "paper"

    def __init__(self, n_followers: int) -> None:
        super().__init__(n_followers)
        self._comb: list[int] = []
        self._active = np.empty(0, dtype=np.intp)

    @staticmethod
    def traversal_warnings(n: int, m_steps: int, sigmas: set[int]) -> list[str]:
        """Remark 2: this scheduler should traverse Phi(m), p(m) = C(N, sigma) sets (eq. 18),
        several times in a period of M steps; a warning for each sigma where it does not once."""
        out = []
        for s in sorted(sigmas):
            p = combinations.count(n, s)
            if p > m_steps:
                out.append(
                    f"p(m) = C({n}, {s}) = {combinations.readable_count(p)} > M = {m_steps}: "
                    "Phi(m) is not traversed even once per supervisor period (Remark 2 asks "
                    "for several); consider control.scheduler: rotating or sorted"
                )
        return out

    def _restart(self, sigma: int, x: NDArray[np.float64]) -> IndexArray:
        self._comb = combinations.first(self._available.size, sigma)
        self._active = self._available[:sigma].copy()
        return self._active

    def _advance(self, sigma: int, x: NDArray[np.float64]) -> IndexArray:
        c = self._comb
        i = combinations.advance(c, self._available.size)
        if i == len(c) - 1:
            self._active[i] = self._available[c[i]]
        else:
            self._active[i:] = self._available[c[i:]]
        return self._active

    def jump(self, index: int) -> IndexArray:
        """Continue from the set with index i(k) = ``index`` of Phi(m) (unranking)."""
        self._comb = combinations.unrank(index, self._available.size, self._sigma)
        self._active = self._available[self._comb].copy()
        return self._active

    @property
    def index(self) -> int:
        """i(k) of eq. (22) for the last set returned."""
        return combinations.rank_of(self._comb, self._available.size)

    def period(self, sigma: int) -> int:
        return combinations.count(self._available.size, sigma)


class RotatingScheduler(Scheduler):
    """Windows of sigma consecutive available followers (cyclic), advancing by sigma."""

    name = "rotating"

    def __init__(self, n_followers: int) -> None:
        super().__init__(n_followers)
        self._start = 0
        self._offsets = np.empty(0, dtype=np.intp)

    def _restart(self, sigma: int, x: NDArray[np.float64]) -> IndexArray:
        self._start = 0
        self._offsets = np.arange(sigma, dtype=np.intp)
        return self._window()

    def _advance(self, sigma: int, x: NDArray[np.float64]) -> IndexArray:
        self._start = (self._start + sigma) % self._available.size
        return self._window()

    def _window(self) -> IndexArray:
        pos = np.sort((self._start + self._offsets) % self._available.size)
        return self._available[pos]


class SortedScheduler(Scheduler):
    """Each step the sigma available followers farthest from the leader (ties: lower index)."""

    name = "sorted"
    state_dependent = True

    def _restart(self, sigma: int, x: NDArray[np.float64]) -> IndexArray:
        return self._advance(sigma, x)

    def _advance(self, sigma: int, x: NDArray[np.float64]) -> IndexArray:
        err = np.abs(x[self._available] - x[-1])
        order = np.argsort(-err, kind="stable")[:sigma]
        return self._available[np.sort(order)]


SCHEDULERS: dict[str, type[Scheduler]] = {
    s.name: s for s in (PaperScheduler, RotatingScheduler, SortedScheduler)
}


def scheduler(name: str, n_followers: int) -> Scheduler:
    """The scheduler called ``name`` (``paper``, ``rotating`` or ``sorted``)."""
    try:
        cls = SCHEDULERS[name]
    except KeyError:
        raise ConfigError(
            f"unknown scheduler {name!r}; expected one of {sorted(SCHEDULERS)}"
        ) from None
    return cls(n_followers)
