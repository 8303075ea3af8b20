"""Events the apps report (module lost / rejoined, commands applied / refused, bus errors...)."""

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any


class Level(IntEnum):
    DEBUG = 10
    INFO = 20
    WARNING = 30
    ERROR = 40


@dataclass(frozen=True)
class Event:
    """Something that happened at step ``k``."""

    k: int
    level: Level
    kind: str
    text: str
    data: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        return f"k={self.k} {self.level.name.lower()} {self.kind}: {self.text}"
