"""Theorem 1: with k_fb inside eq. (33) and a constant leader (Assumption 1), every follower
converges to x_L under the paper's switching algorithm and under ``rotating`` (both make the
union of the graphs over a cycle span all followers from the leader, Lemma 2)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.conftest import small_system
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import resolve

STEPS = 6000

systems = st.integers(1, 10).flatmap(
    lambda n: st.tuples(
        st.just(n),
        st.integers(1, n),
        st.lists(st.floats(-100, 100), min_size=n, max_size=n),
        st.floats(-50, 50),
        st.floats(0.3, 0.95),
        st.floats(0.1, 5.0),
    )
)


def converged(
    sched: str, case: tuple[int, int, list[float], float, float, float]
) -> tuple[float, float, np.ndarray]:
    n, sigma, x0, x_leader, fraction, w = case
    topo_degree = 2 if sigma >= 2 else 1
    k_fb = fraction / (topo_degree * w)
    cfg = small_system(n, sigma, x0, x_leader, k_fb, w=w, M=STEPS, steps=STEPS, scheduler=sched)
    system = resolve(cfg)
    assert system.gain_check.holds
    traj = simulate(system)
    err = traj.consensus_error()
    return float(err[0]), float(err[-1]), err


@settings(max_examples=60)
@given(systems)
def test_paper_scheduler_reaches_the_leader(case: tuple) -> None:  # type: ignore[type-arg]
    e0, e_end, err = converged("paper", case)
    assert e_end <= 1e-6 * (1.0 + e0)
    assert np.all(np.diff(err) <= 1e-9 * (1.0 + e0))


@settings(max_examples=60)
@given(systems)
def test_rotating_scheduler_reaches_the_leader(case: tuple) -> None:  # type: ignore[type-arg]
    e0, e_end, _ = converged("rotating", case)
    assert e_end <= 1e-6 * (1.0 + e0)


@settings(max_examples=60)
@given(systems)
def test_sorted_scheduler_never_increases_the_error_and_converges(case: tuple) -> None:  # type: ignore[type-arg]
    """What holds for ``sorted``: P(k) is row-stochastic and non-negative for any active set,
    so max_i |x_i - x_L| never grows; and in every case tried it also converges."""
    e0, e_end, err = converged("sorted", case)
    assert np.all(np.diff(err) <= 1e-9 * (1.0 + e0))
    assert e_end <= 1e-6 * (1.0 + e0)
