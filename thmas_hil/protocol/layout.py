"""Bit layouts compiled once from the DBC's signal definitions, for the receive and send hot
paths (cantools' general encoder costs ~4-5 us a frame; this ~1 us). The DBC stays the only
place a layout is written: every start bit, length, sign, scale and range comes from it, and a
test checks the result against cantools itself for every frame type."""

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from thmas_hil.errors import ProtocolError

_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")


@dataclass(frozen=True)
class SignalLayout:
    """One signal of a little-endian DBC message."""

    name: str
    start: int
    length: int
    signed: bool
    is_float: bool
    scale: float
    offset: float
    minimum: float
    maximum: float

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    @property
    def plain(self) -> bool:
        """Raw value = physical value (scale 1, offset 0)."""
        return self.scale == 1 and self.offset == 0


class MessageLayout:
    """Packs physical values (in signal order) into a frame's bytes and back."""

    def __init__(self, message: Any) -> None:
        sigs = []
        for s in message.signals:
            if s.byte_order != "little_endian":
                raise ProtocolError(f"{message.name}.{s.name}: only little-endian signals")
            if s.is_float and s.length not in (32, 64):
                raise ProtocolError(f"{message.name}.{s.name}: float of {s.length} bits")
            sigs.append(
                SignalLayout(
                    s.name,
                    s.start,
                    s.length,
                    bool(s.is_signed),
                    bool(s.is_float),
                    float(s.scale),
                    float(s.offset),
                    float(s.minimum),
                    float(s.maximum),
                )
            )
        self.name = message.name
        self.length = int(message.length)
        self.signals = tuple(sigs)
        self._unpack = tuple(
            (
                s.start,
                s.mask,
                s.length if s.signed and not s.is_float else 0,
                s.length if s.is_float else 0,
                None if s.plain else (s.scale, s.offset),
            )
            for s in self.signals
        )
        self._pack = tuple(
            (
                s.start,
                s.mask,
                (_F32 if s.length == 32 else _F64) if s.is_float else None,
                None if s.plain else (s.scale, s.offset),
            )
            for s in self.signals
        )
        #: (minimum, maximum) per signal, for range checks
        self.limits = tuple((s.minimum, s.maximum) for s in self.signals)

    def pack(self, values: Sequence[float]) -> bytes:
        word = 0
        for (start, mask, fmt, affine), v in zip(self._pack, values, strict=True):
            if fmt is not None:
                raw = int.from_bytes(fmt.pack(v), "little")
            elif affine is None:
                raw = int(v) & mask
            else:
                raw = round((v - affine[1]) / affine[0]) & mask
            word |= raw << start
        return word.to_bytes(self.length, "little")

    def unpack(self, data: bytes) -> list[float]:
        word = int.from_bytes(data, "little")
        out: list[float] = []
        for start, mask, signed_bits, float_bits, affine in self._unpack:
            raw = (word >> start) & mask
            if float_bits == 32:
                v: float = _F32.unpack(raw.to_bytes(4, "little"))[0]
            elif float_bits == 64:
                v = _F64.unpack(raw.to_bytes(8, "little"))[0]
            else:
                if signed_bits and raw >> (signed_bits - 1):
                    raw -= 1 << signed_bits
                v = raw
            if affine is not None:
                v = v * affine[0] + affine[1]
            out.append(v)
        return out
