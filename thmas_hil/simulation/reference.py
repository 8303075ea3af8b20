"""Dense reference of the closed loop: x(k+1) = P(k) x(k) with P(k) = I - w k_fb L(k)
(eqs. 24-25), forming the (N+1) x (N+1) Laplacian every step.

O(N^2) a step: the oracle the vectorised simulator is tested against and the baseline of
``tools/bench_sim``; continuous and quantised inputs.
"""

import numpy as np

from thmas_hil.algorithm.leader import LeaderLayer
from thmas_hil.algorithm.schedulers import scheduler
from thmas_hil.algorithm.topology import laplacian
from thmas_hil.system import ResolvedSystem


def simulate_dense(system: ResolvedSystem, scheduler_name: str | None = None) -> np.ndarray:
    """x(k) for k = 0..K, shape (K+1, N+1), leader last."""
    cfg = system.config
    N, M, K = system.N, system.M, system.steps
    topo = system.topology
    sched = scheduler(scheduler_name or cfg.control.scheduler, N)
    gain = np.abs(system.w())
    first = system.decisions[0]
    assert first.sigma is not None and first.x_leader is not None
    leader = LeaderLayer(M, first.sigma, first.x_leader, cfg.control.k_fb)
    X = np.empty((K + 1, N + 1))
    X[0] = system.x0
    for k in range(K):
        ctx = leader.begin_step(k, system.decisions.get(k // M) if k % M == 0 else None)
        X[k, N] = ctx.x_leader
        a = sched.next(ctx.sigma, X[k])
        lap = laplacian(a, N, topo)
        u = -ctx.k_fb * (lap @ X[k])  # eq. (23) in matrix form
        q = np.zeros(N + 1)
        q[a] = gain[k]
        X[k + 1] = X[k] + q * (np.sign(u) if cfg.control.quantised else u)
    X[K, N] = leader.begin_step(K).x_leader
    return X
