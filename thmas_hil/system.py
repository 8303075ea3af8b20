"""A config resolved into the paper's symbols: N, M, T_s, w(k), k_fb, sigma(m), u_L(m), x(0)."""

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal, overload

import numpy as np
from numpy.typing import NDArray

from thmas_hil import config
from thmas_hil.algorithm.cleader import CLeader
from thmas_hil.algorithm.combinations import readable_count
from thmas_hil.algorithm.consensus import GainCheck, check_gain, require_gain
from thmas_hil.algorithm.leader import Decision, Leader, leader_reference
from thmas_hil.algorithm.modulation import arm_voltage, nearest_level
from thmas_hil.algorithm.plant import Plant
from thmas_hil.algorithm.schedulers import PaperScheduler, scheduler
from thmas_hil.algorithm.topology import Topology, topology
from thmas_hil.config import ArmConfig, Config, MmcPlant
from thmas_hil.errors import ConfigError, GainBoundError
from thmas_hil.protocol.codec import Codec

#: the gateway's name in a system without arms
GATEWAY = "gw0"
#: periods nearest-level modulation decides ahead at most (a profile entry each change)
MAX_NLM_PERIODS = 10**7


def plant_for(cfg: Config) -> Plant:
    """The plant ``cfg.plant`` describes."""
    p = cfg.plant
    if not isinstance(p, MmcPlant):
        return Plant(p.w)
    return Plant(
        i_dc=p.i_arm,
        scale=cfg.system.N * cfg.system.Ts / p.C,
        i_ac=p.i_ac,
        omega=2 * math.pi * p.f_ac,
        Ts=cfg.system.Ts,
        phase=math.radians(p.phase),
    )


def arm_named(cfg: Config, name: str | None, steps: int | None = None) -> Config:
    """The system one gateway (or rack of boards) runs: arm ``name`` of a three-phase config
    (:func:`arm_config`; none: the first), or the config itself when it has no arms."""
    if not cfg.arms:
        return cfg
    arm = cfg.arms[0] if name is None else next((a for a in cfg.arms if a.name == name), None)
    if arm is None:
        names = ", ".join(a.name for a in cfg.arms)
        raise ConfigError(f"no arm {name!r}: the config's arms are {names}", key="arms")
    return arm_config(cfg, arm, steps)


