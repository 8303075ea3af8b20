"""The boards' CiA 301 object dictionary, their SDO server (expedited transfers) and its EDS.

One table (:data:`OBJECTS`) is the source of all three: the Python board answers SDO requests
with :func:`sdo_answer` over it, the C core serves the same objects (the differential tests
prove it, frame for frame), and ``thmas-hil dbc --eds`` writes :func:`eds` of it, which a
CANopen master (python ``canopen``'s ``RemoteNode``, CANopen Magic, ...) loads.

The boards' PDOs are fixed (STATE as TPDO1, the gateway's frames as RPDO1-4: the DBC says
their layout), so the dictionary has no PDO communication or mapping objects.
"""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from thmas_hil.protocol.frames import FaultCode, SdoRequest, SdoResponse

Kind = Literal["u8", "u16", "u32", "f32"]
Access = Literal["const", "ro", "rw"]

#: CiA 301 data type codes (EDS DataType) and sizes (bytes) of the kinds used
DATA_TYPE: dict[Kind, int] = {"u8": 0x0005, "u16": 0x0006, "u32": 0x0007, "f32": 0x0008}
SIZE: dict[Kind, int] = {"u8": 1, "u16": 2, "u32": 4, "f32": 4}

#: 1018h: the product code ("THMS") and revision (protocol 2.0: major in the high 16 bits)
PRODUCT_CODE = 0x534D4854
REVISION = 0x00020000


@dataclass(frozen=True)
class Entry:
    """One object (or sub-object) of the dictionary."""

    index: int
    subindex: int
    name: str
    kind: Kind
    access: Access
    #: the value of a constant (the serial number, 1018h.4, is the board's node-ID), or the
    #: default of a parameter (in ms: the config's modules.heartbeat and .watchdog default to
    #: these, :func:`default_s`)
    default: int = 0


HEARTBEAT_TIME = (0x1017, 0)
WATCHDOG_TIME = (0x2003, 0)

OBJECTS: tuple[Entry, ...] = (
    Entry(0x1000, 0, "Device type", "u32", "const", 0),
    Entry(0x1001, 0, "Error register", "u8", "ro"),
    Entry(0x1017, 0, "Producer heartbeat time", "u16", "rw", 1000),
    Entry(0x1018, 0, "Highest sub-index supported", "u8", "const", 4),
    Entry(0x1018, 1, "Vendor-ID", "u32", "const", 0),
    Entry(0x1018, 2, "Product code", "u32", "const", PRODUCT_CODE),
    Entry(0x1018, 3, "Revision number", "u32", "const", REVISION),
    Entry(0x1018, 4, "Serial number", "u32", "const"),
    Entry(0x2000, 0, "State x_i", "f32", "ro"),
    Entry(0x2001, 0, "Fault (EMCY error code)", "u16", "ro"),
    Entry(0x2002, 0, "Board state", "u8", "ro"),
    Entry(0x2003, 0, "SYNC watchdog time", "u16", "rw", 500),
)
#: the records (objects with sub-indices) and their names
RECORDS = {0x1018: "Identity object"}
BY_KEY = {(e.index, e.subindex): e for e in OBJECTS}

# SDO command specifiers (the high 3 bits of byte 0) and abort codes (CiA 301, 7.2.4.3.17)
UPLOAD = 0x40
DOWNLOAD = 0x20
DOWNLOADED = 0x60
ABORT = 0x80
ABORT_COMMAND = 0x05040001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_LENGTH = 0x06070010
ABORT_NO_SUBINDEX = 0x06090011
ABORT_VALUE_LOW = 0x06090032


def default_s(key: tuple[int, int]) -> float:
    """The default of a time parameter (1017h, 2003h) in seconds, as the config takes it."""
    return BY_KEY[key].default / 1000


def raw_f32(value: float) -> int:
    """A REAL32 object's value as its 4 bytes (little-endian) read as an integer (beyond
    float32: infinity, as a C cast gives it)."""
    with np.errstate(over="ignore"):
        return int(np.float32(value).view(np.uint32))


def error_register(fault: FaultCode) -> int:
    """Object 1001h (and EMCY.ERROR_REGISTER) while ``fault`` lasts: bit 0 generic error,
    bit 4 communication error (the 0x8xxx codes)."""
    if fault == FaultCode.NONE:
        return 0
    return 0x01 | (0x10 if fault >> 12 == 0x8 else 0)


