"""Vectorised closed loop x(k+1) = x(k) + w(k) q(k) u(k) (eqs. 2, 24) with O(sigma) work a step.

Each step touches only the sigma active followers: the scheduler updates its active set in
place (amortised O(1) for the paper's algorithm), the topology says what each active follower
hears and the follower law (:mod:`thmas_hil.algorithm.follower`) sums it, so L(k) is never
formed. The leader's sequence is the gateway's own (:class:`thmas_hil.algorithm.leader.Leader`).
"""

from collections.abc import Callable
from typing import Literal

import numpy as np

from thmas_hil.algorithm.follower import follower_input
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.system import ResolvedSystem

Heard = Literal["float64", "float32"]
Progress = Callable[[int, int], None]


def simulate(
    system: ResolvedSystem,
    *,
    scheduler_name: str | None = None,
    heard: Heard = "float64",
    progress: Progress | None = None,
) -> Trajectory:
    """Run the closed loop for ``system.steps`` steps.

    Parameters
    ----------
    system : ResolvedSystem
        The resolved config (N, M, w(k), k_fb, sigma(m), u_L(m), x(0)).
    scheduler_name : str, optional
        Override ``control.scheduler``.
    heard : {"float64", "float32"}
        Precision of what an agent hears from the others (neighbour states, x_L, k_fb):
        ``float32`` reproduces the CAN frames bit for bit, so it matches the HIL loop.
    progress : callable, optional
        Called as ``progress(k, K)`` about a hundred times.
    """
    cfg = system.config
    N, M, K = system.N, system.M, system.steps
    quantised = cfg.control.quantised
    topo = system.topology
    plant = system.plant
    rounding = heard == "float32"
    leader = system.leader(scheduler_name, float32=rounding)

    X = np.empty((K + 1, N + 1))
    X[0] = system.x0
    active = np.zeros((K, N), dtype=bool)
    U = np.zeros((K, N))
    sigma = np.empty(K, dtype=np.int64)
    every = max(1, K // 100)

    for k in range(K):
        xk = X[k]
        xf = xk[:N]
        xh = xf.astype(np.float32).astype(np.float64) if rounding else xf
        st = leader.step(k, system.decisions.get(k // M) if k % M == 0 else None, xh)
        xk[N] = st.ctx.x_leader
        a = st.active
        own = xf[a]
        applied = follower_input(
            own, topo.columns(xh[a], st.x_leader_heard), st.k_fb_heard, quantised
        )
        U[k][a] = applied
        active[k][a] = True
        sigma[k] = st.sigma
        nxt = X[k + 1]
        nxt[:] = xk
        nxt[a] = plant.step(own, applied, k)
        if progress is not None and k % every == 0:
            progress(k, K)
    X[K, N] = leader.final(K).x_leader
    if progress is not None:
        progress(K, K)
    return Trajectory(
        x=X,
        active=active,
        u=U,
        sigma=sigma,
        w=system.w_max,
        quantised=quantised,
        M=M,
        config=cfg.model_dump(mode="json"),
        warnings=list(system.warnings),
    )
