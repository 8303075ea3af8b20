"""The DBC, the codec and the receive guard (round trips, ID layout, every kind of bad frame)."""

import math
import random
import struct
from dataclasses import fields
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from crccheck.crc import Crc8SaeJ1850
from hypothesis import given
from hypothesis import strategies as st

from tests.strategies import frames
from thmas_hil.cli.main import main
from thmas_hil.errors import FrameError, ProtocolError
from thmas_hil.protocol import e2e
from thmas_hil.protocol.codec import Codec, Rejected, RejectReason, database
from thmas_hil.protocol.frames import (
    FRAME_TYPES,
    MASK_BITS,
    PER_MODULE,
    Emcy,
    FaultCode,
    Frame,
    Gain,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    Reference,
    Safe,
    SdoRequest,
    SdoResponse,
    State,
    Sync,
    TopologyCode,
    active_ids,
    sync_frames,
)
from thmas_hil.protocol.rx import RxGuard


@pytest.mark.parametrize("n_modules", [1, MASK_BITS, MASK_BITS + 1, 127])
@given(data=st.data())
def test_every_frame_round_trips(n_modules: int, data: st.DataObject) -> None:
    codec = Codec(n_modules)
    frame = data.draw(frames(n_modules))
    msg = codec.encode(frame)
    assert not msg.is_extended_id
    assert len(msg.data) == database().get_message_by_name(frame.MESSAGE).length
    assert codec.decode(msg) == frame


@pytest.mark.parametrize("n_modules", [1, MASK_BITS, MASK_BITS + 1, 127])
@given(data=st.data())
def test_active_set_round_trips_through_sync_segments(n_modules: int, data: st.DataObject) -> None:
    ids = sorted(data.draw(st.sets(st.integers(1, n_modules), min_size=1)))
    k = data.draw(st.integers(0, 10**6))
    segs = sync_frames(k, ids, n_modules)
    assert len(segs) == math.ceil(n_modules / MASK_BITS)
    codec = Codec(n_modules)
    back = [codec.decode(codec.encode(s)) for s in segs]
    assert all(isinstance(s, Sync) and s.k == k % 4096 for s in back)
    assert active_ids(back) == ids  # type: ignore[arg-type]


def test_edge_values_round_trip_exactly() -> None:
    codec = Codec(127)
    for x in (
        -1e6,
        1e6,
        0.0,
        -0.0,
        float(np.float32(1e-38)),
        float(np.nextafter(np.float32(100), np.float32(200))),
    ):
        s = State(127, x, 4095, -1, True, True, True, 15)
        assert codec.decode(codec.encode(s)) == s
    assert codec.frame_id(State, 127) == 0x1FF


def test_dbc_is_the_source_of_the_typed_frames() -> None:
    db = database()
    for cls in FRAME_TYPES:
        msg = db.get_message_by_name(cls.MESSAGE)
        names = {f.name.upper() for f in fields(cls) if f.name != "module"}
        # the codec fills CRC (the project's frames and EMCY: not CiA 301's own)
        assert names <= {s.name for s in msg.signals} <= names | {"CRC"}, cls
    choices = {
        ("NMT", "COMMAND"): NmtCommand,
        ("EMCY", "NMT_STATE"): NmtState,
        ("EMCY", "ERROR_CODE"): FaultCode,
        ("GAIN", "TOPOLOGY"): TopologyCode,
    }
    for (message, signal), enum in choices.items():
        sig = db.get_message_by_name(message).get_signal_by_name(signal)
        assert {int(v): str(n) for v, n in sig.choices.items()} == {e.value: e.name for e in enum}
    # a heartbeat says CANopen's states: the board's but safe state
    beat = db.get_message_by_name("HEARTBEAT").get_signal_by_name("STATE").choices
    assert {int(v): str(n) for v, n in beat.items()} == {
        e.value: e.name for e in NmtState if e != NmtState.SAFE
    }
    ids = [db.get_message_by_name(c.MESSAGE).frame_id for c in FRAME_TYPES]
    assert ids == sorted(ids)


def test_ids_are_where_cia_301_puts_a_devices_and_its_masters() -> None:
    """The predefined connection set: NMT 0x000, EMCY 0x080 + node, TPDO1 0x180 + node,
    RPDO1-4 of node id_offset (the gateway's), SDO 0x580/0x600 + node, heartbeat 0x700 +
    node; nothing in CiA 301's restricted ranges."""
    codec = Codec(12, id_offset=20)
    assert codec.frame_id(Nmt) == 0x000
    assert [codec.frame_id(c, 3) for c in (Emcy, State, SdoResponse, SdoRequest, Heartbeat)] == [
        0x080 + 23, 0x180 + 23, 0x580 + 23, 0x600 + 23, 0x700 + 23,
    ]  # fmt: skip
    assert [codec.frame_id(c) for c in (Sync, Reference, Gain, Safe)] == [
        0x200 + 20, 0x300 + 20, 0x400 + 20, 0x500 + 20,
    ]  # fmt: skip
    restricted = [(0x001, 0x07F), (0x101, 0x180), (0x6E0, 0x6FF), (0x780, 0x7FF)]
    for i in codec.ids(*FRAME_TYPES):
        assert not any(lo <= i <= hi for lo, hi in restricted), hex(i)


