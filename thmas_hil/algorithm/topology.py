"""Communication graph of one active set (the edges E'_i of each graph in Phi(m), Sec. 3.1).

For an active set s_0 < s_1 < ... < s_(sigma-1) and the leader L (index N, the paper's N+1),
``a_ij = 1`` means follower i hears agent j. This module is the one place that says who hears
whom; it gives the same answer two ways:

* :meth:`Topology.in_neighbours`, the per-node list a firmware board needs (scalar, any set);
* :meth:`Topology.columns`, what every active follower hears at once, as the columns that
  :func:`thmas_hil.algorithm.follower.follower_input` sums (eq. 23) in the same order.
"""

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from thmas_hil.errors import ConfigError

FloatArray = NDArray[np.float64]


class Topology(ABC):
    """One wiring rule for the active followers and the leader."""

    name: ClassVar[str]

    @abstractmethod
    def in_neighbours(
        self, active: Sequence[int] | NDArray[np.intp], leader: int
    ) -> list[list[int]]:
        """For each position of ``active`` (sorted), the agents it hears, in summation order."""

    @abstractmethod
    def columns(self, heard: FloatArray, x_leader: float | FloatArray) -> list[FloatArray]:
        """What the active followers hear, column c = each one's c-th in-neighbour in
        :meth:`in_neighbours` order (see :mod:`thmas_hil.algorithm.follower`).

        ``heard`` are the active followers' states as their neighbours receive them (equal
        to the states in simulation, rounded to the frame's float32 on a bus); a batch of B
        scenarios sharing the active set, shape (sigma, B) with ``x_leader`` of shape (B,),
        works as well.
        """

    def heard_by(self, active: Sequence[int], pos: int, leader: int) -> list[int]:
        """The in-neighbours of position ``pos`` alone (what one board needs each step)."""
        return self.in_neighbours(active, leader)[pos]

    def max_degree(self, sigma: int) -> int:
        """max_i d_i of the graph with ``sigma`` active followers (Theorem 1, eq. 33)."""
        return max(len(n) for n in self.in_neighbours(range(sigma), sigma))


class Ring(Topology):
    """The paper's ring: L -> s_0 -> s_1 -> ... -> s_last -> s_0 (Fig. 4)."""

    name = "ring"

    def in_neighbours(
        self, active: Sequence[int] | NDArray[np.intp], leader: int
    ) -> list[list[int]]:
        s = list(active)
        out = [[leader] + ([s[-1]] if len(s) >= 2 else [])]
        out += [[s[j - 1]] for j in range(1, len(s))]
        return out

    def heard_by(self, active: Sequence[int], pos: int, leader: int) -> list[int]:
        if pos == 0:
            return [leader, active[-1]] if len(active) >= 2 else [leader]
        return [active[pos - 1]]

    def columns(self, heard: FloatArray, x_leader: float | FloatArray) -> list[FloatArray]:
        first = np.concatenate((np.asarray(x_leader, dtype=np.float64)[None], heard[:-1]))
        return [first, heard[-1:]] if heard.shape[0] >= 2 else [first]


class BidirectionalRing(Topology):
    """Each active follower hears both ring neighbours; the leader feeds s_0."""

    name = "bidirectional-ring"

    def in_neighbours(
        self, active: Sequence[int] | NDArray[np.intp], leader: int
    ) -> list[list[int]]:
        s = list(active)
        n = len(s)
        if n == 1:
            return [[leader]]
        if n == 2:
            return [[leader, s[1]], [s[0]]]
        out = [[leader, s[1], s[-1]]]
        out += [[s[j - 1], s[(j + 1) % n]] for j in range(1, n)]
        return out

    def columns(self, heard: FloatArray, x_leader: float | FloatArray) -> list[FloatArray]:
        n = heard.shape[0]
        first = np.concatenate((np.asarray(x_leader, dtype=np.float64)[None], heard[:-1]))
        if n == 1:
            return [first]
        if n == 2:
            return [first, heard[1:]]
        return [first, np.roll(heard, -1, axis=0), heard[-1:]]


class Star(Topology):
    """The leader feeds every active follower; followers do not hear each other."""

    name = "star"

    def in_neighbours(
        self, active: Sequence[int] | NDArray[np.intp], leader: int
    ) -> list[list[int]]:
        return [[leader] for _ in active]

    def columns(self, heard: FloatArray, x_leader: float | FloatArray) -> list[FloatArray]:
        return [np.asarray(x_leader, dtype=np.float64)]


TOPOLOGIES: dict[str, type[Topology]] = {t.name: t for t in (Ring, BidirectionalRing, Star)}


def topology(name: str) -> Topology:
    """The topology called ``name`` (``ring``, ``bidirectional-ring`` or ``star``)."""
    try:
        return TOPOLOGIES[name]()
    except KeyError:
        raise ConfigError(
            f"unknown topology {name!r}; expected one of {sorted(TOPOLOGIES)}"
        ) from None


def laplacian(
    active: Sequence[int] | NDArray[np.intp], n_followers: int, topo: Topology
) -> NDArray[np.float64]:
    """Dense L(k) = D(k) - A(k) of eq. (1) for one active set, (N+1) x (N+1), leader last.

    The reference implementation the vectorised path is tested against; O(N^2) memory.
    """
    size = n_followers + 1
    heard = topo.in_neighbours(active, n_followers)
    rows = np.repeat(np.asarray(active, dtype=np.intp), [len(h) for h in heard])
    a = np.zeros((size, size))
    a[rows, np.concatenate(heard)] = 1.0
    lap = -a
    lap[np.diag_indices(size)] = a.sum(axis=1)
    return lap
