"""Every CAN bus is opened here, through python-can's one seam ``can.Bus``.

A bus is named ``INTERFACE:CHANNEL`` (``virtual:hil``, ``socketcan:vcan0``, ``pcan:PCAN_USBBUS1``
...); a bare ``INTERFACE`` or nothing at all leaves the rest to python-can's usual config file
and ``CAN_*`` environment variables. ``bitrate`` and ``fd`` are passed through.
"""

import importlib.util
import logging
import socket
import time
from pathlib import Path
from typing import Any

import can
from can.interfaces.socketcan import constants

from thmas_hil.config import BusSpec
from thmas_hil.errors import BusError
from thmas_hil.transport.files import Output, new_file

log = logging.getLogger(__name__)

#: interfaces that would leave loopback or listen on every address: never opened here
FORBIDDEN = {"udp_multicast"}
#: bytes of a SocketCAN socket's receive queue (the kernel counts ~1 KB a frame)
RECEIVE_QUEUE = 16 * 1024 * 1024
#: bytes of a SocketCAN socket's send queue: a burst of frames waits there, not refused
SEND_QUEUE = 4 * 1024 * 1024
#: tries of one frame the bus refuses (ENOBUFS while the kernel is busy, bus-off), and the
#: first wait between them (s; it doubles: 100 us ... 0.4 s, 0.8 s in all)
SEND_ATTEMPTS = 14
BACKOFF = 100e-6
#: trace writers that lose CAN FD frames, and how
NO_FD_WRITERS = {".trc": "drops CAN FD frames", ".csv": "does not keep the CAN FD flag"}
#: how long (s) a trace's reader thread may take to end (it ends within one receive)
TRACE_JOIN = 60.0
#: more exact IDs than this and the kernel filter is left off (the receive guard still drops
#: foreign frames); CAN_RAW_FILTER_MAX is 512
MAX_KERNEL_FILTERS = 256


def kernel_filters(ids: list[int]) -> list[can.typechecking.CanFilter] | None:
    """python-can filters for exact standard ``ids`` (``None``, i.e. no filter, when there
    are more than the kernel should hold: the receive guard still drops foreign frames)."""
    if len(ids) > MAX_KERNEL_FILTERS:
        return None
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def open_bus(
    spec: BusSpec,
    *,
    filters: list[int] | None = None,
    **kwargs: Any,
) -> can.BusABC:
    """Open a python-can bus.

    Parameters
    ----------
    spec : BusSpec
        ``INTERFACE:CHANNEL`` (a missing part: python-can's own configuration's).
    filters : list of int, optional
        Exact standard IDs this handle needs; installed as kernel filters where the interface
        has them (SocketCAN), so a process only wakes for its own frames.
    """
    if spec.interface in FORBIDDEN:
        raise BusError(f"interface {spec.interface!r} is not allowed: it leaves loopback")
    can_filters = kernel_filters(filters) if filters is not None else None
    try:
        bus = can.Bus(
            interface=spec.interface,
            channel=spec.channel,
            can_filters=can_filters,
            **kwargs,
        )
    except Exception as e:  # a driver may raise anything (NameError from kvaser, ...)
        hint = ""
        if isinstance(e, OSError) and e.errno == 97:
            hint = " (this kernel has no SocketCAN: modprobe can-raw vcan, or another interface)"
        raise BusError(f"cannot open CAN bus {spec}: {type(e).__name__}: {e}{hint}") from None
    _deep_queues(bus)
    dropped = _drop_unfiltered(bus) if can_filters is not None else 0
    log.debug(
        "opened %s (%s kernel filters; %d frames taken before them dropped)",
        spec, "no" if can_filters is None else len(can_filters), dropped,
    )  # fmt: skip
    return bus


