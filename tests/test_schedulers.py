"""The paper's switching algorithm and the two other schedulers."""

import itertools
from math import ceil, comb

import numpy as np
import pytest

from thmas_hil.algorithm.combinations import unrank
from thmas_hil.algorithm.schedulers import (
    PaperScheduler,
    RotatingScheduler,
    SortedScheduler,
    scheduler,
)
from thmas_hil.errors import ConfigError, SchedulerError

X = np.zeros(9)


def walk(s: PaperScheduler | RotatingScheduler, sigma: int, steps: int) -> list[tuple[int, ...]]:
    return [tuple(int(i) for i in s.next(sigma, X)) for _ in range(steps)]


@pytest.mark.parametrize(("n", "sigma"), [(3, 2), (5, 2), (6, 3), (8, 1), (8, 8)])
def test_paper_cycle_is_phi_in_lexicographic_order_and_repeats(n: int, sigma: int) -> None:
    s = PaperScheduler(n)
    p = comb(n, sigma)
    assert s.period(sigma) == p
    sets = walk(s, sigma, 2 * p)
    assert sets[:p] == list(itertools.combinations(range(n), sigma))
    assert sets[p:] == sets[:p]


def test_paper_restarts_at_first_set_when_sigma_changes() -> None:
    s = PaperScheduler(4)
    assert walk(s, 2, 3) == [(0, 1), (0, 2), (0, 3)]
    assert walk(s, 3, 2) == [(0, 1, 2), (0, 1, 3)]
    assert walk(s, 2, 1) == [(0, 1)]


def test_paper_runs_over_the_available_followers_only() -> None:
    s = PaperScheduler(5)
    walk(s, 2, 2)
    s.set_available([0, 2, 4])
    assert walk(s, 2, 4) == [(0, 2), (0, 4), (2, 4), (0, 2)]
    with pytest.raises(SchedulerError, match=r"sigma = 4 must be in 1\.\.3"):
        s.next(4, X)


def test_paper_index_and_jump_follow_unranking_at_n400() -> None:
    s = PaperScheduler(400)
    s.next(200, np.zeros(401))
    p = comb(400, 200)
    got = s.jump(p - 1)
    assert list(got) == unrank(p - 1, 400, 200)
    wrapped = s.next(200, np.zeros(401))
    assert list(wrapped) == list(range(200))
    assert s.index == 0
    s.next(200, np.zeros(401))
    assert s.index == 1


def test_rotating_covers_all_followers_in_ceil_n_over_sigma_steps() -> None:
    for n, sigma in [(7, 3), (8, 4), (5, 5), (6, 1)]:
        s = RotatingScheduler(n)
        steps = ceil(n / sigma)
        sets = walk(s, sigma, steps)
        assert all(len(a) == sigma for a in sets)
        assert set().union(*map(set, sets)) == set(range(n))
        assert s.period(sigma) == steps
    s = RotatingScheduler(7)
    assert walk(s, 3, 3) == [(0, 1, 2), (3, 4, 5), (0, 1, 6)]


def test_sorted_picks_the_followers_farthest_from_the_leader() -> None:
    s = SortedScheduler(4)
    x = np.array([10.0, 3.0, 9.5, 11.0, 10.0])
    assert list(s.next(2, x)) == [1, 3]
    x = np.array([10.0, 10.0, 10.0, 10.0, 10.0])
    assert list(s.next(2, x)) == [0, 1]


def test_unknown_scheduler_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="unknown scheduler 'best'"):
        scheduler("best", 3)
