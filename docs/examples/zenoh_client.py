#!/usr/bin/env python3
"""An outside Zenoh client of a thmas-hil gateway: it logs in, subscribes to the gateway's
binary telemetry and decodes it with nothing but ``struct`` (the layout of docs/zenoh.md).

Usage: python docs/examples/zenoh_client.py [--connect tcp/127.0.0.1:7447] [--system pumps]
           [--gateway gw0] [--user recorder --password PW] [--samples 10]

It needs only ``eclipse-zenoh``; the keys, the accounts and the layout are the product's
published interface (tests/test_docs.py runs this file against a gateway).
"""

import argparse
import json
import math
import struct
import threading

import zenoh

#: the telemetry header (little-endian): schema, flags, N, k, m, sigma, N_alive, x_L, wall, C
HEAD = struct.Struct("<BBHIIHHddH")


def decode(data: bytes) -> dict[str, object]:
    """One telemetry sample of schema 1 (see docs/zenoh.md)."""
    schema, _, n, k, m, sigma, n_alive, x_leader, wall, c = HEAD.unpack_from(data)
    if schema != 1:
        raise ValueError(f"telemetry schema {schema}, this client reads 1")
    off = HEAD.size
    x = struct.unpack_from(f"<{n}f", data, off)
    off += 4 * n
    n_prev = struct.unpack_from(f"<{n}b", data, off)
    off += n
    mask_bytes = -(-n // 8)
    active = [i + 1 for i in range(n) if data[off + i // 8] >> (i % 8) & 1]
    off += 2 * mask_bytes  # (then the alive mask, the same way)
    counters = struct.unpack_from(f"<{c}I", data, off)
    return {
        "k": k, "m": m, "sigma": sigma, "alive": n_alive, "x_L": x_leader, "wall": wall,
        "x": [None if math.isnan(v) else v for v in x], "n_prev": list(n_prev),
        "active": active, "counters": list(counters),
    }  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--system", default="pumps")
    p.add_argument("--gateway", default="gw0")
    p.add_argument("--user")
    p.add_argument("--password")
    p.add_argument("--samples", type=int, default=10)
    args = p.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if args.user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(args.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(args.password))
    key = f"thmas/{args.system}/gw/{args.gateway}/telemetry"
    got: list[dict[str, object]] = []
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        if len(got) < args.samples:
            got.append(decode(sample.payload.to_bytes()))
            print(json.dumps(got[-1]), flush=True)
        if len(got) >= args.samples:
            done.set()

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(key, on_sample)
        done.wait(600)
        sub.undeclare()  # type: ignore[no-untyped-call]
    return 0 if done.is_set() else 1


if __name__ == "__main__":
    raise SystemExit(main())
