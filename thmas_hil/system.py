"""A config resolved into the paper's symbols: N, M, T_s, w(k), k_fb, sigma(m), u_L(m), x(0)."""

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from thmas_hil.algorithm.consensus import GainCheck, check_gain, require_gain
from thmas_hil.algorithm.leader import Decision
from thmas_hil.algorithm.topology import Topology, topology
from thmas_hil.config import Config, MmcPlant


def plant_gain(cfg: Config, steps: int) -> NDArray[np.float64]:
    """Signed input gain w(k) for k = 0..steps-1 (see :func:`input_gain`)."""
    return input_gain(cfg, np.arange(steps))


def input_gain(cfg: Config, k: NDArray[np.int_]) -> NDArray[np.float64]:
    """Signed input gain w(k) at steps ``k``.

    Integrator and pump: the constant w of eq. (2). MMC: w(k) = i_arm(k) N T_s / C (Sec. 4.1)
    with i_arm(k) = i_dc + i_ac sin(2 pi f_ac k T_s); the submodule picks its inserted polarity
    from the sign of i_arm, so the state moves by |w(k)| n_i.
    """
    plant = cfg.plant
    if not isinstance(plant, MmcPlant):
        return np.full(k.shape, plant.w)
    i_arm = plant.i_arm + plant.i_ac * np.sin(2 * math.pi * plant.f_ac * (k * cfg.system.Ts))
    return np.asarray(i_arm * (cfg.system.N * cfg.system.Ts / plant.C), dtype=np.float64)


@dataclass(frozen=True)
class ResolvedSystem:
    """Everything a run needs from a :class:`Config`, in the paper's symbols."""

    config: Config
    steps: int
    decisions: dict[int, Decision]
    gain_check: GainCheck
    warnings: tuple[str, ...]

    @property
    def N(self) -> int:
        return self.config.system.N

    @property
    def M(self) -> int:
        return self.config.system.M

    @property
    def topology(self) -> Topology:
        return topology(self.config.control.topology)

    @property
    def x0(self) -> NDArray[np.float64]:
        """x(0) of eq. (12), leader last with x_L(0) = u_L(0)."""
        first = self.decisions[0]
        assert first.x_leader is not None
        return np.array([*self.config.initial.x, first.x_leader], dtype=np.float64)

    def w(self) -> NDArray[np.float64]:
        return plant_gain(self.config, self.steps)


def resolve(cfg: Config, steps: int | None = None) -> ResolvedSystem:
    """Resolve ``cfg`` for ``steps`` steps (default ``system.steps``); checks Theorem 1."""
    k_steps = steps if steps is not None else cfg.system.steps
    decisions: dict[int, Decision] = {}
    for entry in cfg.supervisor.profile:
        m = cfg.period_of(entry)
        prev = decisions.get(m, Decision())
        ref = cfg.reference_of(entry)
        decisions[m] = Decision(
            sigma=entry.sigma if entry.sigma is not None else prev.sigma,
            x_leader=ref if ref is not None else prev.x_leader,
            k_fb=entry.k_fb if entry.k_fb is not None else prev.k_fb,
        )
    last_m = (k_steps - 1) // cfg.system.M
    used = {m: d for m, d in sorted(decisions.items()) if m <= last_m}
    sigmas = {d.sigma for d in used.values() if d.sigma is not None}
    gains = {cfg.control.k_fb} | {d.k_fb for d in used.values() if d.k_fb is not None}
    w_max = float(np.max(np.abs(plant_gain(cfg, k_steps))))
    topo = topology(cfg.control.topology)
    checks = [check_gain(g, w_max, topo, sigmas) for g in sorted(gains)]
    worst = max(checks, key=lambda c: c.k_fb * c.max_degree)
    warnings = [
        w for c in checks if (w := require_gain(c, allow_violation=cfg.control.allow_unstable_gain))
    ]
    if cfg.control.scheduler == "paper":
        n = cfg.system.N
        for s in sorted(sigmas):
            p = math.comb(n, s)
            if p > cfg.system.M:
                warnings.append(
                    f"p(m) = C({n}, {s}) = {p} > M = {cfg.system.M}: Phi(m) is not traversed even "
                    "once per supervisor period (Remark 2 asks for several); consider "
                    "control.scheduler: rotating or sorted"
                )
    return ResolvedSystem(
        config=cfg, steps=k_steps, decisions=used, gain_check=worst, warnings=tuple(warnings)
    )
