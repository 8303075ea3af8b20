"""The compiled closed loop equals the numpy reference bit for bit, on random systems: every
scheduler and topology, quantised and continuous, float64 and float32 hearing, MMC and
integrator plants, sigma / x_L / k_fb changing at period boundaries, N up to 512."""

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from thmas_hil import config
from thmas_hil.algorithm.topology import TOPOLOGIES
from thmas_hil.simulation.simulator import leader_context, measure, simulate
from thmas_hil.system import resolve


def _system(n: int, steps: int, m: int, seed: int, **choice: Any) -> config.Config:
    rng = np.random.default_rng(seed)
    plant: dict[str, Any] = {"kind": "integrator", "w": float(rng.uniform(0.001, 0.5))}
    if choice["mmc"]:
        plant = {"kind": "mmc", "C": 4.0e-3, "i_arm": 10.0, "i_ac": 40.0, "f_ac": 50.0,
                 "phase": float(rng.uniform(-180, 180))}  # fmt: skip
    profile: list[dict[str, Any]] = [
        {"m": 0, "sigma": int(rng.integers(1, n + 1)), "x_L": float(rng.uniform(50, 150))}
    ]
    for period in range(1, steps // m):
        if rng.random() < 0.5:
            profile.append({"m": period, "sigma": int(rng.integers(1, n + 1)),
                            "x_L": float(rng.uniform(50, 150)),
                            "k_fb": float(rng.uniform(1e-4, 1e-3))})  # fmt: skip
    return config.parse({
        "system": {"name": "kernel", "N": n, "Ts": 1.0e-5, "M": m, "steps": steps},
        "plant": plant,
        "control": {"k_fb": float(rng.uniform(1e-4, 1e-3)), "quantised": choice["quantised"],
                    "topology": choice["topology"], "scheduler": choice["scheduler"],
                    "allow_unstable_gain": True},
        "initial": {"x": [float(v) for v in rng.normal(100.0, 10.0, n)]},
        "supervisor": {"profile": profile},
    })  # fmt: skip


@settings(max_examples=80, suppress_health_check=list(HealthCheck))
@given(
    n=st.one_of(st.integers(1, 12), st.sampled_from([40, 41, 400, 512])),
    m=st.integers(1, 40),
    seed=st.integers(0, 2**31),
    scheduler=st.sampled_from(["paper", "rotating", "sorted"]),
    topology=st.sampled_from(sorted(TOPOLOGIES)),  # every one: a new topology is tested in C
    quantised=st.booleans(),
    mmc=st.booleans(),
    heard=st.sampled_from(["float64", "float32"]),
)
def test_compiled_kernel_equals_numpy_reference(
    n: int, m: int, seed: int, heard: str, **choice: Any
) -> None:
    steps = 60 if n >= 400 else 150
    system = resolve(_system(n, steps, m, seed, **choice))
    ref = simulate(system, heard=heard, kernel="numpy")  # type: ignore[arg-type]
    fast = simulate(system, heard=heard, kernel="compiled")  # type: ignore[arg-type]
    assert np.array_equal(ref.x, fast.x)
    assert np.array_equal(ref.active, fast.active)
    assert np.array_equal(ref.u, fast.u)
    assert np.array_equal(ref.sigma, fast.sigma)
    assert ref.summary() == fast.summary()
    # the metrics the kernel takes on the fly, with and without the trajectory kept, are the
    # numpy reference's on the kept trajectory (Trajectory.metrics)
    want = ref.metrics()
    for keep in (True, False):
        _, got = measure(system, keep_trajectory=keep, curves=True, heard=heard)  # type: ignore[arg-type]
        assert got.error is not None and got.rms is not None
        assert want.error is not None and want.rms is not None
        assert np.array_equal(got.error, want.error)  # a maximum: exact
        assert (got.settling_step, got.tail_max_error, got.final_error) == (
            want.settling_step, want.tail_max_error, want.final_error)  # fmt: skip
        for name in ("active_steps", "activations", "switches"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name
        # sums of squares in another order: equal to rounding
        np.testing.assert_allclose(got.rms, want.rms, rtol=1e-12, atol=1e-300)
        assert got.tail_rms == pytest.approx(want.tail_rms, rel=1e-12, abs=1e-300)


def test_leader_context_is_the_layers_step_by_step() -> None:
    """The per-step sigma, x_L, k_fb the kernel gets equal the leader layer asked every step
    (x_L moves one step after its boundary, eqs. 3-6)."""
    system = resolve(_system(6, 95, 7, 3, mmc=False, quantised=True, topology="ring",
                             scheduler="paper"))  # fmt: skip
    sigma, xl, kfb, final = leader_context(system, float32=False)
    layer = system.leader(float32=False).layer
    for k in range(system.steps):
        ctx = layer.begin_step(k, system.decisions.get(k // 7) if k % 7 == 0 else None)
        assert (sigma[k], xl[k], kfb[k]) == (ctx.sigma, ctx.x_leader, ctx.k_fb), k
    assert final[0] == layer.begin_step(system.steps).x_leader
