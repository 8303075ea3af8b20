"""Wire encodings of the apps' messages over Zenoh.

Telemetry, binary, schema 1 (little-endian)::

    u8  schema (= 1)        u8  flags (0)          u16 N            u32 k
    u32 m                   u16 sigma              u16 N_alive      f64 x_L
    f64 wall clock (s)      u16 C (counters)
    f32 x[N]  (NaN: no answer)           i8 n_prev[N]  (inputs applied in step k-1)
    u8  active[ceil(N/8)] (bit i-1: module i in q(k))   u8 alive[ceil(N/8)]
    u32 counters[C], named by COUNTERS in that order

JSON forms (telemetry for humans, events, commands, acks) carry ``"schema": 1``. A command::

    {"schema": 1, "id": 7, "m": 12, "sigma": 2, "v_C_sum_ref": 400.0}

with any of ``sigma``, ``x_L``, ``v_C_sum_ref``, ``k_fb``, ``action`` (start / stop / safe),
``m`` (the period whose boundary it is for; default the next one).
"""

import json
import math
import struct
from typing import Any

import numpy as np

from thmas_hil.errors import WireError
from thmas_hil.link.messages import Action, Command, Event, Level, StepTelemetry
from thmas_hil.protocol.frames import MAX_MODULES

SCHEMA = 1
COUNTERS = (
    "tx_frames",
    "tx_retries",
    "tx_failed",
    "rx_frames",
    "error_frames",
    "stale_states",
    "late_steps",
    "overruns",
    "rejected",
    "telemetry_dropped",
    "keepalives",
    "loop_us",
    "start_error_us",
    "supervisor_gaps",
)
_HEAD = struct.Struct("<BBHIIHHddH")


def _bits(ids: tuple[int, ...], n: int) -> bytes:
    mask = np.zeros(n, dtype=bool)
    mask[[i - 1 for i in ids]] = True
    return np.packbits(mask, bitorder="little").tobytes()


def _ids(raw: bytes, n: int) -> tuple[int, ...]:
    bits = np.unpackbits(np.frombuffer(raw, dtype=np.uint8), bitorder="little")[:n]
    return tuple(int(i) + 1 for i in np.nonzero(bits)[0])


def encode_telemetry(t: StepTelemetry, extra: dict[str, int] | None = None) -> bytes:
    """The binary form; ``extra`` counters (the publisher's own) override ``t.counters``."""
    n = t.x.shape[0]
    given = t.counters if extra is None else t.counters | extra
    counters = [min(int(given.get(c, 0)), 2**32 - 1) for c in COUNTERS]
    return b"".join(
        (
            _HEAD.pack(
                SCHEMA, 0, n, t.k, t.m, t.sigma, len(t.alive), t.x_leader, t.wall, len(counters)
            ),
            t.x.astype("<f4").tobytes(),
            t.n_prev.astype("i1").tobytes(),
            _bits(t.active, n),
            _bits(t.alive, n),
            struct.pack(f"<{len(counters)}I", *counters),
        )
    )


