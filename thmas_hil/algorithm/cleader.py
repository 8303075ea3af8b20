"""The leader in C (``algorithm/c/thmas_leader.c``, through ctypes): :class:`CLeader` has
:class:`~thmas_hil.algorithm.leader.Leader`'s interface and steps (eqs. 3-6, 15-22), equal
to it bit for bit (``tests/test_cleader.py``). The same C file holds the schedulers of the
simulator's compiled kernel; the whole leader is there for a loop that runs in C.
"""

import ctypes
from collections.abc import Sequence
from functools import cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from thmas_hil.algorithm.leader import Decision, LeaderStep, StepContext
from thmas_hil.errors import ConfigError, SchedulerError
from thmas_hil.native import CFLAGS, build

SOURCE = Path(__file__).parent / "c"
#: the C leader's limit on N (a CANopen network's node-IDs)
MAX = 127
#: the C codes of the schedulers
KINDS = {"paper": 0, "rotating": 1, "sorted": 2}

_i32, _f64 = ctypes.c_int32, ctypes.c_double
_P32 = ctypes.POINTER(_i32)


class _Sched(ctypes.Structure):
    _fields_ = [("kind", _i32), ("n_av", _i32), ("sigma", _i32), ("start", _i32),
                ("av", _P32), ("comb", _P32), ("order", _P32), ("scratch", _P32),
                ("err", ctypes.POINTER(_f64))]  # fmt: skip


class LeaderStruct(ctypes.Structure):
    """thmas_leader_t."""

    _fields_ = [("m_steps", _i32), ("n", _i32), ("round", _i32), ("sigma", _i32),
                ("x_leader", _f64), ("k_fb", _f64), ("next_x_leader", _f64),
                ("pending", ctypes.c_bool), ("n_av", _i32), ("av", _i32 * MAX),
                ("sched", _Sched), ("sched_av", _i32 * MAX), ("comb", _i32 * MAX),
                ("order", _i32 * MAX), ("scratch", _i32 * MAX), ("err", _f64 * MAX)]  # fmt: skip


class DecisionStruct(ctypes.Structure):
    """thmas_decision_t."""

    _fields_ = [("has_sigma", ctypes.c_bool), ("has_x_leader", ctypes.c_bool),
                ("has_k_fb", ctypes.c_bool), ("sigma", _i32), ("x_leader", _f64),
                ("k_fb", _f64)]  # fmt: skip


class StepStruct(ctypes.Structure):
    """thmas_leader_step_t."""

    _fields_ = [("ctx_sigma", _i32), ("sigma", _i32), ("n_active", _i32),
                ("x_leader", _f64), ("k_fb", _f64), ("x_leader_heard", _f64),
                ("k_fb_heard", _f64), ("active", _i32 * MAX)]  # fmt: skip


def fill_decision(d: DecisionStruct, decision: Decision) -> None:
    """``decision`` as thmas_decision_t has it (a value not given keeps the one in force)."""
    d.has_sigma, d.has_x_leader, d.has_k_fb = (
        decision.sigma is not None, decision.x_leader is not None, decision.k_fb is not None
    )  # fmt: skip
    d.sigma = decision.sigma or 0
    d.x_leader = decision.x_leader or 0.0
    d.k_fb = decision.k_fb or 0.0


@cache
def library() -> ctypes.CDLL:
    """The C leader as a shared library (built on first use)."""
    sources, headers = [SOURCE / "thmas_leader.c"], [SOURCE / "thmas_leader.h"]
    lib = ctypes.CDLL(str(build(SOURCE / "build" / "libthmas_leader.so", CFLAGS, sources, headers)))
    lib.thmas_leader_sizeof.restype = ctypes.c_uint32
    lib.thmas_leader_init.restype = ctypes.c_bool
    lib.thmas_leader_init.argtypes = [ctypes.POINTER(LeaderStruct), _i32, _i32, _i32, ctypes.c_bool,
                                      _i32, _f64, _f64]  # fmt: skip
    lib.thmas_leader_available.restype = ctypes.c_bool
    lib.thmas_leader_available.argtypes = [ctypes.POINTER(LeaderStruct), ctypes.c_void_p, _i32]
    lib.thmas_leader_begin.argtypes = [ctypes.POINTER(LeaderStruct), ctypes.c_int64,
                                       ctypes.POINTER(DecisionStruct)]  # fmt: skip
    lib.thmas_leader_step.argtypes = [ctypes.POINTER(LeaderStruct), ctypes.c_int64,
                                      ctypes.POINTER(DecisionStruct), ctypes.c_void_p,
                                      ctypes.POINTER(StepStruct)]  # fmt: skip
    assert lib.thmas_leader_sizeof() == ctypes.sizeof(LeaderStruct), "thmas_leader_t changed"
    return lib


