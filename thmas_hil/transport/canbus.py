"""Every CAN bus is opened here, through python-can's one seam ``can.Bus``.

A bus is named ``INTERFACE:CHANNEL`` (``virtual:hil``, ``socketcan:vcan0``, ``pcan:PCAN_USBBUS1``
...); a bare ``INTERFACE`` or nothing at all leaves the rest to python-can's usual config file
and ``CAN_*`` environment variables. ``bitrate`` and ``fd`` are passed through.
"""

import importlib.util
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from thmas_hil.errors import BusError
from thmas_hil.transport.files import Output, new_file

#: interfaces that would leave loopback or listen on every address: never opened here
FORBIDDEN = {"udp_multicast"}
#: bytes of a SocketCAN socket's receive queue (the kernel counts ~1 KB a frame)
RECEIVE_QUEUE = 16 * 1024 * 1024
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
        bus = can.Bus(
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
    _deep_receive_queue(bus)
    return bus


def _deep_receive_queue(bus: can.BusABC) -> None:
    """A SocketCAN socket's receive queue made room for seconds of a busy bus: a process that
    does not get the CPU for a while must find its frames there, not dropped by the kernel
    (SO_RCVBUFFORCE where permitted, else SO_RCVBUF up to net.core.rmem_max)."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return
    for option in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if option is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, RECEIVE_QUEUE)
            return
        except OSError:
            continue


def trace_formats() -> list[str]:
    """The suffixes a trace is written in: those python-can writes *and* reads back (so that
    ``thmas-hil check`` can read it): .asc .blf .csv .db .log .trc, and .mf4 where asammdf is
    installed."""
    formats = [".asc", ".blf", ".csv", ".db", ".log", ".trc"]
    if importlib.util.find_spec("asammdf") is not None:
        formats.append(".mf4")
    return formats


def trace_output(path: str, force: bool) -> Output:
    """The file a trace goes to, refused before anything starts (one line) when its suffix is
    no format of :func:`trace_formats`, made new (never through a symlink) otherwise."""
    suffix = Path(path).suffix.lower()
    formats = trace_formats()
    if suffix not in formats:
        extra = " (.mf4 needs the asammdf package)" if suffix == ".mf4" else ""
        raise BusError(
            f"--log {path}: traces are written as {' '.join(formats)}{extra}, by suffix "
            "(formats python-can reads back: thmas-hil check takes them)"
        )
    return new_file(path, force, "trace")


class Trace:
    """Every frame on a bus written to a file through python-can's writer for its suffix,
    from a handle of its own: it hears both directions, as candump does."""

    def __init__(self, spec: str, out: Output, **kwargs: Any) -> None:
        writer = can.io.logger.MESSAGE_WRITERS[out.path.suffix.lower()]
        # the writer opens the file made for it, by its descriptor (held open until the end:
        # the SQLite writer opens it later, in a thread of its own)
        self.out = out
        try:
            self.logger = writer(out.fd_path)
        except (OSError, ValueError, ImportError) as e:
            out.close()
            raise BusError(f"--log {out.path}: {e}") from None
        self.path = out.path
        self.bus = open_bus(spec, **kwargs)
        self.notifier = can.Notifier(self.bus, [self.logger])

    def close(self) -> None:
        self.notifier.stop()  # stops (flushes, closes) the logger too
        self.bus.shutdown()
        self.out.close()
