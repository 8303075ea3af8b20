"""The plant model, written once: what an applied input does to a follower's state (eq. 2).

x_i(k+1) = x_i(k) + w(k) q_i(k) u_i(k). For the integrator (the paper's eq. 2) and the pump
(flow follows the armature current with the pump constant, eq. 31) w is constant. For the
MMC's full-bridge submodule (Sec. 4.1) w(k) = i_arm(k) N T_s / C with i_arm(k) = i_dc +
i_ac sin(2 pi f_ac k T_s + phase); the board inserts its capacitor with polarity
n sign(i_arm), so the voltage moves by |w(k)| n whichever way the arm current flows.

The simulator, the emulated boards and :mod:`thmas_hil.system` (Theorem 1's w) all use the
one built from the config by :func:`thmas_hil.system.plant_for`; one plant serves N
followers at once or one board alone.
"""

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
#: steps of w(k) evaluated at a time, and at most (see :meth:`Plant.max_abs_gain`)
CHUNK = 1 << 20
EXACT_STEPS = 64 * CHUNK


@dataclass(frozen=True)
class Plant:
    """w(k) = (i_dc + i_ac sin(omega k T_s + phase)) * scale; for the integrator and the pump
    i_dc = w, i_ac = 0, scale = 1."""

    i_dc: float
    scale: float = 1.0
    i_ac: float = 0.0
    omega: float = 0.0
    Ts: float = 0.0
    phase: float = 0.0

    def current(self, k: ArrayLike) -> FloatArray:
        """i_dc + i_ac sin(omega k T_s + phase) at steps ``k``: for an MMC the arm current
        i_arm(k) (A)."""
        ks = np.asarray(k)
        i_arm = self.i_dc + self.i_ac * np.sin(self.omega * (ks * self.Ts) + self.phase)
        return np.asarray(i_arm, dtype=np.float64)

    def gain(self, k: ArrayLike) -> FloatArray:
        """Signed input gain w(k) at steps ``k`` (for an MMC, the arm current's sign)."""
        ks = np.asarray(k)
        if self.i_ac == 0.0:
            return np.full(ks.shape, self.i_dc * self.scale)
        return np.asarray(self.current(ks) * self.scale, dtype=np.float64)

    def max_abs_gain(self, steps: int) -> float:
        """max |w(k)| over k = 0..steps-1 (Theorem 1's w), taken a chunk of steps at a time
        (the same number as over all of them at once, in bounded memory); past
        :data:`EXACT_STEPS` steps of an AC current, its bound |i_dc| + |i_ac| times the scale
        (which the steps then come as close to as float64 tells apart)."""
        if self.i_ac == 0.0:
            return abs(self.i_dc * self.scale)
        if steps > EXACT_STEPS:
            return (abs(self.i_dc) + abs(self.i_ac)) * abs(self.scale)
        best = 0.0
        for start in range(0, steps, CHUNK):
            ks = np.arange(start, min(start + CHUNK, steps))
            best = max(best, float(np.max(np.abs(self.gain(ks)))))
        return best

    def abs_gain(self, k: int) -> float:
        """|w(k)|, the state's move per unit of applied input at step k."""
        if self.i_ac == 0.0:
            return abs(self.i_dc * self.scale)
        return abs(float(self.gain(k)))

    def step(self, x: FloatArray | float, applied: FloatArray | float, k: int) -> FloatArray:
        """x(k+1) = x(k) + |w(k)| applied, eq. (2) (applied: u_i or n_i, 0 when inactive)."""
        move: FloatArray = np.multiply(self.abs_gain(k), applied)
        move += x
        return move
