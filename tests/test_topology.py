"""Topologies and the follower law: what the active followers hear, summed by eq. (23) for all of
them at once, equals the dense Laplacian (eq. 1) and one board's own sum, bit for bit."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from thmas_hil.algorithm.consensus import transition_matrix
from thmas_hil.algorithm.follower import disagreement, follower_input, quantise
from thmas_hil.algorithm.topology import TOPOLOGIES, laplacian, topology

subsets = st.integers(1, 12).flatmap(
    lambda n: st.tuples(st.just(n), st.sets(st.integers(0, n - 1), min_size=1).map(sorted))
)


@pytest.mark.parametrize("name", sorted(TOPOLOGIES))
@given(ns=subsets, seed=st.integers(0, 2**32 - 1))
def test_vectorised_rows_equal_dense_laplacian_and_scalar_protocol(
    name: str, ns: tuple[int, list[int]], seed: int
) -> None:
    n, active = ns
    topo = topology(name)
    x = np.random.default_rng(seed).normal(size=n + 1)
    a = np.array(active)
    fast = disagreement(x[a], topo.columns(x[a], float(x[n])))
    dense = laplacian(active, n, topo) @ x
    np.testing.assert_allclose(fast, -dense[a], atol=1e-12)
    assert np.all(dense[np.setdiff1d(np.arange(n + 1), a)] == 0)
    together = follower_input(x[a], topo.columns(x[a], float(x[n])), 0.5, False)
    for pos, heard in enumerate(topo.in_neighbours(active, n)):
        alone = follower_input(np.array([x[a[pos]]]), [[x[j]] for j in heard], 0.5, False)
        assert alone[0] == together[pos]


def test_ring_is_the_papers_ring_with_the_leader_feeding_the_first() -> None:
    ring = topology("ring")
    assert ring.in_neighbours([1, 4, 6], 9) == [[9, 6], [1], [4]]
    assert ring.in_neighbours([3], 9) == [[9]]
    assert [ring.max_degree(s) for s in (1, 2, 5)] == [1, 2, 2]
    bi = topology("bidirectional-ring")
    assert bi.in_neighbours([1, 4, 6], 9) == [[9, 4, 6], [1, 6], [4, 1]]
    assert [bi.max_degree(s) for s in (1, 2, 3, 6)] == [1, 2, 3, 3]
    assert topology("star").max_degree(7) == 1


def test_closed_loop_matrix_is_row_stochastic_inside_the_bound() -> None:
    topo = topology("ring")
    lap = laplacian([0, 2, 3], 4, topo)
    w, k_fb = 2.0, 0.9 / (2 * topo.max_degree(3))
    p = transition_matrix(lap, w, k_fb)
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    assert np.all(p >= 0) and np.all(np.diag(p) > 0)
    np.testing.assert_array_equal(p[-1], np.eye(5)[-1])


def test_quantiser_is_sign() -> None:
    assert quantise([-3.0, -1e-300, 0.0, 2e-9]).tolist() == [-1, -1, 0, 1]
    assert follower_input(np.array([1.0]), [[0.5]], 0.2, True).tolist() == [-1.0]


@pytest.mark.parametrize("name", sorted(TOPOLOGIES))
def test_the_law_works_on_a_batch_of_scenarios(name: str) -> None:
    topo = topology(name)
    rng = np.random.default_rng(3)
    own = rng.normal(size=(4, 5))
    leader = rng.normal(size=5)
    batch = disagreement(own, topo.columns(own, leader))
    for b in range(5):
        one = disagreement(own[:, b], topo.columns(own[:, b], leader[b]))
        np.testing.assert_array_equal(batch[:, b], one)


@pytest.mark.parametrize("name", sorted(TOPOLOGIES))
@given(ns=subsets)
def test_heard_by_is_one_row_of_in_neighbours(name: str, ns: tuple[int, list[int]]) -> None:
    n, active = ns
    topo = topology(name)
    rows = topo.in_neighbours(active, n)
    assert [topo.heard_by(active, pos, n) for pos in range(len(active))] == rows
