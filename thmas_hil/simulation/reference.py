"""Dense reference of the closed loop: x(k+1) = P(k) x(k) with P(k) = I - w k_fb L(k)
(eqs. 24-25), forming the (N+1) x (N+1) Laplacian every step.

O(N^2) a step: the oracle the vectorised simulator is tested against and the baseline of
``tools/bench_sim``; continuous and quantised inputs. The sum of eq. (23) is taken here in its
matrix form -(L(k) x(k)); the gain and the quantiser are the follower law's own.
"""

import numpy as np

from thmas_hil.algorithm.follower import follower_input
from thmas_hil.algorithm.topology import laplacian
from thmas_hil.system import ResolvedSystem


def simulate_dense(system: ResolvedSystem, scheduler_name: str | None = None) -> np.ndarray:
    """x(k) for k = 0..K, shape (K+1, N+1), leader last."""
    cfg = system.config
    N, M, K = system.N, system.M, system.steps
    topo = system.topology
    leader = system.leader(scheduler_name, float32=False)
    gain = np.abs(system.w())
    X = np.empty((K + 1, N + 1))
    X[0] = system.x0
    for k in range(K):
        st = leader.step(k, system.decisions.get(k // M) if k % M == 0 else None, X[k, :N])
        X[k, N] = st.ctx.x_leader
        lap = laplacian(st.active, N, topo)
        u = follower_input(np.zeros(N + 1), [-(lap @ X[k])], st.ctx.k_fb, cfg.control.quantised)
        q = np.zeros(N + 1)
        q[st.active] = gain[k]
        X[k + 1] = X[k] + q * u
    X[K, N] = leader.final(K).x_leader
    return X