def sdo_answer(
    module: int,
    req: SdoRequest,
    read: Callable[[Entry], int],
    write: Callable[[Entry, int], int],
) -> SdoResponse:
    """The server's answer to one request (expedited upload and download only): ``read``
    gives an object's raw value, ``write`` stores one and returns 0 or an abort code."""

    def abort(code: int) -> SdoResponse:
        return SdoResponse(module, ABORT, req.index, req.subindex, code)

    cs = req.command & 0xE0
    if cs not in (UPLOAD, DOWNLOAD) or (cs == DOWNLOAD and not req.command & 0x02):
        return abort(ABORT_COMMAND)  # segmented and block transfers: not offered
    entry = BY_KEY.get((req.index, req.subindex))
    if entry is None:
        known = any(e.index == req.index for e in OBJECTS)
        return abort(ABORT_NO_SUBINDEX if known else ABORT_NO_OBJECT)
    size = SIZE[entry.kind]
    mask = (1 << (8 * size)) - 1
    if cs == UPLOAD:
        command = 0x43 | ((4 - size) << 2)  # expedited, size indicated
        return SdoResponse(module, command, req.index, req.subindex, read(entry) & mask)
    if entry.access != "rw":
        return abort(ABORT_READ_ONLY)
    if req.command & 0x01 and 4 - ((req.command >> 2) & 0x03) != size:
        return abort(ABORT_LENGTH)
    code = write(entry, req.data & mask)
    if code:
        return abort(code)
    return SdoResponse(module, DOWNLOADED, req.index, req.subindex, 0)


def _eds_object(e: Entry) -> list[str]:
    default = f"0x{e.default:08X}" if e.kind == "u32" else str(e.default)
    if e.index == 0x1018 and e.subindex == 4:
        default = "$NODEID+0"
    return [
        f"ParameterName={e.name}",
        "ObjectType=0x7",
        f"DataType=0x{DATA_TYPE[e.kind]:04X}",
        f"AccessType={e.access}",
        f"DefaultValue={default}",
        "PDOMapping=0",
    ]


def eds() -> str:
    """The board's electronic data sheet (CiA 306 EDS, version 4.0) of :data:`OBJECTS`."""
    lines = [
        "[FileInfo]",
        "FileName=thmas_board.eds",
        "FileVersion=2",
        "FileRevision=0",
        "EDSVersion=4.0",
        "Description=thmas-hil module board: a TH-MAS follower (generated by thmas-hil dbc --eds)",
        "CreatedBy=thmas-hil",
        "",
        "[DeviceInfo]",
        "VendorName=thmas-hil",
        "VendorNumber=0x00000000",
        "ProductName=thmas-hil module board",
        f"ProductNumber=0x{PRODUCT_CODE:08X}",
        f"RevisionNumber=0x{REVISION:08X}",
        *(f"BaudRate_{r}=1" for r in (125, 250, 500, 1000)),
        "SimpleBootUpMaster=0",
        "SimpleBootUpSlave=1",
        "Granularity=0",
        "DynamicChannelsSupported=0",
        "GroupMessaging=0",
        "NrOfRXPDO=0",
        "NrOfTXPDO=0",
        "LSS_Supported=0",
        "",
        "[DummyUsage]",
        *(f"Dummy000{i}=0" for i in range(1, 8)),
        "",
        "[Comments]",
        "Lines=1",
        "Line1=PDOs fixed by the DBC (thmas.dbc): STATE TPDO1, SYNC/REF/GAIN/SAFE RPDO1-4",
    ]
    groups = {
        "MandatoryObjects": [0x1000, 0x1001, 0x1018],
        "OptionalObjects": [0x1017],
        "ManufacturerObjects": sorted({e.index for e in OBJECTS if e.index >= 0x2000}),
    }
    for group, indices in groups.items():
        lines += ["", f"[{group}]", f"SupportedObjects={len(indices)}"]
        lines += [f"{i + 1}=0x{index:04X}" for i, index in enumerate(indices)]
        for index in indices:
            subs = [e for e in OBJECTS if e.index == index]
            if index in RECORDS:
                lines += ["", f"[{index:04X}]", f"ParameterName={RECORDS[index]}"]
                lines += ["ObjectType=0x9", f"SubNumber={len(subs)}"]
                for e in subs:
                    lines += ["", f"[{index:04X}sub{e.subindex}]", *_eds_object(e)]
            else:
                lines += ["", f"[{index:04X}]", *_eds_object(subs[0])]
    return "\n".join(lines) + "\n"
