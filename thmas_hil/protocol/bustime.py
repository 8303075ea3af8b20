"""How long a step's frames occupy the bus, and what the loop measurably needs to encode and
decode them here (:func:`loop_floor`): the floors under a real-time period.

Frame lengths as ISO 11898-1:2015 gives them, for data frames with an 11-bit ID:

- **Classic CAN**, ``n`` data bytes: 47 + 8n bits (SOF, arbitration, control, data, CRC-15,
  delimiters, ACK, EOF and the 3-bit intermission), plus up to one stuff bit per four of the
  34 + 8n bits from SOF to the end of the CRC: 111 to 135 bits for 8 bytes.
- **CAN FD** (FBFF): at the nominal rate SOF, ID, RRS, IDE, FDF, res and BRS (17 bits), and
  the CRC delimiter, ACK, ACK delimiter, EOF and intermission (13 bits); at the data rate
  (with bit rate switching) ESI and DLC (5 bits), the data, the stuff count (4 bits) and the
  CRC (17 bits up to 16 data bytes, 21 above), with one fixed stuff bit before the stuff count
  and after every 4 bits of it and the CRC. Dynamic stuff bits (at most one per four bits from
  SOF to the end of the data; at most 4 of them in the 17 nominal-rate bits) come on top.

An 8-byte FD frame at 1/5 Mbit/s is 30 us + 96 bits / 5 Mbit/s = 49.2 us unstuffed (classic:
111 us at 1 Mbit/s).
"""

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import MASK_BITS, Frame, Gain, Reference, State, Sync

#: CAN FD's data lengths (DLC 0..15)
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: CAN FD bits at the nominal rate: SOF ID RRS IDE FDF res BRS, and CRC delimiter, ACK, ACK
#: delimiter, EOF, intermission
_FD_ARBITRATION, _FD_TAIL = 17, 13


def frame_bits(length: int, *, worst: bool) -> int:
    """Bits on the wire of a classic standard-ID data frame of ``length`` bytes."""
    bits = 47 + 8 * length
    return bits + ((34 + 8 * length - 1) // 4 if worst else 0)


def fd_frame_bits(length: int, *, worst: bool) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of a CAN FD standard-ID data frame of
    ``length`` bytes (a length FD has: :data:`FD_LENGTHS`), ISO 11898-1:2015."""
    if length not in FD_LENGTHS:
        raise ValueError(f"CAN FD has no data length of {length} bytes")
    crc = 17 if length <= 16 else 21
    checked = 4 + crc  # stuff count and CRC, with a fixed stuff bit before every 4 of them
    nominal = _FD_ARBITRATION + _FD_TAIL
    data = 5 + 8 * length + checked + -(-checked // 4)
    if worst:
        dynamic = (_FD_ARBITRATION + 5 + 8 * length - 1) // 4
        arbitration = (_FD_ARBITRATION - 1) // 4
        nominal += arbitration
        data += dynamic - arbitration
    return nominal, data


@dataclass(frozen=True)
class BitRates:
    """A bus's bit rates (bit/s): nominal, and CAN FD's data phase."""

    nominal: int
    data: int

    @classmethod
    def of(cls, options: dict[str, Any], nominal: int, data: int) -> "BitRates":
        """A bus's: its options' (``bitrate``, ``data_bitrate``) where given, else these."""
        return cls(options.get("bitrate") or nominal, options.get("data_bitrate") or data)


@dataclass(frozen=True)
class StepBusTime:
    """The bus time (s) of the busiest step: SYNC segments, N STATEs, REF and GAIN."""

    frames: int
    best: float
    worst: float
    bitrate: int
    #: CAN FD's data-phase bit rate (None: classic CAN frames)
    data_bitrate: int | None = None

    def rates(self) -> str:
        if self.data_bitrate is None:
            return f"{self.bitrate / 1e6:g} Mbit/s"
        return f"{self.bitrate / 1e6:g}/{self.data_bitrate / 1e6:g} Mbit/s CAN FD"

    def verdict(self, period: float) -> tuple[str | None, str | None]:
        """(refusal, warning) for a real-time ``period``: refused when even unstuffed frames
        do not fit it, warned when worst-case bit stuffing would not."""
        what = (
            f"a step's {self.frames} frames take {self.best * 1e6:.0f}-{self.worst * 1e6:.0f} us "
            f"at {self.rates()}; the real-time period is {period * 1e6:g} us"
        )
        if self.best > period:
            fit = self.worst / 0.8
            fd = "CAN FD (can.fd), " if self.data_bitrate is None else ""
            return (
                f"{what}: the bus cannot carry it (a period of at least {fit * 1e6:.0f} us "
                f"leaves 20 % headroom; or fewer modules per bus, {fd}or lockstep)",
                None,
            )
        if self.worst > period:
            return None, f"{what}: with bit stuffing the frames may not fit every step"
        return None, None


def step_bus_time(codec: Codec, n_modules: int, rates: BitRates) -> StepBusTime:
    """The busiest step of a system of ``n_modules`` on a bus of ``rates`` (the data rate
    for the data phase of the codec's CAN FD frames)."""
    classes = [Sync] * -(-n_modules // MASK_BITS) + [State] * n_modules + [Reference, Gain]

    def seconds(cls: type[Frame], worst: bool) -> float:
        if codec.is_fd(cls):
            nominal, data = fd_frame_bits(codec.length(cls), worst=worst)
            return nominal / rates.nominal + data / rates.data
        return frame_bits(codec.length(cls), worst=worst) / rates.nominal

    best = sum(seconds(c, False) for c in classes)
    worst = sum(seconds(c, True) for c in classes)
    return StepBusTime(len(classes), best, worst, rates.nominal, rates.data if codec.fd else None)


@dataclass(frozen=True)
class RoundTrip:
    """One frame's encode + decode on the path that carries a step's frames, what
    :func:`loop_floor` times; ``where`` names the path ("in Python", "in C")."""

    where: str
    call: Callable[[], object]

    @classmethod
    def python(cls, codec: Codec) -> "RoundTrip":
        """One STATE encoded and decoded by ``codec``: the Python path's."""
        frame = State(1, 0.0, 0, 0, True, False, False, 0)
        return cls("in Python", lambda: codec.decode(codec.encode(frame)))


def loop_floor(trip: RoundTrip, frames: int, trials: int = 200) -> float:
    """A measured lower bound (s) of the loop's time for a step of ``frames`` frames here:
    ``trip`` timed ``trials`` times (best of three) in this thread's CPU time: a busy machine
    makes the loop wait for the CPU, not need more of it (measured by the wall clock beside
    two CPU hogs, 15 frames took 1463 us, over a 1 ms period the loop keeps)."""
    best = float("inf")
    for _ in range(3):
        t0 = time.thread_time()
        for _ in range(trials):
            trip.call()
        best = min(best, (time.thread_time() - t0) / trials)
    return best * frames