class _Layer:
    """What :class:`~thmas_hil.algorithm.leader.LeaderLayer` says of the C leader's layer."""

    def __init__(self, c: LeaderStruct) -> None:
        self._c = c

    @property
    def sigma(self) -> int:
        """sigma(m) in force."""
        return int(self._c.sigma)

    @property
    def k_fb(self) -> float:
        return float(self._c.k_fb)


class CLeader:
    """:class:`~thmas_hil.algorithm.leader.Leader` in C (see the module's docstring); the
    scheduler is named (``paper``, ``rotating``, ``sorted``). NaN in what is heard counts as
    at x_L, as the gateway's leader has it (``nan_heard``)."""

    def __init__(
        self, M: int, first: Decision, k_fb: float, scheduler: str, n: int, *, float32: bool
    ) -> None:
        assert first.sigma is not None and first.x_leader is not None
        if not 1 <= n <= MAX:
            raise ConfigError(f"N = {n}: the C leader takes 1..{MAX} followers")
        self._lib = library()
        self._c = LeaderStruct()
        self._p = ctypes.pointer(self._c)
        ok = self._lib.thmas_leader_init(self._p, M, n, KINDS[scheduler], float32, first.sigma,
                                         first.x_leader, k_fb)  # fmt: skip
        assert ok, f"M = {M}, N = {n}, sigma = {first.sigma}: no leader"
        self.M = M
        self._n = n
        #: the C struct (a loop in C steps it too)
        self.struct = self._c
        self.layer = _Layer(self._c)
        self._d = DecisionStruct()
        self._pd = ctypes.pointer(self._d)
        self._out = StepStruct()
        self._po = ctypes.pointer(self._out)
        self._actives: dict[int, NDArray[np.int32]] = {}
        self._ctx: StepContext | None = None

    @property
    def available(self) -> tuple[int, ...]:
        """The followers scheduled over (0-based, ascending), as the C leader holds them: set
        here, or by a loop in C that steps it (thmas_leader_available)."""
        return tuple(self._c.av[: self._c.n_av])

    def set_available(self, followers: Sequence[int]) -> None:
        """Schedule over these followers (0-based) from now on; none: schedule nobody.

        Raises
        ------
        SchedulerError
            When one is not a follower (nothing changes).
        """
        available = tuple(sorted(set(followers)))
        av = np.array(available, dtype=np.int32)
        if not self._lib.thmas_leader_available(self._p, av.ctypes.data, av.size):
            raise SchedulerError(f"followers {list(available)}: not all of 0..{self._n - 1}")

    def _decision(self, decision: Decision | None) -> "ctypes._Pointer[DecisionStruct] | None":
        if decision is None:
            return None
        fill_decision(self._d, decision)
        return self._pd

    def _context(self, sigma: int, x_leader: float, k_fb: float) -> StepContext:
        """The context in force, one object until it changes (as the layer's)."""
        ctx = self._ctx
        if ctx is None or (ctx.sigma, ctx.x_leader, ctx.k_fb) != (sigma, x_leader, k_fb):
            ctx = self._ctx = StepContext(sigma, x_leader, k_fb)
        return ctx

    def step(self, k: int, decision: Decision | None, heard: NDArray[np.float64]) -> LeaderStep:
        """Step k (:meth:`Leader.step`): the decision due at k = mM, then the active set."""
        x = np.ascontiguousarray(heard, dtype=np.float64)
        self._lib.thmas_leader_step(self._p, k, self._decision(decision), x.ctypes.data,
                                    self._po)  # fmt: skip
        return self.result(self._out, k)

    def result(self, o: StepStruct, k: int) -> LeaderStep:
        """Step k as ``o`` holds it (this leader's, or a loop's that steps it in C); the
        active set is a view of ``o``, reused by the next step."""
        ctx = self._context(o.ctx_sigma, o.x_leader, o.k_fb)
        active = self._actives.get(ctypes.addressof(o))
        if active is None:
            active = np.ctypeslib.as_array(o.active).view(np.int32)
            self._actives[ctypes.addressof(o)] = active
        return LeaderStep(k, ctx, o.sigma, active[: o.n_active], o.x_leader_heard, o.k_fb_heard)  # type: ignore[arg-type]

    def final(self, k: int) -> StepContext:
        """The context after the last step (x_L(K) for the trajectory's last row)."""
        self._lib.thmas_leader_begin(self._p, k, None)
        c = self._c
        return self._context(c.sigma, c.x_leader, c.k_fb)
