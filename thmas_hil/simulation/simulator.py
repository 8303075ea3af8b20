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

from thmas_hil.algorithm.cleader import SOURCE as LEADER_C
from thmas_hil.algorithm.follower import follower_input
from thmas_hil.native import CFLAGS, build
from thmas_hil.protocol.frames import topology_code
from thmas_hil.results.metrics import (
    RunMetrics,
    default_tolerance,
    settling_after,
    switch_band,
    tail_length,
)
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.system import ResolvedSystem
from thmas_hil.transport.memory import room_for

Heard = Literal["float64", "float32"]
Kernel = Literal["compiled", "numpy"]
Progress = Callable[[int, int], None]
#: the compiled kernel's codes (kernel.c)
_SCHEDULERS = {"paper": 0, "rotating": 1, "sorted": 2}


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
        run = _Kernel(system, scheduler_name or system.config.control.scheduler, heard, True)
        run.run(None)
        return run.trajectory()
    return _numpy_loop(system, scheduler_name, heard == "float32", progress)


def _numpy_loop(
    system: ResolvedSystem, scheduler_name: str | None, rounding: bool, progress: Progress | None
) -> Trajectory:
    """The reference loop in numpy: the leader's step (eqs. 3-6), eq. (23)/(30), eq. (2)."""
    N, M, K = system.N, system.M, system.steps
    quantised = system.config.control.quantised
    topo = system.topology
    plant = system.plant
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


_INTS = ("n", "m", "k", "scheduler", "topology", "quantised", "round", "keep", "tail_start")
_FLOATS = ("xl_final", "tolerance", "w", "band")


class _Conf(ctypes.Structure):
    _fields_ = [*((name, ctypes.c_int32) for name in _INTS),
                *((name, ctypes.c_double) for name in _FLOATS)]  # fmt: skip


class _Stats(ctypes.Structure):
    _fields_ = [*((name, ctypes.c_void_p) for name in ("err", "rms", "active_count",
                                                        "activations", "switches")),
                *((name, ctypes.c_double) for name in ("final_error", "final_rms", "tail_max",
                                                        "tail_sum_sq")),
                ("last_outside", ctypes.c_int64)]  # fmt: skip


#: the board core's C, whose topology function the kernel shares (firmware_model/c)
BOARD_C = Path(__file__).resolve().parents[2] / "firmware_model" / "c"


@cache
def _library() -> ctypes.CDLL:
    here = Path(__file__).parent
    headers = [BOARD_C / "thmas_topology.h", BOARD_C / "thmas.h", LEADER_C / "thmas_leader.h"]
    sources = [here / "kernel.c", LEADER_C / "thmas_leader.c"]
    lib = ctypes.CDLL(str(build(here / "build" / "libthmas_kernel.so", CFLAGS, sources,
                                headers)))  # fmt: skip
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


def measure(
    system: ResolvedSystem,
    *,
    keep_trajectory: bool = False,
    curves: bool = False,
    tolerance: float | None = None,
    scheduler_name: str | None = None,
    heard: Heard = "float64",
    kernel: Kernel = "compiled",
    progress: Progress | None = None,
) -> tuple[Trajectory | None, RunMetrics]:
    """Run the closed loop and measure it on the fly: the metrics always, the trajectory only
    with ``keep_trajectory`` (else memory O(N): two state rows), the error curves over k with
    ``curves`` (O(K)). ``kernel="numpy"``: the reference loop (with ``progress``) and
    :meth:`Trajectory.metrics`."""
    scheduler_name = scheduler_name or system.config.control.scheduler
    K, N = system.steps, system.N
    kept = (K + 1) * (N + 1) * 8 + K * N * 9 if keep_trajectory or kernel == "numpy" else 0
    room_for(
        K * (36 + 16 * curves) + kept,
        f"K = {K} steps of N = {N}" + (" kept whole" if kept else " (the leader's context)"),
        "system.steps",
        "fewer steps (--steps)" + (", or no --out / --rrd" if kept else ""),
    )
    if kernel == "numpy":
        traj = simulate(
            system, scheduler_name=scheduler_name, heard=heard, progress=progress, kernel="numpy"
        )
        got = traj.metrics(tolerance)
        if not curves:
            got.error = got.rms = None
        return (traj if keep_trajectory else None), got
    run = _Kernel(system, scheduler_name, heard, keep_trajectory)
    got = run.measured(curves, tolerance)
    return (run.trajectory() if keep_trajectory else None), got


