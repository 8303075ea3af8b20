"""Nearest-level modulation of an MMC arm: how many modules the higher layer inserts.

Each period m the supervisor sets sigma_arm(m) = round(v_arm(t_m) / v_module), clipped to
1..N_alive, so the arm's voltage follows its reference in steps of one module (nearest-level
modulation, as in S. Debnath, J. Qin, B. Bahrani, M. Saeedifard and P. Barbosa, "Operation,
control, and applications of the modular multilevel converter: a review", IEEE Trans. Power
Electron. 30(1), 2015, and M. Perez, S. Bernet, J. Rodriguez, S. Kouro and R. Lizana, "Circuit
topologies, modeling, control schemes, and applications of modular multilevel converters",
same issue). The arm references, with v_ac(t) = V_ac sin(2 pi f_ac t + theta_leg):
upper arm V_dc / 2 - v_ac(t), lower arm V_dc / 2 + v_ac(t). The decision for period m is taken
for t_m = m M T_s, the start of the period (eqs. 3-6).
"""

import math


def arm_voltage(t: float, v_dc: float, v_ac: float, f_ac: float, leg: float, upper: bool) -> float:
    """The arm's voltage reference at ``t`` (``leg``: the leg's phase, degrees)."""
    ac = v_ac * math.sin(2 * math.pi * f_ac * t + math.radians(leg))
    return v_dc / 2 - ac if upper else v_dc / 2 + ac


def nearest_level(v_arm: float, v_module: float, n_alive: int) -> int:
    """sigma = the number of modules whose voltages sum nearest to ``v_arm``, in 1..n_alive."""
    return min(max(round(v_arm / v_module), 1), n_alive)