def arm_config(cfg: Config, arm: ArmConfig, steps: int | None = None) -> Config:
    """One arm of a three-phase converter as a system of its own: the plant's AC current at
    the arm's phase (the leg's, + 180 degrees for the lower arm: i_arm = I_dc/3 +- i_ac/2), and,
    with ``supervisor.policy: nlm``, the profile nearest-level modulation gives it for every
    period of the run (sigma_arm(m) from the arm voltage at t = mM T_s; x_L = V_dc / N by
    eq. 29): exactly the commands the supervisor sends it."""
    plant = cfg.plant
    assert isinstance(plant, MmcPlant)
    phase = arm.leg + (180.0 if arm.side == "lower" else 0.0)
    data = cfg.model_dump(mode="json")
    data["arms"] = []
    data["plant"]["phase"] = phase
    if arm.bus is not None:  # the arm's bus is its system's can.interface / can.channel
        spec = config.BusSpec.parse(arm.bus)
        data["can"]["interface"], data["can"]["channel"] = spec.interface, spec.channel
    if arm.id_offset is not None:
        data["can"]["id_offset"] = arm.id_offset
    nlm = cfg.supervisor.nlm
    if cfg.supervisor.policy == "nlm" and nlm is not None:
        n, period = cfg.system.N, cfg.system.M * cfg.system.Ts
        k_steps = steps if steps is not None else cfg.system.steps
        x_leader = leader_reference(nlm.V_dc, n)
        periods = -(-k_steps // cfg.system.M)
        if periods > MAX_NLM_PERIODS:
            raise ConfigError(
                f"system.steps = {k_steps}: nearest-level modulation decides all of its "
                f"{readable_count(periods)} periods before step 0 (each arm gets them ahead); "
                f"at most {readable_count(MAX_NLM_PERIODS)} (fewer steps, or a longer M)",
                key="system.steps",
            )
        profile = []
        last = None
        for m in range(periods):
            v = arm_voltage(
                m * period, nlm.V_dc, nlm.V_ac, plant.f_ac, arm.leg, arm.side == "upper"
            )
            sigma = nearest_level(v, nlm.V_dc / n, n)
            if sigma != last:
                profile.append({"m": m, "sigma": sigma} | ({"x_L": x_leader} if m == 0 else {}))
                last = sigma
        data["supervisor"] = {"profile": profile, "policy": "profile"}
    # (its messages name the file and the arm)
    return config.parse(data, source=f"{cfg.source} (arm {arm.name})")


def codec_for(cfg: Config) -> Codec:
    """The codec of ``cfg``'s frames, for a tool that reads or writes them without running
    the system (a run takes :attr:`ResolvedSystem.codec`)."""
    return Codec(cfg.system.N, cfg.can.id_offset, fd=cfg.can.fd)


@dataclass(frozen=True)
class ResolvedSystem:
    """Everything a run needs from a :class:`Config`, in the paper's symbols."""

    config: Config
    steps: int
    decisions: dict[int, Decision]
    gain_check: GainCheck
    warnings: tuple[str, ...]
    #: the arm of a three-phase converter this system is (None: a system without arms)
    arm: ArmConfig | None = None

    @property
    def N(self) -> int:
        return self.config.system.N

    @property
    def M(self) -> int:
        return self.config.system.M

    @property
    def topology(self) -> Topology:
        return topology(self.config.control.topology)

    @cached_property
    def plant(self) -> Plant:
        return plant_for(self.config)

    @cached_property
    def codec(self) -> Codec:
        """Its frames' codec (layouts compiled once; IDs after ``can.id_offset``)."""
        return codec_for(self.config)

    @property
    def x0(self) -> NDArray[np.float64]:
        """x(0) of eq. (12), leader last with x_L(0) = u_L(0)."""
        first = self.decisions[0]
        assert first.x_leader is not None
        return np.array([*self.config.initial.x, first.x_leader], dtype=np.float64)

    def w(self) -> NDArray[np.float64]:
        """Signed w(k) for k = 0..K-1."""
        return self.plant.gain(np.arange(self.steps))

    @cached_property
    def w_max(self) -> float:
        """max_k |w(k)|: Theorem 1's w and the size of one quantised step."""
        return self.plant.max_abs_gain(self.steps)

    @overload
    def leader(
        self, scheduler_name: str | None = None, *, float32: bool, nan_heard: bool = False,
        impl: Literal["python"] = "python",
    ) -> Leader: ...  # fmt: skip

    @overload
    def leader(
        self, scheduler_name: str | None = None, *, float32: bool, nan_heard: bool = False,
        impl: Literal["python", "c"],
    ) -> Leader | CLeader: ...  # fmt: skip

    def leader(
        self, scheduler_name: str | None = None, *, float32: bool, nan_heard: bool = False,
        impl: Literal["python", "c"] = "python",
    ) -> Leader | CLeader:  # fmt: skip
        """The leader of this system (the simulator's and the gateway's); ``impl: c`` the
        same leader in C (a loop in C steps it; NaN heard counts as at x_L there)."""
        cfg = self.config
        name = scheduler_name or cfg.control.scheduler
        if impl == "c":
            assert nan_heard, "the C leader hears NaN as x_L"
            return CLeader(self.M, self.decisions[0], cfg.control.k_fb, name, self.N,
                           float32=float32)  # fmt: skip
        return Leader(
            self.M, self.decisions[0], cfg.control.k_fb, scheduler(name, self.N),
            float32=float32, nan_heard=nan_heard,
        )  # fmt: skip


def resolve(cfg: Config, steps: int | None = None, arm: ArmConfig | None = None) -> ResolvedSystem:
    """Resolve ``cfg`` (the system of ``arm``, when it is one) for ``steps`` steps (default
    ``system.steps``); checks Theorem 1."""
    k_steps = steps if steps is not None else cfg.system.steps
    plant = plant_for(cfg)
    periods = [cfg.period_of(entry) for entry in cfg.supervisor.profile]
    decisions: dict[int, Decision] = {}
    for m, entry in zip(periods, cfg.supervisor.profile, strict=True):
        later = Decision(sigma=entry.sigma, x_leader=cfg.reference_of(entry), k_fb=entry.k_fb)
        decisions[m] = decisions.get(m, Decision()).then(later)
    last_m = (k_steps - 1) // cfg.system.M
    used = {m: d for m, d in sorted(decisions.items()) if m <= last_m}
    sigmas = {d.sigma for d in used.values() if d.sigma is not None}
    gains = {cfg.control.k_fb} | {d.k_fb for d in used.values() if d.k_fb is not None}
    w_max = plant.max_abs_gain(k_steps)
    topo = topology(cfg.control.topology)
    checks = [check_gain(g, w_max, topo, sigmas) for g in sorted(gains)]
    worst = max(checks, key=lambda c: c.k_fb * c.max_degree)
    # where each gain comes from, for a refusal that names file and key
    where = {cfg.control.k_fb: "control.k_fb"}
    late: list[str] = []
    for i, (m, entry) in enumerate(zip(periods, cfg.supervisor.profile, strict=True)):
        if m > last_m and steps is None:  # (a shorter run asked for leaves them out knowingly)
            late.append(
                f"{cfg.source}: supervisor.profile[{i}] is for period m = {m}, after the run's "
                f"last one (m = {last_m}, K = {k_steps}): never applied"
            )
        elif entry.k_fb is not None:
            where.setdefault(entry.k_fb, f"supervisor.profile[{i}].k_fb")
    warnings: list[str] = []
    for c in checks:
        try:
            w = require_gain(c, allow_violation=cfg.control.allow_unstable_gain)
        except GainBoundError as e:
            key = where.get(c.k_fb, "control.k_fb")
            raise GainBoundError(
                f"{cfg.source}: {key} = {c.k_fb:g}: {e}",
                bound=e.bound,
                source=cfg.source,
                key=key,
            ) from None
        if w:
            warnings.append(w)
    warnings += late
    if cfg.control.scheduler == PaperScheduler.name:
        warnings += PaperScheduler.traversal_warnings(cfg.system.N, cfg.system.M, sigmas)
    return ResolvedSystem(
        config=cfg,
        steps=k_steps,
        decisions=used,
        gain_check=worst,
        warnings=tuple(warnings),
        arm=arm,
    )


def resolve_arms(cfg: Config, steps: int | None = None) -> dict[str, ResolvedSystem]:
    """Every gateway's system, by gateway name, each resolved once: the arms of a three-phase
    config (:func:`arm_config`), or the config itself as gateway :data:`GATEWAY`."""
    if not cfg.arms:
        return {GATEWAY: resolve(cfg, steps)}
    return {arm.name: resolve(arm_config(cfg, arm, steps), steps, arm) for arm in cfg.arms}
