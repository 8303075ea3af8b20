"""``thmas-hil dbc``: the frame table of the protocol, a bus-specific DBC for CAN tools, or the
boards' CANopen EDS."""

import argparse
from typing import Any

from thmas_hil.cli.common import add_force, output


def add_parser(sub: Any, full: bool = True) -> None:
    p = sub.add_parser(
        "dbc", help="print the CAN frame table or export the DBC", description=__doc__
    )
    p.add_argument("--config", help="take N and can.id_offset from this config")
    p.add_argument("--modules", type=int, default=None, help="N (default 12, or the config's)")
    p.add_argument(
        "--offset",
        type=lambda s: int(s, 0),
        default=None,
        help="ID offset: module i is CANopen node OFFSET + i (default 0, or the config's "
        "can.id_offset)",
    )
    p.add_argument(
        "--fd",
        action="store_true",
        default=None,
        help="a CAN FD network: the protocol's own frames are CAN FD (default: the config's "
        "can.fd)",
    )
    p.add_argument(
        "--export",
        metavar="FILE",
        help="write a DBC with one message per module, for candump | cantools "
        "decode, SavvyCAN, CANalyzer",
    )
    p.add_argument(
        "--eds",
        metavar="FILE",
        help="write the boards' CANopen EDS (CiA 306), for a CANopen master or configuration tool",
    )
    add_force(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from thmas_hil import config
    from thmas_hil.protocol import dbc_path
    from thmas_hil.protocol.codec import Codec
    from thmas_hil.protocol.export import expanded_dbc, frame_rows
    from thmas_hil.protocol.frames import MAX_NODES
    from thmas_hil.protocol.objects import eds

    if args.eds:
        with output(args.eds, args.force, "EDS") as out:
            out.file.write(eds().encode())
        print(f"wrote {args.eds}: the module board's object dictionary")
        return 0
    n, offset, fd = 12, 0, False
    if args.config:
        cfg = config.load(args.config)
        n, offset, fd = cfg.system.N, cfg.can.id_offset, cfg.can.fd
    fd = args.fd or fd
    n = args.modules if args.modules is not None else n
    offset = args.offset if args.offset is not None else offset
    if not 1 <= n <= MAX_NODES:
        raise config.ConfigError(f"--modules {n}: expected 1..{MAX_NODES} (CANopen node-IDs)")
    Codec(n, offset)  # the node-IDs must fit one CANopen network: refused in one line
    if args.export:
        with output(args.export, args.force, "DBC") as out:
            out.file.write(expanded_dbc(n, offset, fd).encode())
        network = "CAN FD" if fd else "classic CAN"
        print(f"wrote {args.export}: {n} modules, ID offset 0x{offset:X}, {network}")
        return 0
    rows = frame_rows(n, offset, fd)
    network = "CAN FD with bit rate switching where (FD)" if fd else "classic CAN"
    print(
        f"source: {dbc_path()}  (N = {n}, ID offset 0x{offset:X}; all little-endian, "
        f"{network}, 11-bit IDs)"
    )
    head = ("ID", "frame", "sender", "sent", "DLC", "layout (signal@start:bits)")
    table = [head] + [(r.ids, r.name, r.sender, r.period, str(r.length), r.layout) for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(5)]
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row[:5], widths, strict=True)) + "  " + row[5])
    return 0
