"""How long a step's frames occupy the bus: the floor under a real-time period.

A classic CAN data frame with an 11-bit ID and ``n`` data bytes is 47 + 8n bits on the wire
(SOF, arbitration, control, data, CRC, delimiters, ACK, EOF and the 3-bit intermission), plus
up to one stuff bit per four of the 34 + 8n bits from SOF to the end of the CRC (ISO 11898-1):
111 to 135 bits for 8 bytes, i.e. 111-135 us at 1 Mbit/s.
"""

from dataclasses import dataclass

from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import MASK_BITS, Gain, Reference, State, Sync


def frame_bits(length: int, *, worst: bool) -> int:
    """Bits on the wire of a classic standard-ID data frame of ``length`` bytes."""
    bits = 47 + 8 * length
    return bits + ((34 + 8 * length - 1) // 4 if worst else 0)


@dataclass(frozen=True)
class StepBusTime:
    """The bus time (s) of the busiest step: SYNC segments, N STATEs, REF and GAIN."""

    frames: int
    best: float
    worst: float
    bitrate: int

    def verdict(self, period: float) -> tuple[str | None, str | None]:
        """(refusal, warning) for a real-time ``period``: refused when even unstuffed frames
        do not fit it, warned when worst-case bit stuffing would not."""
        what = (
            f"a step's {self.frames} frames take {self.best * 1e6:.0f}-{self.worst * 1e6:.0f} us "
            f"at {self.bitrate / 1e6:g} Mbit/s; the real-time period is {period * 1e6:g} us"
        )
        if self.best > period:
            fit = self.worst / 0.8
            return (
                f"{what}: the bus cannot carry it (a period of at least {fit * 1e6:.0f} us "
                "leaves 20 % headroom; or fewer modules per bus, or lockstep)",
                None,
            )
        if self.worst > period:
            return None, f"{what}: with bit stuffing the frames may not fit every step"
        return None, None


def step_bus_time(codec: Codec, n_modules: int, bitrate: int) -> StepBusTime:
    """The busiest step of a system of ``n_modules`` on a bus of ``bitrate`` bit/s."""
    lengths = (
        [codec.length(Sync)] * -(-n_modules // MASK_BITS)
        + [codec.length(State)] * n_modules
        + [codec.length(Reference), codec.length(Gain)]
    )
    best = sum(frame_bits(n, worst=False) for n in lengths) / bitrate
    worst = sum(frame_bits(n, worst=True) for n in lengths) / bitrate
    return StepBusTime(len(lengths), best, worst, bitrate)
