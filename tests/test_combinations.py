"""Phi(m) without enumeration: successor, rank and unrank (eqs. 15-22)."""

import itertools
from math import comb

import pytest
from hypothesis import given
from hypothesis import strategies as st

from thmas_hil.algorithm import combinations
from thmas_hil.errors import SchedulerError


@pytest.mark.parametrize(("n", "sigma"), [(1, 1), (3, 2), (5, 1), (5, 5), (7, 3), (8, 4)])
def test_successor_walks_every_set_once_in_lexicographic_order(n: int, sigma: int) -> None:
    expected = [list(c) for c in itertools.combinations(range(n), sigma)]
    c = combinations.first(n, sigma)
    seen = [c.copy()]
    for _ in range(len(expected) - 1):
        combinations.advance(c, n)
        seen.append(c.copy())
    assert seen == expected
    assert combinations.count(n, sigma) == len(expected) == comb(n, sigma)
    assert combinations.advance(c, n) == 0
    assert c == expected[0]


@given(st.integers(1, 12).flatmap(lambda n: st.tuples(st.just(n), st.integers(1, n))), st.data())
def test_rank_and_unrank_are_inverse(ns: tuple[int, int], data: st.DataObject) -> None:
    n, sigma = ns
    r = data.draw(st.integers(0, comb(n, sigma) - 1))
    c = combinations.unrank(r, n, sigma)
    assert sorted(set(c)) == c and len(c) == sigma and c[0] >= 0 and c[-1] < n
    assert combinations.rank_of(c, n) == r
    nxt = c.copy()
    combinations.advance(nxt, n)
    assert combinations.rank_of(nxt, n) == (r + 1) % comb(n, sigma)


def test_n400_sigma200_unranks_and_steps_without_enumeration() -> None:
    n, sigma = 400, 200
    p = combinations.count(n, sigma)
    assert p > 10**118
    c = combinations.unrank(p - 2, n, sigma)
    changed = combinations.advance(c, n)
    assert c == list(range(n - sigma, n))
    assert 0 <= changed < sigma
    assert combinations.advance(c, n) == 0
    assert c == list(range(sigma))
    mid = combinations.unrank(p // 2, n, sigma)
    assert combinations.rank_of(mid, n) == p // 2


def test_sigma_outside_range_is_refused() -> None:
    with pytest.raises(SchedulerError, match=r"sigma = 0 must be in 1\.\.4"):
        combinations.first(4, 0)
    with pytest.raises(SchedulerError, match="rank 6 outside"):
        combinations.unrank(6, 4, 2)
