"""Fault injection for emulated boards (tests and demos), from ``modules.faults`` in the config.

Measurement faults (stuck, noise, offset) change what the board measures, reports and uses;
link faults (dropout, late, corrupt) change the frames it sends. Each fault is active for the
board's steps [from_step, to_step).
"""

import random
import struct
from dataclasses import dataclass

import can

from thmas_hil.config import FaultConfig


@dataclass
class FaultCounters:
    dropped: int = 0
    delayed: int = 0
    corrupted: int = 0


class FaultInjector:
    """The faults of one module."""

    def __init__(self, faults: list[FaultConfig]) -> None:
        self.faults = faults
        self.counters = FaultCounters()
        self._rng = {id(f): random.Random(f.seed) for f in faults}
        self._stuck: dict[int, float] = {}
        #: per ID, the last frame put on the bus, if it went out unmodified (what a replay
        #: resends, so that a receiver has seen it and must reject the copy)
        self._last_good: dict[int, can.Message | None] = {}

    @staticmethod
    def _on(f: FaultConfig, step: int) -> bool:
        return f.from_step <= step and (f.to_step is None or step < f.to_step)

    def measure(self, x: float, step: int) -> float:
        """What the board measures of its true state x at its step ``step``."""
        for f in self.faults:
            if not self._on(f, step):
                self._stuck.pop(id(f), None)
                continue
            if f.kind == "stuck":
                x = self._stuck.setdefault(id(f), x)
            elif f.kind == "offset":
                x += f.value
            elif f.kind == "noise":
                x += self._rng[id(f)].gauss(0.0, f.value)
        return x

    def outgoing(self, msg: can.Message, step: int) -> tuple[can.Message | None, float]:
        """The frame to send (``None``: dropped) and how late (s)."""
        delay = 0.0
        out = msg
        for f in self.faults:
            if not self._on(f, step):
                continue
            if f.kind == "dropout":
                self.counters.dropped += 1
                return None, 0.0
            if f.kind == "late":
                delay = max(delay, f.delay)
            elif f.kind == "corrupt" and self._rng[id(f)].random() < f.probability:
                out = self._corrupt(msg, self._rng[id(f)])
        if delay > 0:
            self.counters.delayed += 1
        self._last_good[msg.arbitration_id] = msg if out is msg else None
        return out, delay

    def _corrupt(self, msg: can.Message, rng: random.Random) -> can.Message:
        """A frame a receiver must reject: truncated, a NaN in its first float, or resent."""
        self.counters.corrupted += 1
        data = bytearray(msg.data)
        how = rng.choice(("truncate", "nan", "replay"))
        previous = self._last_good.get(msg.arbitration_id)
        if how == "replay" and previous is not None:
            data = bytearray(previous.data)
        elif how == "nan":
            data[0:4] = struct.pack("<f", float("nan"))
        else:
            data = data[: rng.randrange(len(data))]
        return can.Message(
            arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False
        )
