"""Process hygiene for long and real-time runs.

glibc gives every thread that allocates its own malloc arena (up to 8 per core) and seldom
gives their memory back: Zenoh's and python-can's worker threads made a gateway's resident
memory grow in steps of several MB under a command flood, and the .rrd recorder's over hours.
Two arenas (as ``MALLOC_ARENA_MAX=2`` would) keep it flat at no measurable cost here.
"""

import ctypes
import ctypes.util
import os
from functools import cache

#: glibc's mallopt parameter M_ARENA_MAX
_M_ARENA_MAX = -8


@cache
def libc() -> ctypes.CDLL | None:
    """The C library (errno kept for the caller), or ``None`` where there is none."""
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True) if name else None
    except OSError:
        return None


def bound_malloc_arenas(arenas: int = 2) -> bool:
    """Limit glibc to ``arenas`` malloc arenas for this process (before threads start);
    ``False`` where there is no glibc or ``MALLOC_ARENA_MAX`` is set already (it wins)."""
    c = libc()
    if "MALLOC_ARENA_MAX" in os.environ or c is None:
        return False
    try:
        return bool(c.mallopt(_M_ARENA_MAX, arenas))
    except AttributeError:
        return False
