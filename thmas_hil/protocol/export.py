"""The DBC as engineers' tools want it: a frame table, and a bus-specific DBC with one message
per module (``STATE_3`` at 0x183, ...) so ``candump | cantools decode`` reads every frame; for a
CAN FD network (``fd``) its bus type is CAN FD and the protocol's own frames are CAN FD
messages (VFrameFormat StandardCAN_FD, as cantools and Vector's tools read them)."""

import copy
from dataclasses import dataclass
from typing import Any

import cantools
from cantools.database.can.formats.dbc import DbcAttribute

from thmas_hil.protocol.codec import Codec, database
from thmas_hil.protocol.frames import FRAME_TYPES, PER_MODULE


@dataclass(frozen=True)
class FrameRow:
    """One line of the frame table."""

    ids: str
    name: str
    sender: str
    period: str
    length: int
    layout: str


def _layout(message: Any) -> str:
    parts = []
    for s in message.signals:
        kind = "float" if s.is_float else ("int" if s.is_signed else "uint")
        unit = f" {s.unit}" if s.unit else ""
        parts.append(f"{s.name}@{s.start}:{s.length} {kind}{unit}")
    return ", ".join(parts)


def frame_rows(n_modules: int, id_offset: int = 0, fd: bool = False) -> list[FrameRow]:
    """ID (range), name, sender, period and bit layout of every frame, by priority."""
    db = database()
    codec = Codec(n_modules, id_offset, fd=fd)
    rows = []
    for cls in FRAME_TYPES:
        msg = db.get_message_by_name(cls.MESSAGE)
        first, last = codec.frame_id(cls, 1), codec.frame_id(cls, n_modules)
        ids = f"0x{first:03X}-0x{last:03X}" if cls in PER_MODULE else f"0x{codec.frame_id(cls):03X}"
        period = msg.dbc.attributes["GenMsgSendType"].value if msg.dbc else ""
        name = f"{msg.name} (FD)" if codec.is_fd(cls) else msg.name
        rows.append(FrameRow(ids, name, ",".join(msg.senders), period, msg.length, _layout(msg)))
    return sorted(rows, key=lambda r: int(r.ids[2:5], 16))


def expanded_dbc(n_modules: int, id_offset: int = 0, fd: bool = False) -> str:
    """The DBC with per-module messages spelt out and ``id_offset`` applied, as text (of a CAN
    FD network with ``fd``)."""
    db = copy.deepcopy(database())
    codec = Codec(n_modules, id_offset, fd=fd)
    if fd:
        definition = db.dbc.attribute_definitions["BusType"]
        db.dbc.attributes["BusType"] = DbcAttribute("CAN FD", definition)
    out = cantools.database.can.Database(
        messages=[], nodes=db.nodes, buses=db.buses, version=db.version, dbc_specifics=db.dbc
    )
    for cls in FRAME_TYPES:
        msg = db.get_message_by_name(cls.MESSAGE)
        modules = range(1, n_modules + 1) if cls in PER_MODULE else [0]
        for module in modules:
            m = copy.deepcopy(msg)
            m.frame_id = codec.frame_id(cls, module)
            m.is_fd = codec.is_fd(cls)
            if cls in PER_MODULE:
                m.name = f"{msg.name}_{module}"
            out.messages.append(m)
    out.refresh()
    return str(out.as_dbc_string())
