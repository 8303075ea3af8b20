"""End-to-end protection of the frames (as the AUTOSAR E2E profiles do it): the DBC's ``CRC``
signal of every frame is a CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR
0xFF) over the frame's data ID (its arbitration ID, 2 bytes little-endian) and every other data
byte. A random frame passes with probability 1/256; the alive and step counters catch the rest
(repeated, stale, replayed). Forged well-formed frames stay a limit of CAN (a MAC, e.g. AUTOSAR
SecOC, or physical protection).

A 256-entry table (one lookup a byte): about 1 us a frame here, where ``crccheck``'s generic
implementation takes 7-8 us; the tests check the two agree on every frame.
"""

POLY = 0x1D
INIT = 0xFF
XOR_OUT = 0xFF


def _table() -> tuple[int, ...]:
    out = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        out.append(crc)
    return tuple(out)


_TABLE = _table()


def crc8(data: bytes | bytearray) -> int:
    """CRC-8 SAE J1850 of ``data``."""
    crc = INIT
    table = _TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ XOR_OUT


def frame_crc(frame_id: int, data: bytes | bytearray, crc_byte: int) -> int:
    """The CRC a frame with ``frame_id`` must carry in byte ``crc_byte`` of ``data``."""
    return crc8(bytes((frame_id & 0xFF, frame_id >> 8)) + data[:crc_byte] + data[crc_byte + 1 :])