class _Kernel:
    """One run of the compiled loop: its inputs (the leader's context per step, |w(k)|), the
    arrays it fills (all of x, the inputs and the active sets with ``keep``, else two state
    rows) and, when asked, the metrics it takes on the way."""

    def __init__(self, system: ResolvedSystem, scheduler_name: str, heard: Heard, keep: bool):
        self.system = system
        N, M, K = system.N, system.M, system.steps
        self.keep = keep
        self.quantised = system.config.control.quantised
        self.context = leader_context(system, heard == "float32")
        self.xl_final = float(self.context[3][0])
        self.gain = np.abs(system.plant.gain(np.arange(K))).astype(np.float64)
        self.X = np.empty((K + 1 if keep else 2, N + 1))
        self.X[0] = system.x0
        self.active = np.zeros((K, N), dtype=np.uint8) if keep else None
        self.U = np.zeros((K, N)) if keep else None
        self.sigma = np.empty(K, dtype=np.int32)
        self.codes = (N, M, K, _SCHEDULERS[scheduler_name], topology_code(system.topology.name),
                      int(self.quantised), int(heard == "float32"), int(keep))  # fmt: skip

    def run(self, stats: "_Stats | None", tolerance: float = 0.0, band: float = 0.0) -> None:
        K, M = self.system.steps, self.system.M
        conf = _Conf(*self.codes, K + 1 - tail_length(K, M), self.xl_final, tolerance,
                     self.system.w_max, band)  # fmt: skip
        sigma_k, xl_k, kfb_k, _ = self.context
        arrays = (sigma_k, xl_k, kfb_k, self.gain, self.X, self.active, self.U, self.sigma)
        code = _library().thmas_simulate(
            ctypes.byref(conf),
            *(_ptr(a) for a in arrays),
            None if stats is None else ctypes.byref(stats),
        )
        if code != 0:
            raise MemoryError("the compiled kernel could not allocate its work arrays")

    def measured(self, curves: bool, tolerance: float | None) -> RunMetrics:
        """Run it taking the metrics on the fly (the error curves over k with ``curves``)."""
        system = self.system
        N, M, K = system.N, system.M, system.steps
        tol = (
            default_tolerance(self.quantised, system.w_max, self.xl_final)
            if tolerance is None
            else tolerance
        )
        xl_k = self.context[1]
        band = switch_band(float(max(np.max(np.abs(xl_k), initial=0.0), abs(self.xl_final))))
        err = np.empty(K + 1) if curves else None
        rms = np.empty(K + 1) if curves else None
        counts = [np.zeros(N, dtype=np.int64) for _ in range(3)]
        stats = _Stats(*(_ptr(a) for a in (err, rms, *counts)), 0.0, 0.0, 0.0, 0.0, -1)
        self.run(stats, tol, band)
        last = int(stats.last_outside)
        return RunMetrics(
            steps=K,
            tolerance=tol,
            settling_step=settling_after(None if last < 0 else last, K),
            final_error=stats.final_error,
            final_rms_error=stats.final_rms,
            tail_max_error=stats.tail_max,
            tail_rms=float(np.sqrt(stats.tail_sum_sq / (tail_length(K, M) * N))),
            active_steps=counts[0],
            activations=counts[1],
            switches=counts[2],
            error=err,
            rms=rms,
        )

    def trajectory(self) -> Trajectory:
        assert self.active is not None and self.U is not None
        return _trajectory(
            self.system, self.X, self.active.view(bool), self.U, self.sigma.astype(np.int64)
        )


def _ptr(a: np.ndarray | None) -> ctypes.c_void_p:
    return ctypes.c_void_p(None if a is None else int(a.ctypes.data))
