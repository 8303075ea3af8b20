"""Lexicographic k-combinations without materialising them (the set Phi(m) of eq. 15).

Phi(m) holds p(m) = C(N, sigma) sets (eq. 18), which is about 1e119 for N = 400, sigma = 200,
so it is walked with an in-place successor (amortised O(1), worst case O(sigma)) and indexed by
ranking / unranking in the combinatorial number system.
"""

from collections.abc import Sequence
from math import comb

from thmas_hil.errors import SchedulerError


def count(n: int, sigma: int) -> int:
    """p(m) = N! / ((N - sigma)! sigma!), eq. (18)."""
    _check(n, sigma)
    return comb(n, sigma)


def readable_count(n: int) -> str:
    """A count as people read it: exact up to 10^6, else in scientific notation."""
    return str(n) if n < 10**6 else f"{n:.3e}".replace("e+", "e")


def first(n: int, sigma: int) -> list[int]:
    """The first set of Phi(m) in lexicographic order: (0, 1, ..., sigma - 1)."""
    _check(n, sigma)
    return list(range(sigma))


def advance(c: list[int], n: int) -> int:
    """Replace ``c`` in place by its lexicographic successor among the sigma-subsets of 0..n-1.

    This is the step i(k) = i(k-1) + 1 of eq. (22). After the last set it wraps to the first
    one (i(k) = 0).

    Returns
    -------
    int
        The first position of ``c`` that changed (0 when it wrapped).
    """
    sigma = len(c)
    i = sigma - 1
    while i >= 0 and c[i] == n - sigma + i:
        i -= 1
    if i < 0:
        c[:] = range(sigma)
        return 0
    c[i] += 1
    for j in range(i + 1, sigma):
        c[j] = c[j - 1] + 1
    return i


def unrank(rank: int, n: int, sigma: int) -> list[int]:
    """The set with index ``rank`` in Phi(m) (0-based, lexicographic), in O(n) big-int steps."""
    total = count(n, sigma)
    if not 0 <= rank < total:
        raise SchedulerError(f"rank {rank} outside 0..{total - 1} for C({n}, {sigma})")
    out: list[int] = []
    x = 0
    for pos in range(sigma):
        while True:
            with_x = comb(n - 1 - x, sigma - 1 - pos)
            if rank < with_x:
                break
            rank -= with_x
            x += 1
        out.append(x)
        x += 1
    return out


def rank_of(c: Sequence[int], n: int) -> int:
    """Inverse of :func:`unrank`: the index i(k) of the set ``c`` in Phi(m)."""
    sigma = len(c)
    r = 0
    prev = -1
    for pos, x in enumerate(c):
        for y in range(prev + 1, x):
            r += comb(n - 1 - y, sigma - 1 - pos)
        prev = x
    return r


def _check(n: int, sigma: int) -> None:
    if not 1 <= sigma <= n:
        raise SchedulerError(f"sigma = {sigma} must be in 1..{n} (eq. 6: 1 <= sum q_i <= N)")
