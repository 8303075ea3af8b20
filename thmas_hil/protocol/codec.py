"""Encode typed frames to ``can.Message`` and decode them back, with cantools and the DBC.

The frame layouts live only in ``thmas.dbc``; this module adds the ID layout (per-module IDs =
base + module id, everything shifted by ``id_offset``) and the checks a receiver needs:
unknown ID, wrong length or format, non-finite or out-of-range values.
"""

import math
from dataclasses import dataclass, fields
from enum import Enum
from functools import cache
from pathlib import Path
from typing import Any, get_type_hints

import can
import cantools

from thmas_hil.errors import FrameError, ProtocolError
from thmas_hil.protocol import dbc_path
from thmas_hil.protocol.frames import FRAME_TYPES, PER_MODULE, Frame

MAX_MODULES = 512
MAX_STANDARD_ID = 0x7FF


class RejectReason(Enum):
    """Why a received frame was dropped (each is counted separately)."""

    UNKNOWN_ID = "unknown_id"
    WRONG_LENGTH = "wrong_length"
    WRONG_FORMAT = "wrong_format"
    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    REPEATED_ALIVE = "repeated_alive"
    STALE_ALIVE = "stale_alive"
    STALE_STEP = "stale_step"


@dataclass(frozen=True)
class Rejected:
    """One dropped frame: why, and what it was."""

    reason: RejectReason
    arbitration_id: int
    data: bytes
    detail: str

    def __str__(self) -> str:
        return (
            f"{self.reason.value}: id 0x{self.arbitration_id:03X} "
            f"data [{self.data.hex(' ')}]: {self.detail}"
        )


@cache
def database(path: Path | None = None) -> Any:
    """The DBC loaded with cantools (once per path)."""
    return cantools.database.load_file(str(path or dbc_path()), strict=True)


@dataclass(frozen=True)
class _Layout:
    cls: type[Frame]
    message: Any
    fields: tuple[tuple[str, str, Any], ...]  # (field, signal, converter)
    limits: tuple[tuple[str, float, float, bool], ...]  # (signal, min, max, is_float)


class Codec:
    """Frames <-> ``can.Message`` for a system of ``n_modules`` modules.

    Parameters
    ----------
    n_modules : int
        N; per-module frames of ids outside 1..N are unknown IDs.
    id_offset : int
        Added to every ID so systems sharing a bus never collide.
    """

    def __init__(self, n_modules: int, id_offset: int = 0, dbc: Path | None = None) -> None:
        if not 1 <= n_modules <= MAX_MODULES:
            raise ProtocolError(f"n_modules = {n_modules} outside 1..{MAX_MODULES}")
        self.n_modules = n_modules
        self.id_offset = id_offset
        db = database(dbc)
        self._layouts: dict[type[Frame], _Layout] = {}
        self._by_id: dict[int, tuple[_Layout, int]] = {}
        for cls in FRAME_TYPES:
            msg = db.get_message_by_name(cls.MESSAGE)
            hints = get_type_hints(cls)
            flds = tuple(
                (f.name, f.name.upper(), hints[f.name]) for f in fields(cls) if f.name != "module"
            )
            limits = tuple(
                (s.name, float(s.minimum), float(s.maximum), bool(s.is_float)) for s in msg.signals
            )
            layout = _Layout(cls, msg, flds, limits)
            self._layouts[cls] = layout
            modules = range(1, n_modules + 1) if cls in PER_MODULE else range(1)
            for module in modules:
                self._by_id[self._check_id(msg.frame_id + module + id_offset)] = (layout, module)

    @staticmethod
    def _check_id(frame_id: int) -> int:
        if not 0 <= frame_id <= MAX_STANDARD_ID:
            raise ProtocolError(
                f"frame ID 0x{frame_id:X} does not fit 11 bits: lower "
                "can.id_offset or the number of modules"
            )
        return frame_id

    def frame_id(self, cls: type[Frame], module: int = 0) -> int:
        """The arbitration ID of ``cls`` (for ``module`` if per-module)."""
        return int(self._layouts[cls].message.frame_id) + module + self.id_offset

    def ids(self, *classes: type[Frame]) -> list[int]:
        """Every arbitration ID the given frame types use in this system."""
        return sorted(i for i, (lay, _) in self._by_id.items() if lay.cls in classes)

    def encode(self, frame: Frame) -> can.Message:
        """``frame`` as a classic CAN data frame; values outside the DBC raise ProtocolError."""
        lay = self._layouts[type(frame)]
        values: dict[str, float] = {}
        for name, signal, _ in lay.fields:
            values[signal] = getattr(frame, name)
        for signal, lo, hi, is_float in lay.limits:
            v = values[signal]
            if (is_float and not math.isfinite(v)) or not lo <= v <= hi:
                raise ProtocolError(
                    f"{lay.message.name}.{signal} = {v!r} outside the DBC range [{lo:g}, {hi:g}]"
                )
        module = getattr(frame, "module", 0)
        return can.Message(
            arbitration_id=self.frame_id(type(frame), module),
            data=lay.message.encode(values, strict=False),
            is_extended_id=False,
        )

    def decode(self, msg: can.Message) -> Frame:
        """The typed frame in ``msg``; raises :class:`FrameError` saying why it is rejected."""
        data = bytes(msg.data)
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            kind = (
                "extended ID"
                if msg.is_extended_id
                else "remote frame"
                if msg.is_remote_frame
                else "error frame"
                if msg.is_error_frame
                else "CAN FD frame"
            )
            raise FrameError(
                Rejected(
                    RejectReason.WRONG_FORMAT,
                    msg.arbitration_id,
                    data,
                    f"{kind}; the protocol uses classic data frames",
                )
            )
        try:
            lay, module = self._by_id[msg.arbitration_id]
        except KeyError:
            raise FrameError(
                Rejected(
                    RejectReason.UNKNOWN_ID,
                    msg.arbitration_id,
                    data,
                    "no frame of this system has this ID",
                )
            ) from None
        if len(data) != lay.message.length:
            raise FrameError(
                Rejected(
                    RejectReason.WRONG_LENGTH,
                    msg.arbitration_id,
                    data,
                    f"{lay.message.name} has {len(data)} bytes; expected {lay.message.length}",
                )
            )
        values = lay.message.decode(data, decode_choices=False)
        for signal, lo, hi, is_float in lay.limits:
            v = values[signal]
            if is_float and not math.isfinite(v):
                raise FrameError(
                    Rejected(
                        RejectReason.NON_FINITE,
                        msg.arbitration_id,
                        data,
                        f"{lay.message.name}.{signal} = {v}",
                    )
                )
            if not lo <= v <= hi:
                raise FrameError(
                    Rejected(
                        RejectReason.OUT_OF_RANGE,
                        msg.arbitration_id,
                        data,
                        f"{lay.message.name}.{signal} = {v:g} outside [{lo:g}, {hi:g}]",
                    )
                )
        try:
            kwargs = {name: conv(values[signal]) for name, signal, conv in lay.fields}
        except ValueError as e:  # an integer that is in range but not a defined choice
            raise FrameError(
                Rejected(
                    RejectReason.OUT_OF_RANGE, msg.arbitration_id, data, f"{lay.message.name}: {e}"
                )
            ) from None
        if lay.cls in PER_MODULE:
            kwargs["module"] = module
        return lay.cls(**kwargs)
