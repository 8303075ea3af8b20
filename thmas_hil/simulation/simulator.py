"""Vectorised closed loop x(k+1) = x(k) + w(k) q(k) u(k) (eqs. 2, 24) with O(sigma) work a step.

Each step touches only the sigma active followers: the scheduler updates its active set in
place (amortised O(1) for the paper's algorithm) and the topology computes the row sums of
L(k) x(k) for the active rows directly, so L(k) is never formed.
"""

from collections.abc import Callable
from typing import Literal

import numpy as np

from thmas_hil.algorithm.leader import LeaderLayer
from thmas_hil.algorithm.schedulers import scheduler
from thmas_hil.simulation.trajectory import Trajectory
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
    sched = scheduler(scheduler_name or cfg.control.scheduler, N)
    gain = np.abs(system.w())
    x0 = system.x0
    first = system.decisions[0]
    assert first.sigma is not None and first.x_leader is not None
    leader = LeaderLayer(M, first.sigma, first.x_leader, cfg.control.k_fb)

    X = np.empty((K + 1, N + 1))
    X[0] = x0
    active = np.zeros((K, N), dtype=bool)
    U = np.zeros((K, N))
    sigma = np.empty(K, dtype=np.int64)
    rounding = heard == "float32"
    every = max(1, K // 100)

    gains = gain.tolist()
    for k in range(K):
        ctx = leader.begin_step(k, system.decisions.get(k // M) if k % M == 0 else None)
        xk = X[k]
        xk[N] = ctx.x_leader
        xh = xk.astype(np.float32).astype(np.float64) if rounding else xk
        a = sched.next(ctx.sigma, xh)
        own = xk[a]
        pull = topo.pull(own, xh[a] if rounding else own, float(xh[N]))
        if quantised:
            applied = np.sign(pull)  # n_i = sign(k_fb * pull_i) = sign(pull_i), k_fb > 0
        else:
            applied = pull
            applied *= float(np.float32(ctx.k_fb)) if rounding else ctx.k_fb
        U[k][a] = applied
        active[k][a] = True
        sigma[k] = ctx.sigma
        applied *= gains[k]
        applied += own
        nxt = X[k + 1]
        nxt[:] = xk
        nxt[a] = applied
        if progress is not None and k % every == 0:
            progress(k, K)
    X[K, N] = leader.begin_step(K).x_leader
    if progress is not None:
        progress(K, K)
    return Trajectory(
        x=X,
        active=active,
        u=U,
        sigma=sigma,
        w=float(gain.max()),
        quantised=quantised,
        M=M,
        config=cfg.model_dump(mode="json"),
        warnings=list(system.warnings),
    )
