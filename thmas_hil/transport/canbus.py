"""Every CAN bus is opened here, through python-can's one seam ``can.Bus``.

A bus is named ``INTERFACE:CHANNEL`` (``virtual:hil``, ``socketcan:vcan0``, ``pcan:PCAN_USBBUS1``
...); a bare ``INTERFACE`` or nothing at all leaves the rest to python-can's usual config file
and ``CAN_*`` environment variables. ``bitrate`` and ``fd`` are passed through.
"""

from dataclasses import dataclass
from typing import Any

import can

from thmas_hil.errors import BusError

#: interfaces that would leave loopback or listen on every address: never opened here
FORBIDDEN = {"udp_multicast"}
#: more exact IDs than this and the kernel filter is left off (the receive guard still drops
#: foreign frames); CAN_RAW_FILTER_MAX is 512
MAX_KERNEL_FILTERS = 256


@dataclass(frozen=True)
class BusSpec:
    interface: str | None
    channel: str | None

    @classmethod
    def parse(cls, text: str | None) -> "BusSpec":
        if not text:
            return cls(None, None)
        interface, _, channel = text.partition(":")
        return cls(interface or None, channel or None)

    def __str__(self) -> str:
        return f"{self.interface or '(config)'}:{self.channel or '(config)'}"


def kernel_filters(ids: list[int]) -> list[can.typechecking.CanFilter] | None:
    """python-can filters for exact standard ``ids`` (``None``, i.e. no filter, when there
    are more than the kernel should hold: the receive guard still drops foreign frames)."""
    if len(ids) > MAX_KERNEL_FILTERS:
        return None
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def open_bus(
    spec: str | BusSpec | None,
    *,
    filters: list[int] | None = None,
    **kwargs: Any,
) -> can.BusABC:
    """Open a python-can bus.

    Parameters
    ----------
    spec : str or BusSpec
        ``INTERFACE:CHANNEL``.
    filters : list of int, optional
        Exact standard IDs this handle needs; installed as kernel filters where the interface
        has them (SocketCAN), so a process only wakes for its own frames.
    """
    s = spec if isinstance(spec, BusSpec) else BusSpec.parse(spec)
    if s.interface in FORBIDDEN:
        raise BusError(f"interface {s.interface!r} is not allowed: it leaves loopback")
    can_filters = kernel_filters(filters) if filters is not None else None
    try:
        return can.Bus(
            interface=s.interface,
            channel=s.channel,
            can_filters=can_filters,
            **kwargs,
        )
    except Exception as e:  # a driver may raise anything (NameError from kvaser, ...)
        hint = ""
        if isinstance(e, OSError) and e.errno == 97:
            hint = " (this kernel has no SocketCAN: modprobe can-raw vcan, or another interface)"
        raise BusError(f"cannot open CAN bus {s}: {type(e).__name__}: {e}{hint}") from None


class Trace:
    """Every frame on a bus written to a file through ``can.Logger`` (format by suffix), from a
    handle of its own: it hears both directions, as candump does."""

    def __init__(self, spec: str, path: str, **kwargs: Any) -> None:
        try:
            self.logger = can.Logger(path)
        except (OSError, ValueError) as e:
            raise BusError(f"--log {path}: {e}") from None
        self.path = path
        self.bus = open_bus(spec, **kwargs)
        self.notifier = can.Notifier(self.bus, [self.logger])

    def close(self) -> None:
        self.notifier.stop()  # stops (flushes, closes) the logger too
        self.bus.shutdown()