def test_id_offset_moves_every_frame_and_is_checked() -> None:
    a, b = Codec(12), Codec(12, id_offset=0x20)
    assert a.shared == [Nmt]  # NMT's 0x000: every network's
    assert set(a.own_ids()).isdisjoint(b.own_ids())
    assert set(a.own_ids()) | {0x000} == set(a.ids(*FRAME_TYPES))
    assert b.frame_id(Sync) == 0x220 and b.frame_id(State, 3) == 0x1A3
    with pytest.raises(ProtocolError, match=r"node-IDs 1..127 \(N \+ id_offset <= 127\)"):
        Codec(100, id_offset=28)
    with pytest.raises(ProtocolError, match="one bus per arm"):
        Codec(128)


def test_encoding_refuses_values_outside_the_dbc() -> None:
    codec = Codec(4)
    with pytest.raises(ProtocolError, match=r"STATE.X = nan outside"):
        codec.encode(State(1, float("nan"), 0, 0, True, False, False, 0))
    with pytest.raises(ProtocolError, match=r"REF.SIGMA = 0 outside the DBC range \[1, 512\]"):
        codec.encode(Reference(1.0, 0, 0, 0))
    assert (Emcy, State, SdoResponse, SdoRequest, Heartbeat) == PER_MODULE


def raw(arbitration_id: int, data: bytes, **kw: bool) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, **kw)


def state_bytes(x: float, k: int = 1, alive: int = 1) -> bytes:
    codec = Codec(4)
    msg = codec.encode(State(2, 1.0, k, 0, True, False, False, alive))
    data = bytearray(msg.data)
    data[0:4] = struct.pack("<f", x)
    return codec.seal(msg.arbitration_id, bytes(data))  # a valid CRC: the later checks run


BAD = {
    RejectReason.UNKNOWN_ID: (raw(0x7F0, bytes(8)), "id 0x7F0", "no frame of this system"),
    RejectReason.WRONG_LENGTH: (raw(0x182, bytes(5)), "id 0x182", "STATE has 5 bytes"),
    RejectReason.WRONG_FORMAT: (
        can.Message(arbitration_id=0x182, data=bytes(8), is_fd=True, is_extended_id=False),
        "id 0x182",
        "CAN FD",
    ),
    RejectReason.BAD_CRC: (
        raw(0x182, state_bytes(5.0)[:7] + b"\x00"),
        "STATE CRC 0x00",
        "expected 0x",
    ),
    RejectReason.NON_FINITE: (raw(0x182, state_bytes(float("nan"))), "STATE.X = nan", "id 0x182"),
    RejectReason.OUT_OF_RANGE: (raw(0x182, state_bytes(3e7)), "STATE.X = 3e+07", "outside"),
}


@pytest.mark.parametrize("reason", list(BAD))
def test_each_bad_frame_is_counted_reported_and_dropped(reason: RejectReason) -> None:
    reports: list[Rejected] = []
    guard = RxGuard(Codec(4), on_reject=reports.append)
    msg, *expected = BAD[reason]
    assert guard.accept(msg) is None
    assert guard.counts == {reason: 1}
    assert len(reports) == 1 and reports[0].data == bytes(msg.data)
    for part in expected:
        assert part in str(reports[0])
    good = raw(0x182, state_bytes(5.0))
    assert isinstance(guard.accept(good), State)
    assert guard.accepted == 1 and guard.rejected == 1


def test_out_of_range_integer_choice_is_rejected() -> None:
    guard = RxGuard(Codec(4))
    data = bytearray(Codec(4).encode(Emcy(1, FaultCode.NONE, 0, NmtState.BOOT_UP, 0, 0)).data)
    data[3] = 3  # NMT_STATE 3 is in 0..144 but not a defined state
    assert guard.accept(raw(0x081, Codec(4).seal(0x081, bytes(data)))) is None
    assert guard.counts == {RejectReason.OUT_OF_RANGE: 1}
    assert "NmtState" in str(guard.recent[-1])


