"""The messages the apps exchange (over Zenoh, or in one process): per-step telemetry, events
and supervisor commands. Plain data; their wire encodings are in :mod:`thmas_hil.link.wire`.
"""

from dataclasses import dataclass, field
from enum import Enum, IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray


class Level(IntEnum):
    DEBUG = 10
    INFO = 20
    WARNING = 30
    ERROR = 40


@dataclass(frozen=True)
class Event:
    """Something that happened at step ``k`` (module lost, command refused, bus error...)."""

    k: int
    level: Level
    kind: str
    text: str
    data: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        return f"k={self.k} {self.level.name.lower()} {self.kind}: {self.text}"


@dataclass(frozen=True)
class StepTelemetry:
    """What the gateway knows at the end of step k.

    ``x`` holds x_i(k) as the modules reported it (NaN: no answer), ``n_prev`` the inputs they
    applied in step k-1 (carried by the same frames), ``active`` the module ids of q(k),
    ``wall`` the gateway's clock (s since the epoch) when the step ended.
    """

    k: int
    m: int
    sigma: int
    x_leader: float
    x: NDArray[np.float64]
    n_prev: NDArray[np.int8]
    active: tuple[int, ...]
    alive: tuple[int, ...]
    wall: float = 0.0
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def error(self) -> float:
        """max_i |x_i(k) - x_L(k)| over the modules that answered."""
        d = np.abs(self.x - self.x_leader)
        return float(np.nanmax(d)) if np.any(np.isfinite(d)) else float("nan")

    @property
    def rms_error(self) -> float:
        d = self.x - self.x_leader
        d = d[np.isfinite(d)]
        return float(np.sqrt(np.mean(d**2))) if d.size else float("nan")


class Action(Enum):
    START = "start"
    STOP = "stop"
    SAFE = "safe"


@dataclass(frozen=True)
class Command:
    """What the higher layer asks for (``None``: unchanged). ``x_leader`` is x_L directly;
    ``v_c_sum_ref`` (MMC) is turned into x_L = v_C_sum_ref / N (eq. 29). ``m``: the period
    whose boundary k = mM it is meant for (``None``: the next one)."""

    sigma: int | None = None
    x_leader: float | None = None
    v_c_sum_ref: float | None = None
    k_fb: float | None = None
    action: Action | None = None
    m: int | None = None
    id: int = 0
    source: str = "profile"