def _drop_unfiltered(bus: can.BusABC) -> int:
    """Empty a SocketCAN socket's queue once its kernel filters are in: python-can binds the
    socket first and filters it after, so what the bus carried in between is queued unfiltered
    (a busy host widens that window: beside the load, a three-phase arm's gateway read another
    arm's heartbeat at k = 0). Nothing queued there is this handle's to act on: it has sent
    nothing yet. Returns how many frames were dropped."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return 0
    dropped = 0
    while True:
        try:
            sock.recv(constants.CANFD_MTU, socket.MSG_DONTWAIT)
        except OSError:  # (BlockingIOError: empty; any other error is the first receive's)
            return dropped
        dropped += 1


def fd_options(fd: bool, kwargs: dict[str, Any]) -> dict[str, Any]:
    """python-can's options for a bus of a CAN FD network (``can.fd``): ``fd`` (SocketCAN then
    takes CAN FD frames), the caller's own options winning."""
    return {"fd": True} | kwargs if fd else kwargs


def _deep_queues(bus: can.BusABC) -> None:
    """A SocketCAN socket's queues made room for seconds of a busy bus: a process that does
    not get the CPU for a while must find its frames there, not dropped by the kernel, and a
    burst it sends waits there instead of being refused (SO_RCVBUFFORCE / SO_SNDBUFFORCE
    where permitted, else up to net.core.rmem_max / wmem_max)."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return
    for force, plain, size in (
        ("SO_RCVBUFFORCE", socket.SO_RCVBUF, RECEIVE_QUEUE),
        ("SO_SNDBUFFORCE", socket.SO_SNDBUF, SEND_QUEUE),
    ):
        for option in (getattr(socket, force, None), plain):
            if option is None:
                continue
            try:
                sock.setsockopt(socket.SOL_SOCKET, option, size)
                break
            except OSError:
                continue


def send(
    bus: can.BusABC, msg: can.Message, attempts: int = SEND_ATTEMPTS
) -> tuple[int, Exception | None]:
    """Send ``msg``, tried up to ``attempts`` times with doubling waits while the bus refuses
    it (the transmit queue is full while a busy kernel delivers, or the controller is
    bus-off): how many tries were retried, and ``None`` once sent, else the last refusal
    (never raised: a send path counts and reports)."""
    delay = BACKOFF
    for attempt in range(attempts):
        try:
            bus.send(msg)
            return attempt, None
        except (can.CanError, OSError) as e:
            log.debug("send of 0x%03X refused (try %d of %d): %s", msg.arbitration_id,
                      attempt + 1, attempts, e)  # fmt: skip
            if attempt == attempts - 1:
                return attempt, e
            time.sleep(delay)
            delay *= 2
    raise ValueError("attempts must be 1 or more")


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

    def __init__(self, spec: BusSpec, out: Output, **kwargs: Any) -> None:
        suffix = out.path.suffix.lower()
        if kwargs.get("fd") and suffix in NO_FD_WRITERS:
            out.close()
            raise BusError(
                f"--log {out.path}: python-can's {suffix} writer {NO_FD_WRITERS[suffix]}; "
                "on a CAN FD bus use .blf, .asc or .log"
            )
        writer = can.io.logger.MESSAGE_WRITERS[suffix]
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
        # a channel whose number BLF and ASC cannot hold (a run's virtual bus,
        # run-pumps-20261215-111345) is written as the writer's default channel
        number = can.util.channel2int(spec.channel)
        self._unwritable = number is not None and not 0 <= number <= 0xFFFF
        # (a plain callable: the notifier does not stop the writer, close() does)
        self.notifier = can.Notifier(self.bus, [self._write])

    def _write(self, msg: can.Message) -> None:
        if self._unwritable:
            msg.channel = None
        self.logger.on_message_received(msg)

    def close(self) -> None:
        """The notifier's thread stopped, then whatever it had not read yet (on a busy host
        it lags behind the bus) written too, then the writer flushed and closed."""
        self.notifier.stop(timeout=TRACE_JOIN)
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            self._write(msg)
        self.logger.stop()
        self.bus.shutdown()
        self.out.close()
