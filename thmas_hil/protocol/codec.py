"""Encode typed frames to ``can.Message`` and decode them back, with cantools and the DBC.

The frame layouts live only in ``thmas.dbc``, and so do the IDs: its ``ThmasIdLayout`` says
how each is formed (``fixed``: NMT's 0x000; ``system``: the base + ``id_offset``; ``node``:
the base + the module's CANopen node-ID, ``id_offset`` + module id), and so do the frame
formats: its ``ThmasFrameFormat`` (``network``: CAN FD with bit rate switching on a CAN FD
network, classic otherwise; ``classic``: CiA 301's frames, classic everywhere). This module
adds the checks a receiver needs: unknown ID, wrong length or format, E2E CRC (the frames whose
DBC message has a ``CRC`` signal), non-finite or out-of-range values.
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
from thmas_hil.protocol.e2e import frame_crc
from thmas_hil.protocol.frames import (
    BOARDS_HEAR,
    FRAME_TYPES,
    GATEWAY_HEARS,
    GATEWAY_SENDS,
    MAX_NODES,
    PER_MODULE,
    Frame,
)
from thmas_hil.protocol.layout import MessageLayout

MAX_STANDARD_ID = 0x7FF


class RejectReason(Enum):
    """Why a received frame was dropped (each is counted separately)."""

    UNKNOWN_ID = "unknown_id"
    WRONG_LENGTH = "wrong_length"
    WRONG_FORMAT = "wrong_format"
    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    BAD_CRC = "bad_crc"
    REPEATED_ALIVE = "repeated_alive"
    STALE_ALIVE = "stale_alive"
    STALE_STEP = "stale_step"
    #: a frame on one of the receiver's own IDs: another node sends as it (a board's STATE or
    #: EMCY, heartbeat or SDO answer ID, heard from the bus)
    OWN_ID = "own_id"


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


def attribute(db: Any, message: Any, name: str) -> str:
    """The DBC message's attribute ``name`` (else the attribute's default in the DBC):
    ``ThmasIdLayout`` (how its IDs are formed: ``fixed``, ``system`` or ``node``),
    ``ThmasFrameFormat`` (``network`` or ``classic``)."""
    if name in message.dbc.attributes:
        return str(message.dbc.attributes[name].value)
    return str(db.dbc.attribute_definitions[name].default_value)


@cache
def signal_range(message: str, signal: str) -> tuple[float, float]:
    """The [minimum, maximum] the DBC gives a signal (the board checks its state against
    STATE.X's before it sends it)."""
    s = database().get_message_by_name(message).get_signal_by_name(signal)
    return float(s.minimum), float(s.maximum)


@dataclass(frozen=True)
class _Layout:
    cls: type[Frame]
    layout: MessageLayout
    frame_id: int
    #: per dataclass field (in order): index of its signal (-1: the module id) and converter
    fields: tuple[tuple[str, int, Any], ...]
    #: the byte that holds the E2E CRC (the DBC's ``CRC`` signal); None: CiA 301's frames
    crc_byte: int | None
    #: the DBC's ThmasFrameFormat is ``network`` (not ``classic``: CiA 301's frames)
    network: bool
    #: sent and taken as CAN FD frames (with bit rate switching), else classic ones
    fd: bool


class Codec:
    """Frames <-> ``can.Message`` for a system of ``n_modules`` modules.

    Parameters
    ----------
    n_modules : int
        N; per-module frames of ids outside 1..N are unknown IDs.
    id_offset : int
        Module i is CANopen node ``id_offset + i``; the gateway's frames move by it too, so
        systems sharing a bus never collide.
    fd : bool
        A CAN FD network (``can.fd``): the DBC's ``network`` frames are CAN FD frames.
    """

    def __init__(
        self, n_modules: int, id_offset: int = 0, *, fd: bool = False, dbc: Path | None = None
    ) -> None:
        if id_offset < 0:
            raise ProtocolError(f"can.id_offset {id_offset}: node-IDs are id_offset + 1.. (>= 0)")
        if n_modules < 1 or n_modules + id_offset > MAX_NODES:
            raise ProtocolError(
                f"N = {n_modules} with can.id_offset {id_offset}: the last module would be node "
                f"{n_modules + id_offset}; a CANopen network has node-IDs 1..{MAX_NODES} (N + "
                f"id_offset <= {MAX_NODES}); a bigger converter has one bus per arm"
            )
        self.n_modules = n_modules
        self.id_offset = id_offset
        self.fd = fd
        db = database(dbc)
        #: the frames whose ID every network has (``fixed``: NMT's 0x000), which systems that
        #: share a bus share too (their content tells them apart)
        self.shared: list[type[Frame]] = []
        self._layouts: dict[type[Frame], _Layout] = {}
        self._by_id: dict[int, tuple[_Layout, int]] = {}
        for cls in FRAME_TYPES:
            msg = db.get_message_by_name(cls.MESSAGE)
            compiled = MessageLayout(msg)
            index = {sig.name: i for i, sig in enumerate(compiled.signals)}
            hints = get_type_hints(cls)
            flds = tuple(
                (
                    f.name,
                    index[f.name.upper()] if f.name != "module" else -1,
                    hints[f.name] if hints[f.name] not in (int, float) else None,
                )
                for f in fields(cls)
            )
            crc = next((s for s in compiled.signals if s.name == "CRC"), None)
            if crc is not None and (crc.start % 8 or crc.length != 8):
                raise ProtocolError(f"{cls.MESSAGE}.CRC must be one whole byte")
            how = attribute(db, msg, "ThmasIdLayout")
            if (how == "node") != (cls in PER_MODULE):
                raise ProtocolError(f"{cls.MESSAGE}: ThmasIdLayout 'node' is for per-module frames")
            if how == "fixed":
                self.shared.append(cls)
            base = int(msg.frame_id) + (0 if how == "fixed" else id_offset)
            crc_byte = None if crc is None else crc.start // 8
            network = attribute(db, msg, "ThmasFrameFormat") == "network"
            layout = _Layout(cls, compiled, base, flds, crc_byte, network, fd and network)
            self._layouts[cls] = layout
            modules = range(1, n_modules + 1) if cls in PER_MODULE else range(1)
            for module in modules:
                self._by_id[self._check_id(base + module)] = (layout, module)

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
        return self._layouts[cls].frame_id + module

    def node(self, module: int) -> int:
        """Module ``module``'s CANopen node-ID."""
        return self.id_offset + module

    def length(self, cls: type[Frame]) -> int:
        """The data length (bytes) of ``cls``'s frames."""
        return self._layouts[cls].layout.length

    def limits(self, cls: type[Frame]) -> dict[str, tuple[float, float]]:
        """The DBC's range of each of ``cls``'s fields (what :meth:`encode` takes)."""
        lay = self._layouts[cls]
        return {name: lay.layout.limits[i] for name, i, _ in lay.fields if i >= 0}

    def is_fd(self, cls: type[Frame]) -> bool:
        """Whether ``cls``'s frames are CAN FD frames on this network."""
        return self._layouts[cls].fd

    def own_ids(self) -> list[int]:
        """The IDs of this system alone: every frame's but the shared ones (two systems on
        one bus must not both use any of these)."""
        return self.ids(*(c for c in FRAME_TYPES if c not in self.shared))

    def gateway_ids(self) -> list[int]:
        """The frame IDs a gateway listens to: the boards' STATE, EMCY and heartbeat, and its
        own frames' IDs (a frame there that it did not send is someone else's: counted,
        reported)."""
        return self.ids(*GATEWAY_HEARS, *GATEWAY_SENDS)

    def board_ids(self) -> list[int]:
        """The frame IDs boards listen to (:data:`~thmas_hil.protocol.frames.BOARDS_HEAR`)."""
        return self.ids(*BOARDS_HEAR)

    def ids(self, *classes: type[Frame]) -> list[int]:
        """Every arbitration ID the given frame types use in this system."""
        return sorted(i for i, (lay, _) in self._by_id.items() if lay.cls in classes)

    def encode(self, frame: Frame) -> can.Message:
        """``frame`` as a CAN data frame of its format (:meth:`is_fd`); values outside the DBC
        raise ProtocolError."""
        lay = self._layouts[type(frame)]
        limits = lay.layout.limits
        values: list[float] = [0.0] * len(limits)
        module = 0
        for name, i, _ in lay.fields:
            v = getattr(frame, name)
            if i < 0:
                module = v
            elif limits[i][0] <= v <= limits[i][1]:  # false for NaN too
                values[i] = v
            else:
                s = lay.layout.signals[i]
                raise ProtocolError(
                    f"{lay.layout.name}.{s.name} = {v!r} outside the DBC range "
                    f"[{s.minimum:g}, {s.maximum:g}]"
                )
        frame_id = lay.frame_id + module
        data = bytearray(lay.layout.pack(values))
        if lay.crc_byte is not None:
            data[lay.crc_byte] = frame_crc(frame_id, data, lay.crc_byte)
        return can.Message(
            arbitration_id=frame_id,
            data=data,
            is_extended_id=False,
            is_fd=lay.fd,
            bitrate_switch=lay.fd,
        )

    def seal(self, frame_id: int, data: bytes) -> bytes:
        """``data`` with the CRC this system's frame ``frame_id`` must carry (for tools that
        craft frames byte by byte: the receive checks behind the CRC can be exercised)."""
        lay, _ = self._by_id[frame_id]
        out = bytearray(data)
        if lay.crc_byte is not None:
            out[lay.crc_byte] = frame_crc(frame_id, out, lay.crc_byte)
        return bytes(out)

    @staticmethod
    def _bad_value(layout: MessageLayout, values: list[float]) -> tuple[RejectReason, str]:
        """Why the first value outside its signal's range (or not finite) is refused."""
        for s, v in zip(layout.signals, values, strict=True):
            if s.is_float and not math.isfinite(v):
                return RejectReason.NON_FINITE, f"{layout.name}.{s.name} = {v}"
            if not s.minimum <= v <= s.maximum:
                return (
                    RejectReason.OUT_OF_RANGE,
                    f"{layout.name}.{s.name} = {v:g} outside [{s.minimum:g}, {s.maximum:g}]",
                )
        raise AssertionError("no value out of range")

    def _checked(self, msg: can.Message, data: bytes) -> tuple[_Layout, int, list[float]]:
        """The layout, module and values of ``msg``, every check passed; raises
        :class:`FrameError` with the first that fails (format, ID, length, CRC, range). (On
        the receive path of every frame: one test per check, the messages built only for a
        frame that is refused.)"""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            raise _reject(
                msg,
                data,
                RejectReason.WRONG_FORMAT,
                f"{_format(msg)}; the protocol uses data frames with 11-bit IDs",
            )
        entry = self._by_id.get(msg.arbitration_id)
        if entry is None:
            raise _reject(msg, data, RejectReason.UNKNOWN_ID, "no frame of this system has this ID")
        lay, module = entry
        layout = lay.layout
        if msg.is_fd is not lay.fd:
            raise _reject(msg, data, RejectReason.WRONG_FORMAT, _wrong_format(msg, lay))
        if len(data) != layout.length:
            raise _reject(
                msg,
                data,
                RejectReason.WRONG_LENGTH,
                f"{layout.name} has {len(data)} bytes; expected {layout.length}",
            )
        crc = lay.crc_byte
        if crc is not None and data[crc] != (expected := frame_crc(msg.arbitration_id, data, crc)):
            raise _reject(
                msg,
                data,
                RejectReason.BAD_CRC,
                f"{layout.name} CRC 0x{data[crc]:02X}, expected 0x{expected:02X}",
            )
        values = layout.unpack(data)
        for (lo, hi), v in zip(layout.limits, values, strict=True):
            if not lo <= v <= hi:  # false for NaN too
                raise _reject(msg, data, *self._bad_value(layout, values))
        return lay, module, values

    def decode(self, msg: can.Message) -> Frame:
        """The typed frame in ``msg``; raises :class:`FrameError` saying why it is rejected."""
        data = bytes(msg.data)
        lay, module, values = self._checked(msg, data)
        try:
            args = [
                module if i < 0 else (values[i] if conv is None else conv(values[i]))
                for _, i, conv in lay.fields
            ]
        except ValueError as e:  # an integer that is in range but not a defined choice
            raise _reject(msg, data, RejectReason.OUT_OF_RANGE, f"{lay.layout.name}: {e}") from None
        return lay.cls(*args)  # type: ignore[arg-type]


def _reject(msg: can.Message, data: bytes, reason: RejectReason, detail: str) -> FrameError:
    """The error that drops ``msg``."""
    return FrameError(Rejected(reason, msg.arbitration_id, data, detail))


def _format(msg: can.Message) -> str:
    """What kind of frame of another format ``msg`` is."""
    if msg.is_extended_id:
        return "extended ID"
    return "remote frame" if msg.is_remote_frame else "error frame"


def _wrong_format(msg: can.Message, lay: _Layout) -> str:
    """Why a frame on a known ID is of the wrong format (CAN FD where classic, or back)."""
    got = "a CAN FD frame" if msg.is_fd else "a classic frame"
    if lay.fd:
        return f"{got}; {lay.layout.name} is a CAN FD frame on this network (can.fd)"
    if lay.network:
        return f"{got}; {lay.layout.name} is a classic frame on this network (can.fd: false)"
    return f"{got}; {lay.layout.name} is a classic frame on every network (CiA 301's)"
