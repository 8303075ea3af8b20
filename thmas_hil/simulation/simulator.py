"""Vectorised closed loop x(k+1) = x(k) + w(k) q(k) u(k) (eqs. 2, 24) with O(sigma) work a step.

Each step touches only the sigma active followers: the scheduler updates its active set in
place (amortised O(1) for the paper's algorithm), the topology says what each active follower
hears and the follower law (:mod:`thmas_hil.algorithm.follower`) sums it, so L(k) is never
formed. The leader's sequence is the gateway's own (:class:`thmas_hil.algorithm.leader.Leader`).

That numpy loop is the readable reference (``kernel="numpy"``). ``kernel="compiled"`` (the
default) runs the same steps in C (``kernel.c``, built with the system compiler on first use):
a step is a few hundred floating-point operations, and Python's per-call overhead, not the
arithmetic, is what the numpy loop spends its time on. The two are tested equal bit for bit.
"""

import ctypes
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Literal

import numpy as np

from thmas_hil.algorithm.follower import follower_input
from thmas_hil.native import CFLAGS, build
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.system import ResolvedSystem

Heard = Literal["float64", "float32"]
Kernel = Literal["compiled", "numpy"]
Progress = Callable[[int, int], None]
#: the compiled kernel's codes (kernel.c)
_SCHEDULERS = {"paper": 0, "rotating": 1, "sorted": 2}
_TOPOLOGIES = {"ring": 0, "bidirectional-ring": 1, "star": 2}


def simulate(
    system: ResolvedSystem,
    *,
    scheduler_name: str | None = None,
    heard: Heard = "float64",
    progress: Progress | None = None,
    kernel: Kernel = "compiled",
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
        Called as ``progress(k, K)`` about a hundred times (the numpy loop only).
    kernel : {"compiled", "numpy"}
        The compiled loop or the numpy reference (equal bit for bit).
    """
    if kernel == "compiled":
        return _compiled(system, scheduler_name or system.config.control.scheduler, heard)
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
    return _trajectory(system, X, active, U, sigma)


def _trajectory(
    system: ResolvedSystem, X: np.ndarray, active: np.ndarray, U: np.ndarray, sigma: np.ndarray
) -> Trajectory:
    """The run as a result object (both loops)."""
    cfg = system.config
    return Trajectory(
        x=X,
        active=active,
        u=U,
        sigma=sigma,
        w=system.w_max,
        quantised=cfg.control.quantised,
        M=system.M,
        config=cfg.model_dump(mode="json"),
        warnings=list(system.warnings),
    )


class _Conf(ctypes.Structure):
    _fields_ = [(name, ctypes.c_int32) for name in
                ("n", "m", "k", "scheduler", "topology", "quantised", "round")]  # fmt: skip


@cache
def _library() -> ctypes.CDLL:
    here = Path(__file__).parent
    lib = ctypes.CDLL(str(build(here / "build" / "libthmas_kernel.so", CFLAGS,
                                [here / "kernel.c"], [])))  # fmt: skip
    lib.thmas_simulate.restype = ctypes.c_int
    return lib


def leader_context(system: ResolvedSystem, float32: bool) -> tuple[np.ndarray, ...]:
    """sigma(m), x_L and k_fb in force at every step (eqs. 3-6), as the leader's own layer
    sets them: it only changes at k = mM and k = mM + 1, so it is asked there alone."""
    K, M = system.steps, system.M
    layer = system.leader(float32=float32).layer
    sigma = np.empty(K, dtype=np.int32)
    xl = np.empty(K)
    kfb = np.empty(K)
    for k0 in range(0, K, M):
        for k in (k0, k0 + 1) if M > 1 else (k0,):
            if k >= K:
                break
            ctx = layer.begin_step(k, system.decisions.get(k // M) if k == k0 else None)
            end = min(k0 + M, K) if k == k0 + 1 or M == 1 else k + 1
            sigma[k:end], xl[k:end], kfb[k:end] = ctx.sigma, ctx.x_leader, ctx.k_fb
    return sigma, xl, kfb, np.array([layer.begin_step(K).x_leader])


def _compiled(system: ResolvedSystem, scheduler_name: str, heard: Heard) -> Trajectory:
    cfg = system.config
    N, M, K = system.N, system.M, system.steps
    sigma_k, xl_k, kfb_k, xl_final = leader_context(system, heard == "float32")
    gain = np.abs(system.plant.gain(np.arange(K))).astype(np.float64)
    X = np.empty((K + 1, N + 1))
    X[0] = system.x0
    active = np.zeros((K, N), dtype=np.uint8)
    U = np.zeros((K, N))
    sigma = np.empty(K, dtype=np.int32)
    conf = _Conf(N, M, K, _SCHEDULERS[scheduler_name], _TOPOLOGIES[system.topology.name],
                 int(cfg.control.quantised), int(heard == "float32"))  # fmt: skip

    def ptr(a: np.ndarray) -> int:
        return int(a.ctypes.data)

    code = _library().thmas_simulate(
        ctypes.byref(conf),
        *(ctypes.c_void_p(ptr(a)) for a in (sigma_k, xl_k, kfb_k, gain, X, active, U, sigma)),
    )
    if code != 0:
        raise MemoryError("the compiled kernel could not allocate its work arrays")
    X[K, N] = xl_final[0]
    return _trajectory(system, X, active.view(bool), U, sigma.astype(np.int64))
