"""Which modules are alive, as opendbc's staleness rules and CANopen heartbeats do it: a module
that misses its state ``lost_after`` steps in a row is lost; a lost one that answers
``rejoin_after`` steps in a row is back."""

from array import array

#: a streak stops counting here (its arrays are int32; only up to lost_after / rejoin_after
#: matters)
CAP = 1 << 30


class Liveness:
    """Per-module miss / answer streaks and the resulting alive set, in arrays by module id
    (0 unused) that a loop in C updates too (``apps/c/thmas_loop.c``)."""

    def __init__(self, ids: list[int], lost_after: int, rejoin_after: int) -> None:
        self.lost_after = lost_after
        self.rejoin_after = rejoin_after
        self.ids = sorted(ids)
        size = max(self.ids, default=0) + 1
        self.flags = array("B", bytes(size))
        for i in self.ids:
            self.flags[i] = 1
        self.misses = array("i", bytes(4 * size))
        self.streak = array("i", bytes(4 * size))

    @property
    def alive(self) -> list[int]:
        return [i for i in self.ids if self.flags[i]]

    def is_alive(self, module: int) -> bool:
        return bool(self.flags[module])

    def update(self, answered: set[int]) -> tuple[list[int], list[int]]:
        """Record one step's answers; returns (newly lost, newly rejoined)."""
        lost, back = [], []
        flags, misses, streak = self.flags, self.misses, self.streak
        for i in self.ids:
            if i in answered:
                misses[i] = 0
                streak[i] = n = min(streak[i] + 1, CAP)
                if not flags[i] and n >= self.rejoin_after:
                    flags[i] = 1
                    back.append(i)
            else:
                streak[i] = 0
                misses[i] = n = min(misses[i] + 1, CAP)
                if flags[i] and n >= self.lost_after:
                    flags[i] = 0
                    lost.append(i)
        return lost, back
