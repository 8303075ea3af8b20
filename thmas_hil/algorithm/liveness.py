"""Which modules are alive, as opendbc's staleness rules and CANopen heartbeats do it: a module
that misses its state ``lost_after`` steps in a row is lost; a lost one that answers
``rejoin_after`` steps in a row is back."""

from dataclasses import dataclass


@dataclass
class _Module:
    alive: bool = True
    misses: int = 0
    streak: int = 0


class Liveness:
    """Per-module miss / answer streaks and the resulting alive set."""

    def __init__(self, ids: list[int], lost_after: int, rejoin_after: int) -> None:
        self.lost_after = lost_after
        self.rejoin_after = rejoin_after
        self._m = {i: _Module() for i in ids}

    @property
    def alive(self) -> list[int]:
        return [i for i, m in self._m.items() if m.alive]

    def is_alive(self, module: int) -> bool:
        return self._m[module].alive

    def update(self, answered: set[int]) -> tuple[list[int], list[int]]:
        """Record one step's answers; returns (newly lost, newly rejoined)."""
        lost, back = [], []
        for i, m in self._m.items():
            if i in answered:
                m.misses = 0
                m.streak += 1
                if not m.alive and m.streak >= self.rejoin_after:
                    m.alive = True
                    back.append(i)
            else:
                m.streak = 0
                m.misses += 1
                if m.alive and m.misses >= self.lost_after:
                    m.alive = False
                    lost.append(i)
        return lost, back
