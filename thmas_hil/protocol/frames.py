"""Typed frames of ``thmas.dbc``: one dataclass per message, fields named after its signals
(lower case) plus ``module`` for per-module messages, holding the values as on the wire
(step counters mod 4096, alive counters mod 16)."""

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np

from thmas_hil.protocol.codes import FaultCode, NmtCommand, NmtState, TopologyCode

__all__ = [
    "ALIVE_MODULO",
    "FRAME_TYPES",
    "GAIN_MAX",
    "K_MODULO",
    "MASK_BITS",
    "MAX_MODULES",
    "MAX_NODES",
    "M_MODULO",
    "PER_MODULE",
    "Emcy",
    "FaultCode",
    "Frame",
    "Gain",
    "Heartbeat",
    "Nmt",
    "NmtCommand",
    "NmtState",
    "Reference",
    "Safe",
    "SdoRequest",
    "SdoResponse",
    "State",
    "Sync",
    "TopologyCode",
    "active_ids",
    "gain_refusal",
    "sync_frames",
    "topology_code",
    "topology_name",
]

#: the most modules a simulated system has (REF.SIGMA and GAIN.N_FOLLOWERS carry up to this)
MAX_MODULES = 512
#: CANopen node-IDs of one network (one bus): a system on a bus has N + can.id_offset <= this
MAX_NODES = 127
K_MODULO = 4096
ALIVE_MODULO = 16
#: REF carries m mod this
M_MODULO = 256
#: modules per SYNC segment (the rest of the frame is segment, k and the E2E CRC)
MASK_BITS = 40


def topology_code(name: str) -> TopologyCode:
    """GAIN.TOPOLOGY's code of a topology (``bidirectional-ring`` -> BIDIRECTIONAL_RING)."""
    return TopologyCode[name.upper().replace("-", "_")]


def topology_name(code: int) -> str:
    """The topology a GAIN.TOPOLOGY code names (what :func:`thmas_hil.algorithm.topology.
    topology` takes)."""
    return TopologyCode(code).name.lower().replace("_", "-")


@dataclass(slots=True)
class Sync:
    """Step k's active set, one 40-module segment of it."""

    MESSAGE: ClassVar[str] = "SYNC"
    segment: int
    k: int
    active_mask: int


@dataclass(slots=True)
class Nmt:
    """CiA 301 NMT: a command to a node (its node-ID, 0 = every node on the bus)."""

    MESSAGE: ClassVar[str] = "NMT"
    command: NmtCommand
    node: int


@dataclass(slots=True)
class Safe:
    """Enter safe state: module ``target`` of this system, 0 = all of them."""

    MESSAGE: ClassVar[str] = "SAFE"
    target: int


@dataclass(slots=True)
class Reference:
    """The higher layer's decisions in force: x_L (eq. 3), m and sigma(m) (eq. 6)."""

    MESSAGE: ClassVar[str] = "REF"
    x_l: float
    m: int
    sigma: int
    alive: int


@dataclass(slots=True)
class Gain:
    """Consensus protocol parameters (eq. 23)."""

    MESSAGE: ClassVar[str] = "GAIN"
    k_fb: float
    n_followers: int
    topology: TopologyCode
    quantised: bool
    alive: int


@dataclass(slots=True)
class Emcy:
    """CiA 301 emergency of one module: a fault begins (or ends: ``error_code`` NONE)."""

    MESSAGE: ClassVar[str] = "EMCY"
    module: int
    error_code: FaultCode
    error_register: int
    nmt_state: NmtState
    k: int
    alive: int


@dataclass(slots=True)
class Heartbeat:
    """CiA 301 boot-up (BOOT_UP) and heartbeat of one module."""

    MESSAGE: ClassVar[str] = "HEARTBEAT"
    module: int
    state: NmtState


@dataclass(slots=True)
class _Sdo:
    """One CiA 301 SDO frame of module ``module``'s server (expedited: the command specifier,
    the object, up to 4 data bytes)."""

    module: int
    command: int
    index: int
    subindex: int
    data: int


@dataclass(slots=True)
class SdoRequest(_Sdo):
    """A client's request to the server."""

    MESSAGE: ClassVar[str] = "SDO_REQUEST"


@dataclass(slots=True)
class SdoResponse(_Sdo):
    """The server's answer."""

    MESSAGE: ClassVar[str] = "SDO_RESPONSE"


@dataclass(slots=True)
class State:
    """x_i(k) of one module, with the input it applied in step k-1."""

    MESSAGE: ClassVar[str] = "STATE"
    module: int
    x: float
    k: int
    n_applied: int
    operational: bool
    safe: bool
    fault: bool
    alive: int


Frame = Nmt | Emcy | State | Sync | Reference | Gain | Safe | SdoResponse | SdoRequest | Heartbeat
#: by ID, as the DBC lists them
FRAME_TYPES: tuple[type[Frame], ...] = (
    Nmt, Emcy, State, Sync, Reference, Gain, Safe, SdoResponse, SdoRequest, Heartbeat,
)  # fmt: skip
PER_MODULE: tuple[type[Frame], ...] = (Emcy, State, SdoResponse, SdoRequest, Heartbeat)
#: the frames a gateway sends
GATEWAY_SENDS: tuple[type[Frame], ...] = (Sync, Reference, Gain, Safe)
#: what a gateway hears of the boards
GATEWAY_HEARS: tuple[type[Frame], ...] = (State, Emcy, Heartbeat)
#: what boards hear: NMT, the gateway's frames, all STATEs and their SDO requests
BOARDS_HEAR: tuple[type[Frame], ...] = (Nmt, Sync, Reference, Gain, Safe, State, SdoRequest)


#: GAIN.K_FB is a float32: a gain it carries is a normal float32 within the DBC's range
GAIN_MAX = 1.0e6


def gain_refusal(k_fb: float) -> str | None:
    """Why GAIN cannot carry ``k_fb`` as it is (``None`` when it can): the boards would use a
    different number (1e-320 becomes 0.0 in float32; beyond the DBC's range it is refused)."""
    f32 = np.float32(k_fb) if math.isfinite(k_fb) and abs(k_fb) <= GAIN_MAX else None
    if f32 is None or f32 < np.finfo(np.float32).tiny:
        return (
            f"k_fb = {k_fb!r}: GAIN carries a float32 between "
            f"{float(np.finfo(np.float32).tiny):.3g} and {GAIN_MAX:g}"
        )
    return None


def sync_frames(k: int, active_ids: list[int] | tuple[int, ...], n_modules: int) -> list[Sync]:
    """The SYNC segments of step k for the active module ids (1-based)."""
    segments = -(-n_modules // MASK_BITS)
    masks = [0] * segments
    for module in active_ids:
        s, bit = divmod(module - 1, MASK_BITS)
        masks[s] |= 1 << bit
    kk = k % K_MODULO
    return [Sync(segment=s, k=kk, active_mask=mask) for s, mask in enumerate(masks)]


def active_ids(segments: list[Sync]) -> list[int]:
    """Module ids (sorted) set in a step's SYNC segments."""
    return list(_ids_of(tuple((seg.segment, seg.active_mask) for seg in segments)))


@lru_cache(maxsize=4096)
def _ids_of(masks: tuple[tuple[int, int], ...]) -> tuple[int, ...]:
    """Every board of a rack decodes the same SYNC: the set is worked out once."""
    out = []
    for segment, segment_mask in masks:
        base = segment * MASK_BITS + 1
        mask = segment_mask
        while mask:
            low = mask & -mask
            out.append(base + low.bit_length() - 1)
            mask ^= low
    return tuple(sorted(out))
