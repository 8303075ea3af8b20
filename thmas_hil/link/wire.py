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
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from thmas_hil.errors import WireError
from thmas_hil.link.messages import Action, Command, Event, Level, StepTelemetry
from thmas_hil.protocol.frames import MAX_MODULES

SCHEMA = 1
#: ids, steps and periods are unsigned 32-bit numbers
MAX_ID = 2**32 - 1
#: numbers beyond this are refused before any conversion (x_L, k_fb are checked again later)
MAX_MAGNITUDE = 1e15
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
    "foreign_frames",
    "lost_in_transit",
)
_HEAD = struct.Struct("<BBHIIHHddH")
_M = TypeVar("_M", bound="_Message")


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
    """Telemetry from its binary form, or :class:`WireError`: every number is checked before
    it is used (N and sigma within the protocol's modules, finite reference and clock, states
    finite or NaN, inputs in {-1, 0, 1}); it never raises anything else."""
    if len(data) < _HEAD.size:
        raise WireError(f"telemetry of {len(data)} bytes is shorter than its header")
    schema, _, n, k, m, sigma, n_alive, x_leader, wall, c = _HEAD.unpack_from(data)
    if schema != SCHEMA:
        raise WireError(f"telemetry schema {schema}, expected {SCHEMA}")
    if not 1 <= n <= MAX_MODULES or sigma > n or n_alive > n or c > 4 * len(COUNTERS):
        raise WireError(f"telemetry N = {n}, sigma = {sigma}, {c} counters: out of range")
    if not (math.isfinite(x_leader) and math.isfinite(wall)):
        raise WireError(f"telemetry x_L = {x_leader!r}, wall = {wall!r}: not finite")
    mb = -(-n // 8)
    size = _HEAD.size + 5 * n + 2 * mb + 4 * c
    if len(data) != size:
        raise WireError(f"telemetry for N = {n} has {len(data)} bytes, expected {size}")
    off = _HEAD.size
    x = np.frombuffer(data, "<f4", n, off).astype(np.float64)
    off += 4 * n
    n_prev = np.frombuffer(data, "i1", n, off).copy()
    off += n
    if np.isinf(x).any() or (np.abs(n_prev) > 1).any():
        raise WireError("telemetry holds an infinite state or an input outside {-1, 0, 1}")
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


#: a value in an event's data: a bounded number, a short text, a flag or nothing
_Scalar = (
    Annotated[int, Field(strict=True, ge=-MAX_MAGNITUDE, le=MAX_MAGNITUDE)]
    | Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_MAGNITUDE, le=MAX_MAGNITUDE)]
    | Annotated[str, Field(strict=True, max_length=200)]
    | bool
    | None
)
#: an app's JSON message is a few hundred bytes; anything longer is refused unread
MAX_JSON_BYTES = 16 * 1024


class _Message(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", populate_by_name=True)
    schema_: Literal[1] = Field(alias="schema")


class _EventWire(_Message):
    k: Annotated[int, Field(ge=0, le=MAX_ID)]
    level: Literal["debug", "info", "warning", "error"]
    kind: Annotated[str, Field(max_length=64)]
    text: Annotated[str, Field(max_length=2000)]
    data: Annotated[dict[Annotated[str, Field(max_length=64)], _Scalar], Field(max_length=32)] = {}
    source: Annotated[str, Field(max_length=64)] = ""


class _AckWire(_Message):
    id: Annotated[int, Field(ge=0, le=MAX_ID)]
    status: Literal["applied", "refused"]
    k: Annotated[int, Field(ge=0, le=MAX_ID)]
    reason: Annotated[str, Field(max_length=2000)] = ""


def _validated(model: type[_M], data: bytes, what: str) -> _M:
    """``data`` parsed and checked by ``model`` (pydantic), or :class:`WireError` with a short
    reason; never raises anything else, whatever the payload."""
    if len(data) > MAX_JSON_BYTES:
        raise WireError(f"{what} of {len(data)} bytes is longer than {MAX_JSON_BYTES}")
    try:
        return model.model_validate_json(data)
    except ValidationError as e:
        first = e.errors(include_url=False, include_input=False)[0]
        where = ".".join(str(p) for p in first["loc"]) or what
        raise WireError(f"{what}: {where}: {_quote(first['msg'])}") from None
    except Exception as e:  # the parser's own limits (recursion...): still a refusal
        raise WireError(f"{what}: {type(e).__name__}") from None


def decode_event(data: bytes) -> Event:
    """An event from its JSON, or :class:`WireError` (bounded numbers, short texts)."""
    d = _validated(_EventWire, data, "event")
    return Event(d.k, Level[d.level.upper()], d.kind, d.text, dict(d.data))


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


_DECODER = json.JSONDecoder()
_SPACE = " \t\n\r"


def command_id(prefix: bytes) -> int | None:
    """The id of a command too long to be read whole, from its first bytes: its top-level
    ``"id"`` (a plain integer in 0..2^32-1, given once before the prefix ends), or ``None``.
    Values are skipped by JSON's own scanner, so an ``"id"`` inside a string or a nested value
    is never taken for it."""
    text = prefix.decode("utf-8", "ignore")
    found: list[object] = []
    try:
        i = len(text) - len(text.lstrip(_SPACE))
        if text[i : i + 1] != "{":
            return None
        i += 1
        while True:
            while text[i] in _SPACE:
                i += 1
            if text[i] != '"':
                return None
            key, i = json.decoder.scanstring(text, i + 1)  # type: ignore[attr-defined]
            while text[i] in _SPACE:
                i += 1
            if text[i] != ":":
                return None
            i += 1
            while text[i] in _SPACE:
                i += 1
            value, i = _DECODER.raw_decode(text, i)
            if key == "id":
                found.append(value)
            while text[i] in _SPACE:
                i += 1
            if text[i] != ",":
                break
            i += 1
    except (ValueError, IndexError, RecursionError):  # the prefix ended inside it
        pass
    if len(found) != 1:
        return None
    cid = found[0]
    return cid if type(cid) is int and 0 <= cid <= MAX_ID else None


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
    """An ack from its JSON, or :class:`WireError`."""
    return _validated(_AckWire, data, "ack").model_dump(exclude={"schema_"})
