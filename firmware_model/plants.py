"""Plant models of a module board: what one applied input does to the module's state.

Selected by ``plant.kind`` in the config; the simulator's w(k) comes from the same config
(:func:`thmas_hil.system.input_gain`), so a board and the simulator move alike bit for bit.
"""

import math
from abc import ABC, abstractmethod

from thmas_hil.config import Config, MmcPlant


class Plant(ABC):
    """x(k+1) = f(x(k), applied input, k) for one module."""

    @abstractmethod
    def step(self, x: float, applied: float, k: int) -> float:
        """The state after applying ``applied`` (n_i or u_i) during step k."""


class Integrator(Plant):
    """The paper's single integrator x(k+1) = x(k) + w u(k) (eq. 2); also the pump, whose flow
    follows the armature current with the pump constant w (eq. 31)."""

    def __init__(self, w: float) -> None:
        self.w = w

    def step(self, x: float, applied: float, k: int) -> float:
        return x + self.w * applied


class MmcSubmodule(Plant):
    """Full-bridge submodule capacitor: v(k+1) = v(k) + w(k) n_ins with w(k) = i_arm(k) N Ts / C
    (Sec. 4.1). The board inserts the capacitor with polarity n_ins = n sign(i_arm), so the
    requested direction n is obtained whichever way the arm current flows."""

    def __init__(self, cfg: Config, plant: MmcPlant) -> None:
        self.i_dc, self.i_ac = plant.i_arm, plant.i_ac
        self.omega = 2 * math.pi * plant.f_ac
        self.Ts = cfg.system.Ts
        self.scale = cfg.system.N * cfg.system.Ts / plant.C

    def arm_current(self, k: int) -> float:
        return self.i_dc + self.i_ac * math.sin(self.omega * (k * self.Ts))

    def step(self, x: float, applied: float, k: int) -> float:
        i_arm = self.arm_current(k)
        inserted = applied * math.copysign(1.0, i_arm) if i_arm != 0.0 else 0.0
        return x + (i_arm * self.scale) * inserted


def plant_for(cfg: Config) -> Plant:
    """The plant model ``cfg.plant`` describes."""
    if isinstance(cfg.plant, MmcPlant):
        return MmcSubmodule(cfg, cfg.plant)
    return Integrator(cfg.plant.w)