def test_repeated_and_stale_alive_counters_are_dropped_gaps_counted() -> None:
    guard = RxGuard(Codec(4))
    seq = [3, 4, 4, 1, 7, 8]
    results = [guard.accept(raw(0x182, state_bytes(1.0, alive=a))) for a in seq]
    assert [r is not None for r in results] == [True, True, False, False, True, True]
    assert guard.counts == {RejectReason.REPEATED_ALIVE: 1, RejectReason.STALE_ALIVE: 1}
    assert guard.alive_gaps == 2  # 4 -> 7 lost two frames
    guard.forget(State, 2)
    assert guard.accept(raw(0x182, state_bytes(1.0, alive=0))) is not None


def test_alive_counter_resyncs_after_a_long_silence() -> None:
    guard = RxGuard(Codec(4))
    ok = [
        guard.accept(raw(0x182, state_bytes(1.0, alive=a))) is not None for a in (0, 1, 12, 13, 14)
    ]
    assert ok == [True, True, False, True, True]
    assert guard.counts == {RejectReason.STALE_ALIVE: 1}


def test_exported_dbc_decodes_every_module_frame_with_plain_cantools(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bus.dbc"
    assert main(["dbc", "--modules", "5", "--offset", "0x20", "--export", str(out)]) == 0
    db = cantools.database.load_file(str(out))
    assert isinstance(db, cantools.database.can.Database)
    codec = Codec(5, id_offset=0x20)
    msg = codec.encode(State(3, 101.5, 7, 1, True, False, False, 2))
    decoded = db.decode_message(msg.arbitration_id, bytes(msg.data))
    assert db.get_message_by_frame_id(msg.arbitration_id).name == "STATE_3"
    assert isinstance(decoded, dict)
    assert decoded["X"] == 101.5 and decoded["K"] == 7 and decoded["N_APPLIED"] == 1
    assert main(["dbc", "--config", "config/mmc.yaml"]) == 0
    table = capsys.readouterr().out
    assert "0x181-0x184  STATE" in table and "0x200        SYNC" in table


def test_on_a_can_fd_network_the_protocols_frames_are_fd_and_cia_301s_classic() -> None:
    """The DBC's ThmasFrameFormat: SYNC, REF, GAIN, SAFE and STATE are CAN FD frames with bit
    rate switching (``can.fd``), NMT, EMCY, SDO and heartbeat stay classic; a frame of the other
    format is dropped as such, naming why (with or without bit rate switching is the same
    frame: BRS is the bus's speed, not its content)."""
    fd, classic = Codec(4, fd=True), Codec(4)
    network = (Sync(0, 5, 0b1011), Reference(10.0, 0, 2, 1), Gain(0.25, 4, TopologyCode.RING,
               True, 1), Safe(0), State(2, 1.5, 5, 1, True, False, False, 3))  # fmt: skip
    cia = (Nmt(NmtCommand.START, 0), Heartbeat(1, NmtState.OPERATIONAL),
           Emcy(1, FaultCode.NONE, 0, NmtState.OPERATIONAL, 0, 1), SdoRequest(1, 0x40, 0x1000,
           0, 0), SdoResponse(1, 0x43, 0x1000, 0, 0))  # fmt: skip
    for frame in network + cia:
        msg, plain = fd.encode(frame), classic.encode(frame)
        assert msg.is_fd is msg.bitrate_switch is (frame in network), frame
        assert bytes(msg.data) == bytes(plain.data) and not plain.is_fd
        assert fd.decode(msg) == frame
    guard = RxGuard(fd)
    state = fd.encode(network[-1])
    assert guard.accept(classic.encode(network[-1])) is None  # classic STATE on an FD network
    assert "STATE is a CAN FD frame on this network (can.fd)" in str(guard.recent[-1])
    nmt = classic.encode(cia[0])
    fd_nmt = can.Message(arbitration_id=0, data=nmt.data, is_fd=True, is_extended_id=False)
    assert guard.accept(fd_nmt) is None
    assert "NMT is a classic frame on every network (CiA 301's)" in str(guard.recent[-1])
    assert guard.counts == {RejectReason.WRONG_FORMAT: 2}
    slow = can.Message(arbitration_id=state.arbitration_id, data=state.data, is_fd=True,
                       is_extended_id=False)  # fmt: skip
    assert guard.accept(slow) == network[-1]
    assert RxGuard(classic).accept(state) is None  # and an FD STATE on a classic network


def test_an_fd_networks_exported_dbc_says_so_to_cantools(tmp_path: Path) -> None:
    out = tmp_path / "fd.dbc"
    assert main(["dbc", "--modules", "4", "--fd", "--export", str(out)]) == 0
    db = cantools.database.load_file(str(out))
    assert isinstance(db, cantools.database.can.Database)
    fd = {m.name for m in db.messages if m.is_fd}
    assert fd == {"SYNC", "REF", "GAIN", "SAFE"} | {f"STATE_{i}" for i in range(1, 5)}
    msg = Codec(4, fd=True).encode(State(3, 101.5, 7, 1, True, False, False, 2))
    decoded = db.decode_message(msg.arbitration_id, bytes(msg.data))
    assert isinstance(decoded, dict) and decoded["X"] == 101.5
    classic = tmp_path / "classic.dbc"
    assert main(["dbc", "--modules", "4", "--export", str(classic)]) == 0
    assert not any(m.is_fd for m in cantools.database.load_file(str(classic)).messages)  # type: ignore[union-attr]


@pytest.mark.parametrize("n_modules", [1, 127])
@given(data=st.data())
def test_compiled_layouts_agree_with_cantools(n_modules: int, data: st.DataObject) -> None:
    """The hot path packs with layouts compiled from the DBC; cantools itself must agree."""
    codec = Codec(n_modules)
    frame = data.draw(frames(n_modules))
    msg = codec.encode(frame)
    message = database().get_message_by_name(frame.MESSAGE)
    values = message.decode(bytes(msg.data), decode_choices=False)
    assert message.encode(values, strict=False) == bytes(msg.data)
    for f in fields(frame):
        if f.name != "module":
            assert values[f.name.upper()] == getattr(frame, f.name), f.name


def test_e2e_crc_is_crc8_sae_j1850_over_the_id_and_the_other_bytes() -> None:
    """The table-driven CRC equals crccheck's CRC-8 SAE J1850 on every frame type."""
    codec = Codec(95, id_offset=0x20)
    for frame in (
        Sync(3, 77, 2**40 - 1),
        Reference(-12.5, 255, 512, 15),
        Emcy(95, FaultCode.BAD_FRAME, 0x11, NmtState.SAFE, 4095, 7),
        State(95, 1e6, 4095, -1, True, True, True, 15),
        Safe(95),
    ):
        msg = codec.encode(frame)
        data = bytes(msg.data)
        body = msg.arbitration_id.to_bytes(2, "little") + data[:-1]
        assert data[-1] == Crc8SaeJ1850.calc(body) == e2e.crc8(body)
        assert codec.decode(msg) == frame
    assert e2e.crc8(b"123456789") == 0x4B  # the standard check value


@given(frame=frames(64), bit=st.integers(0, 63))
def test_every_single_bit_error_is_caught(frame: Frame, bit: int) -> None:
    """In every E2E-protected frame (CiA 301's NMT, heartbeat and SDO have CAN's CRC only)."""
    if isinstance(frame, (Nmt, Heartbeat, SdoRequest, SdoResponse)):
        return
    codec = Codec(64)
    msg = codec.encode(frame)
    data = bytearray(msg.data)
    if bit >= 8 * len(data):
        return
    data[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(FrameError) as e:
        codec.decode(raw(msg.arbitration_id, bytes(data)))
    assert e.value.rejected.reason == RejectReason.BAD_CRC


def test_random_frames_in_the_protocols_ids_pass_the_crc_once_in_256() -> None:
    """100,000 random 8-byte payloads on STATE and REF IDs: about 1/256 pass the CRC (and far
    fewer every other check)."""
    codec = Codec(4)
    rng = random.Random(5)
    passed_crc = accepted = 0
    n = 100_000
    for i in range(n):
        ident = (0x182, 0x300)[i % 2]
        msg = raw(ident, rng.randbytes(8))
        try:
            codec.decode(msg)
            accepted += 1
            passed_crc += 1
        except FrameError as e:
            passed_crc += e.rejected.reason != RejectReason.BAD_CRC
    assert 0.6 * n / 256 < passed_crc < 1.4 * n / 256
    assert accepted < passed_crc


def test_a_rejected_frame_never_moves_the_senders_alive_tracking() -> None:
    """Every check first, then state: a STATE of the wrong step (or a bad CRC) with the next
    alive counter is dropped without taking that counter, so the genuine frame that follows,
    carrying it, is accepted."""
    guard = RxGuard(Codec(4))
    assert guard.accept(raw(0x182, state_bytes(1.0, k=7, alive=3)), step=7) is not None
    assert guard.accept(raw(0x182, state_bytes(1.0, k=9, alive=4)), step=8) is None
    assert guard.accept(raw(0x182, state_bytes(1.0, k=8, alive=4)[:7] + b"\x00"), step=8) is None
    assert guard.accept(raw(0x182, state_bytes(1.0, k=8, alive=4)), step=8) is not None
    assert guard.counts == {RejectReason.STALE_STEP: 1, RejectReason.BAD_CRC: 1}
