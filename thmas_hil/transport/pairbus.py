"""A CAN bus between two processes of this machine: one end of a Unix socket pair each.

python-can's ``virtual`` bus lives in one process, and python-can's only other bus between
processes of one host is a UDP one that is not kept to loopback, so emulated boards in
a process of their own talk to the gateway through this: every frame is one datagram in
SocketCAN's own layout (``struct can_frame``, 16 bytes; ``struct canfd_frame``, 72), nothing
leaves the machine and nothing has an address. A peer that closes its end ends the bus
(:attr:`PairBus.peer_gone`).
"""

import select
import socket
import struct
import time
from typing import Any

import can

_CAN_EFF_FLAG, _CAN_RTR_FLAG, _CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
_CANFD_BRS, _CANFD_ESI = 0x01, 0x02
_CLASSIC = struct.Struct("<IB3x8s")
_FD = struct.Struct("<IBBxx64s")


def pair() -> tuple[socket.socket, socket.socket]:
    """Two connected ends (datagrams keep frame boundaries)."""
    return socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)


def pack(msg: can.Message) -> bytes:
    """``msg`` as SocketCAN puts it on a raw socket."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= _CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= _CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= _CAN_ERR_FLAG
    data = bytes(msg.data)
    if msg.is_fd:
        flags = (_CANFD_BRS if msg.bitrate_switch else 0) | (
            _CANFD_ESI if msg.error_state_indicator else 0
        )
        return _FD.pack(can_id, len(data), flags, data)
    return _CLASSIC.pack(can_id, msg.dlc if msg.is_remote_frame else len(data), data)


def unpack(raw: bytes, timestamp: float, channel: str) -> can.Message | None:
    """The message in a datagram; ``None`` for one that is no SocketCAN frame."""
    if len(raw) == _CLASSIC.size:
        can_id, length, data = _CLASSIC.unpack(raw)
        fd, flags = False, 0
        if length > 8:
            return None
    elif len(raw) == _FD.size:
        can_id, length, flags, data = _FD.unpack(raw)
        fd = True
        if length > 64:
            return None
    else:
        return None
    rtr = bool(can_id & _CAN_RTR_FLAG)
    return can.Message(
        timestamp=timestamp,
        arbitration_id=can_id & 0x1FFFFFFF,
        is_extended_id=bool(can_id & _CAN_EFF_FLAG),
        is_remote_frame=rtr,
        is_error_frame=bool(can_id & _CAN_ERR_FLAG),
        is_fd=fd,
        bitrate_switch=bool(flags & _CANFD_BRS),
        error_state_indicator=bool(flags & _CANFD_ESI),
        dlc=length,
        data=b"" if rtr else data[:length],
        channel=channel,
        check=False,
    )


class PairBus(can.BusABC):
    """One end of a socket pair as a python-can bus (filters in software, as python-can's)."""

    def __init__(self, sock: socket.socket, channel: str = "pair", **kwargs: Any) -> None:
        self.sock = sock
        self.channel = channel
        self.channel_info = f"socket pair {channel}"
        #: the other end was closed: nothing more will arrive
        self.peer_gone = False
        #: datagrams that were no SocketCAN frame, dropped
        self.malformed = 0
        self._ids: frozenset[int] | None = None
        self._timeout: float | None = sock.gettimeout()
        super().__init__(channel=channel, **kwargs)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Exact standard IDs (what this project installs) are checked in one set lookup, as
        a kernel filter would; anything else is left to python-can's software filters."""
        exact = filters is not None and all(
            f.get("can_mask") == 0x7FF and not f.get("extended", False) for f in filters
        )
        self._ids = frozenset(f["can_id"] for f in filters or ()) if exact else None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            if timeout != self._timeout:  # a mode change is a syscall: not once per frame
                self.sock.settimeout(timeout)
                self._timeout = timeout
            self.sock.send(pack(msg))
        except (OSError, struct.error) as e:
            raise can.CanOperationError(f"{self.channel_info}: send failed: {e}") from None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.peer_gone:
            if timeout:
                time.sleep(timeout)
            return None, False
        wait = timeout
        while True:
            try:
                ready, _, _ = select.select([self.sock], [], [], wait)
                if not ready:
                    return None, False
                raw = self.sock.recv(_FD.size + 1)
            except (OSError, ValueError):  # closed under us
                self.peer_gone = True
                return None, False
            if not raw:
                self.peer_gone = True
                return None, False
            # a datagram dropped here (no frame, or filtered out) ends no receive: the next one
            # already queued is read, as the kernel's filters and the C receive path do
            wait = 0.0
            msg = unpack(raw, time.time(), self.channel)
            if msg is None:
                self.malformed += 1
            elif self._ids is None:
                return msg, False
            elif not msg.is_extended_id and msg.arbitration_id in self._ids:
                return msg, True

    def fileno(self) -> int:
        return self.sock.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self.sock.close()
