"""Process hygiene for long and real-time runs.

glibc gives every thread that allocates its own malloc arena (up to 8 per core) and seldom
gives their memory back: Zenoh's and python-can's worker threads made a gateway's resident
memory grow in steps of several MB under a command flood, and the .rrd recorder's over hours.
Two arenas (as ``MALLOC_ARENA_MAX=2`` would) keep it flat at no measurable cost here.
"""

import ctypes
import ctypes.util
import os

#: glibc's mallopt parameter M_ARENA_MAX
_M_ARENA_MAX = -8


def bound_malloc_arenas(arenas: int = 2) -> bool:
    """Limit glibc to ``arenas`` malloc arenas for this process (before threads start);
    ``False`` where there is no glibc or ``MALLOC_ARENA_MAX`` is set already (it wins)."""
    if "MALLOC_ARENA_MAX" in os.environ:
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        return bool(libc.mallopt(_M_ARENA_MAX, arenas))
    except (OSError, AttributeError):
        return False
