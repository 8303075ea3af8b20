"""The follower's law, written once: eq. (23)'s consensus input and eq. (30)'s quantiser.

Every place that computes what a follower applies calls :func:`follower_input`: the vectorised
simulator (all sigma active followers at once), the dense reference (after its matrix form of
the sum), the emulated board (one follower alone) and, through the differential tests, the C
firmware that mirrors it.

What a follower hears is given as *columns* (built by the topology, which owns the wiring):
column c holds, for each follower, the state of its c-th in-neighbour, in summation order, and
covers the first ``len(column)`` followers (followers with more in-neighbours come first). The
first column may be a scalar or anything that broadcasts against ``own`` (the leader alone).
Followers are on the first axis, so a batch of scenarios sharing the active set, shape
(sigma, B), works too.
"""

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def disagreement(own: FloatArray, heard: Sequence[ArrayLike]) -> FloatArray:
    """sum_j a_ij (x_j(k) - x_i(k)) of eq. (23) for every follower, adding the in-neighbours in
    the order of ``heard`` (so a board and the simulator round alike, bit for bit)."""
    d = np.subtract(heard[0], own)
    for column in heard[1:]:
        col = np.asarray(column)
        n = col.shape[0]
        d[:n] += col - own[:n]
    return d


def quantise(u: ArrayLike) -> FloatArray:
    """n_i = sign(u_i) in {-1, 0, 1}, eq. (30) (full-bridge submodule insertion)."""
    return np.sign(u)


def follower_input(
    own: FloatArray, heard: Sequence[ArrayLike], k_fb: float, quantised: bool
) -> FloatArray:
    """The input each follower applies: u_i = -k_fb sum_j a_ij (x_i - x_j) (eq. 23), or
    n_i = sign(u_i) (eq. 30) when ``quantised``."""
    u = disagreement(own, heard)
    u *= k_fb
    return quantise(u) if quantised else u