def decode_telemetry(data: bytes) -> StepTelemetry:
    if len(data) < _HEAD.size:
        raise WireError(f"telemetry of {len(data)} bytes is shorter than its header")
    schema, _, n, k, m, sigma, _, x_leader, wall, c = _HEAD.unpack_from(data)
    if schema != SCHEMA:
        raise WireError(f"telemetry schema {schema}, expected {SCHEMA}")
    mb = -(-n // 8)
    size = _HEAD.size + 5 * n + 2 * mb + 4 * c
    if len(data) != size:
        raise WireError(f"telemetry for N = {n} has {len(data)} bytes, expected {size}")
    off = _HEAD.size
    x = np.frombuffer(data, "<f4", n, off).astype(np.float64)
    off += 4 * n
    n_prev = np.frombuffer(data, "i1", n, off).copy()
    off += n
    active = _ids(data[off : off + mb], n)
    alive = _ids(data[off + mb : off + 2 * mb], n)
    off += 2 * mb
    values = struct.unpack_from(f"<{c}I", data, off)
    return StepTelemetry(
        k=k,
        m=m,
        sigma=sigma,
        x_leader=x_leader,
        x=x,
        n_prev=n_prev,
        active=active,
        alive=alive,
        wall=wall,
        counters=dict(zip(COUNTERS, values, strict=False)),
    )


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def telemetry_json(t: StepTelemetry, extra: dict[str, int] | None = None) -> bytes:
    return json.dumps(
        {
            "schema": SCHEMA,
            "k": t.k,
            "m": t.m,
            "sigma": t.sigma,
            "x_L": t.x_leader,
            "x": [_finite_or_none(float(v)) for v in t.x],
            "n_prev": [int(v) for v in t.n_prev],
            "active": list(t.active),
            "alive": list(t.alive),
            "error": _finite_or_none(t.error),
            "wall": t.wall,
            "counters": t.counters if extra is None else t.counters | extra,
        }
    ).encode()


def event_json(e: Event, source: str) -> bytes:
    return json.dumps(
        {
            "schema": SCHEMA,
            "k": e.k,
            "level": e.level.name.lower(),
            "kind": e.kind,
            "text": e.text,
            "data": e.data,
            "source": source,
        },
        default=str,
    ).encode()


def decode_event(data: bytes) -> Event:
    d = _json_object(data, "event")
    return Event(
        int(d["k"]),
        Level[str(d["level"]).upper()],
        str(d["kind"]),
        str(d["text"]),
        dict(d.get("data", {})),
    )


def command_json(cmd: Command) -> bytes:
    d: dict[str, Any] = {"schema": SCHEMA, "id": cmd.id}
    for key, value in (
        ("m", cmd.m),
        ("sigma", cmd.sigma),
        ("x_L", cmd.x_leader),
        ("v_C_sum_ref", cmd.v_c_sum_ref),
        ("k_fb", cmd.k_fb),
    ):
        if value is not None:
            d[key] = value
    if cmd.action is not None:
        d["action"] = cmd.action.value
    return json.dumps(d).encode()


_COMMAND_KEYS = {"schema", "id", "m", "sigma", "x_L", "v_C_sum_ref", "k_fb", "action"}
#: a command is a small flat JSON object: anything longer is refused before it is parsed
MAX_COMMAND_BYTES = 4096
#: ids and periods are unsigned 32-bit numbers; sigma is at most the protocol's modules
MAX_ID = 2**32 - 1
#: numbers beyond this are refused before any conversion (x_L, k_fb are checked again later)
MAX_MAGNITUDE = 1e15


def _quote(v: object) -> str:
    """At most a short prefix of a bad value, for events and logs."""
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


_TWICE = "\0twice"  # not a JSON key anyone can send in a valid command


def _pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d: dict[str, Any] = {}
    for key, value in pairs:
        if key in d:
            d.setdefault(_TWICE, key)
        d[key] = value
    return d


def decode_command(data: bytes, source: str) -> Command:
    """A command from its JSON, or :class:`WireError` naming what is wrong (with the
    command's id when it could be read, so the refusal is acknowledged). Never raises
    anything else, whatever the payload."""
    if len(data) > MAX_COMMAND_BYTES:
        raise WireError(f"command of {len(data)} bytes is longer than {MAX_COMMAND_BYTES}")
    try:
        d = json.loads(data.decode("utf-8"), object_pairs_hook=_pairs)
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise WireError(f"command is not UTF-8 JSON: {_quote(str(e))}") from None
    if not isinstance(d, dict):
        raise WireError("command is not a JSON object")
    cid = d.get("id")
    readable = cid if type(cid) is int and 0 <= cid <= MAX_ID and d.get(_TWICE) != "id" else None
    try:
        return _command(d, source, readable)
    except WireError as e:
        raise WireError(str(e), readable) from None


def _command(d: dict[str, Any], source: str, cid: int | None) -> Command:
    if _TWICE in d:
        raise WireError(f"command has the key {_quote(d[_TWICE])} twice")
    schema = d.get("schema")
    if type(schema) is not int or schema != SCHEMA:
        raise WireError(f"command schema {_quote(schema)}, expected {SCHEMA}")
    unknown = set(d) - _COMMAND_KEYS
    if unknown:
        raise WireError(f"command has unknown keys {_quote(sorted(unknown))}")

    def integer(key: str, lo: int, hi: int) -> int | None:
        v = d.get(key)
        if v is not None and (type(v) is not int or not lo <= v <= hi):
            raise WireError(f"command {key} = {_quote(v)}: expected an integer in {lo}..{hi}")
        return v

    def number(key: str) -> float | None:
        v = d.get(key)
        if v is None:
            return None
        if type(v) not in (int, float) or not abs(v) <= MAX_MAGNITUDE:
            raise WireError(f"command {key} = {_quote(v)}: expected a number")
        return float(v)

    if cid is None:
        raise WireError(f"command id {_quote(d.get('id'))}: expected an integer in 0..{MAX_ID}")
    action = d.get("action")
    if action is not None and action not in {a.value for a in Action}:
        raise WireError(f"command action {_quote(action)}: expected start, stop or safe")
    return Command(
        sigma=integer("sigma", 1, MAX_MODULES),
        x_leader=number("x_L"),
        v_c_sum_ref=number("v_C_sum_ref"),
        k_fb=number("k_fb"),
        action=Action(action) if action is not None else None,
        m=integer("m", 0, MAX_ID),
        id=cid,
        source=source,
    )


def ack_json(cmd_id: int, applied: bool, k: int, reason: str = "") -> bytes:
    """``{"id", "status": "applied" | "refused", "k", "reason"}``; the reason for refusals."""
    d: dict[str, Any] = {
        "schema": SCHEMA,
        "id": cmd_id,
        "status": "applied" if applied else "refused",
        "k": k,
    }
    if not applied:
        d["reason"] = reason
    return json.dumps(d).encode()


def decode_ack(data: bytes) -> dict[str, Any]:
    return _json_object(data, "ack")


def _json_object(data: bytes, what: str) -> dict[str, Any]:
    if len(data) > 1 << 20:
        raise WireError(f"{what} of {len(data)} bytes is too long")
    try:
        d = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise WireError(f"{what} is not UTF-8 JSON: {_quote(str(e))}") from None
    if not isinstance(d, dict):
        raise WireError(f"{what} is not a JSON object")
    if d.get("schema") != SCHEMA:
        raise WireError(f"{what} schema {d.get('schema')!r}, expected {SCHEMA}")
    return d
