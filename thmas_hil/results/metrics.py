"""A run's metrics without its trajectory: what the compiled kernel measures on the fly
(memory O(N), or O(K) with the error curves); ``Trajectory.metrics`` is their numpy reference
on a kept trajectory."""

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

_LABELS = {
    "steps": "steps K",
    "final_error": "final consensus error max|x_i - x_L|",
    "final_rms_error": "final RMS error",
    "tail_max_error": "max error over the last window (limit cycle)",
    "tolerance": "settling band",
    "settling_step": "settling step",
    "duty_min": "duty min (time active / K)",
    "duty_max": "duty max",
    "switches_total": "switching events, all followers",
    "switches_max": "switching events, busiest follower",
}
_IN_UNITS = {"final_error", "final_rms_error", "tail_max_error", "tolerance"}


def default_tolerance(quantised: bool, w: float, x_leader_final: float) -> float:
    """The settling band: 1.5 w when quantised (the limit cycle is about w wide), else
    1e-3 |x_L(K)|."""
    return 1.5 * w if quantised else 1e-3 * max(abs(x_leader_final), 1e-12)


def switch_band(max_abs_x_leader: float) -> float:
    """Continuous runs: a step that moves a state by at most this (state units; 1e-5 of
    max |x_L|, well above the float32 rounding of the frames) is no switching event."""
    return 1e-5 * max(max_abs_x_leader, 1e-12)


def settling_after(last_outside: int | None, steps: int) -> int | None:
    """The settling step, from the last k (0..K) whose consensus error is outside the band:
    the step after it; 0 when none is; ``None`` (not settled) when x(K) itself is."""
    if last_outside is None:
        return 0
    return None if last_outside == steps else last_outside + 1


def tail_length(steps: int, M: int) -> int:
    """The final window over which limit cycles are measured: max(2M, K/10) steps (at least
    x(K) itself)."""
    return max(1, min(steps, max(2 * M, steps // 10)))


@dataclass
class RunMetrics:
    """The headline figures of a K-step run and the per-follower counts behind them.

    ``error`` / ``rms`` (max_i and RMS of x_i(k) - x_L(k), k = 0..K) are ``None`` unless asked
    for; ``tail_rms`` is the RMS of x_i - x_L over the final window (all followers, all its
    steps; :meth:`Trajectory.tail`).
    """

    steps: int
    tolerance: float
    settling_step: int | None
    final_error: float
    final_rms_error: float
    tail_max_error: float
    tail_rms: float
    active_steps: NDArray[np.int64]
    activations: NDArray[np.int64]
    switches: NDArray[np.int64]
    error: NDArray[np.float64] | None = None
    rms: NDArray[np.float64] | None = None

    def duty(self) -> NDArray[np.float64]:
        """Fraction of the K steps each follower was active (NaN for a run of no steps)."""
        if not self.steps:
            return np.full(self.active_steps.shape, np.nan)
        return self.active_steps / self.steps

    def summary(self) -> dict[str, float | int | None]:
        duty = self.duty()
        return {
            "steps": self.steps,
            "final_error": self.final_error,
            "final_rms_error": self.final_rms_error,
            "tail_max_error": self.tail_max_error,
            "tolerance": self.tolerance,
            "settling_step": self.settling_step,
            "duty_min": float(duty.min()),
            "duty_max": float(duty.max()),
            "switches_total": int(self.switches.sum()),
            "switches_max": int(self.switches.max()),
        }

    def table(self, config: dict[str, Any] | None = None) -> str:
        """The summary as an aligned two-column text table, in the plant's unit (V for an MMC)
        and with times beside steps when ``config`` (the resolved config) is given."""
        width = max(len(v) for v in _LABELS.values())
        cfg = config or {}
        ts = cfg.get("system", {}).get("Ts")
        unit = " V" if cfg.get("plant", {}).get("kind") == "mmc" else ""
        lines = []
        for key, value in self.summary().items():
            if value is None:
                text = "not settled"
            elif isinstance(value, float):
                text = f"{value:.6g}" + (unit if key in _IN_UNITS else "")
            else:
                text = str(value)
            if key in ("steps", "settling_step") and isinstance(value, int) and ts:
                text += f" (t = {value * ts * 1e3:.6g} ms)"
            lines.append(f"{_LABELS[key]:<{width}}  {text}")
        return "\n".join(lines)
