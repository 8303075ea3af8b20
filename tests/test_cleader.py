"""The leader in C equals the Python leader bit for bit: every scheduler, float32 and float64
hearing, decisions (sigma, x_L, k_fb, each or none) at and off period boundaries, followers
lost and back (none left included), states never heard (NaN)."""

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from thmas_hil.algorithm.cleader import MAX, CLeader
from thmas_hil.algorithm.leader import Decision, Leader
from thmas_hil.algorithm.schedulers import scheduler
from thmas_hil.errors import ConfigError, SchedulerError

_value = st.floats(-1e3, 1e3, allow_nan=False)


@st.composite
def _decisions(draw: st.DrawFn, n: int) -> Decision | None:
    if draw(st.booleans()):
        return None
    return Decision(
        sigma=draw(st.none() | st.integers(0, n)),
        x_leader=draw(st.none() | _value),
        k_fb=draw(st.none() | st.floats(1e-5, 1.0)),
    )


@st.composite
def _runs(draw: st.DrawFn) -> dict[str, Any]:
    n = draw(st.one_of(st.integers(1, 14), st.just(MAX)))
    steps = draw(st.integers(1, 60))
    return {
        "n": n,
        "M": draw(st.integers(1, 9)),
        "scheduler": draw(st.sampled_from(["paper", "rotating", "sorted"])),
        "float32": draw(st.booleans()),
        "first": Decision(sigma=draw(st.integers(1, n)), x_leader=draw(_value)),
        "k_fb": draw(st.floats(1e-5, 1.0)),
        "decisions": draw(st.lists(_decisions(n), min_size=steps, max_size=steps)),
        "available": draw(
            st.lists(st.none() | st.sets(st.integers(0, n - 1)), min_size=steps, max_size=steps)
        ),
        "seed": draw(st.integers(0, 2**32 - 1)),
    }


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(run=_runs())
def test_the_c_leader_steps_as_the_python_leader(run: dict[str, Any]) -> None:
    n, M, name = run["n"], run["M"], run["scheduler"]
    ref = Leader(M, run["first"], run["k_fb"], scheduler(name, n), float32=run["float32"],
                 nan_heard=True)  # fmt: skip
    fast = CLeader(M, run["first"], run["k_fb"], name, n, float32=run["float32"])
    rng = np.random.default_rng(run["seed"])
    for k, (decision, available) in enumerate(zip(run["decisions"], run["available"],
                                                  strict=True)):  # fmt: skip
        if available is not None:
            ref.set_available(sorted(available))
            fast.set_available(sorted(available))
        assert fast.available == ref.available
        heard = rng.normal(0.0, 100.0, n)
        heard[rng.random(n) < 0.2] = np.nan  # never heard
        if run["float32"]:
            heard = heard.astype(np.float32).astype(np.float64)
        want, got = ref.step(k, decision, heard), fast.step(k, decision, heard)
        assert got.ctx == want.ctx, k
        assert (got.sigma, got.x_leader_heard, got.k_fb_heard) == (
            want.sigma, want.x_leader_heard, want.k_fb_heard
        ), k  # fmt: skip
        assert got.active.tolist() == want.active.tolist(), k
        assert (fast.layer.sigma, fast.layer.k_fb) == (ref.layer.sigma, ref.layer.k_fb)
    steps = len(run["decisions"])
    assert fast.final(steps) == ref.final(steps)


def test_the_c_leader_walks_phi_over_the_followers_available() -> None:
    leader = CLeader(4, Decision(sigma=2, x_leader=1.0), 0.1, "paper", 5, float32=True)
    leader.set_available([0, 2, 4])
    zero = np.zeros(5)
    assert [leader.step(k, None, zero).active.tolist() for k in range(4)] == [
        [0, 2], [0, 4], [2, 4], [0, 2]
    ]  # fmt: skip
    leader.set_available([])
    assert leader.step(4, None, zero).active.tolist() == []


def test_the_c_leader_refuses_followers_it_does_not_have() -> None:
    leader = CLeader(4, Decision(sigma=2, x_leader=1.0), 0.1, "paper", 5, float32=True)
    for bad in ([5], [-1], [0, 1, 2, 3, 4, 5]):
        with pytest.raises(SchedulerError, match=r"not all of 0\.\.4"):
            leader.set_available(bad)
        assert leader.available == (0, 1, 2, 3, 4)
    zero = np.zeros(5)
    assert leader.step(0, None, zero).active.tolist() == [0, 1]


def test_the_c_leader_refuses_more_followers_than_a_network_has() -> None:
    with pytest.raises(ConfigError, match=r"1\.\.127"):
        CLeader(4, Decision(sigma=2, x_leader=1.0), 0.1, "paper", MAX + 1, float32=True)
