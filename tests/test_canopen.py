"""A stock CANopen master (python ``canopen``, unchanged) drives the boards: it sees their
boot-up and heartbeat, starts, stops and resets them with NMT, reads and writes their objects
by SDO, finds them with its scanner, hears their EMCY, and loads their EDS. The same for the
Python board and the C core; over a python-can bus in this process (the vcan lane does it over
kernel SocketCAN, and Wireshark's dissector reads the frames)."""

import itertools
import shutil
import struct
import subprocess
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
import canopen
import pytest

from tests.zenoh_rig import wait
from thmas_hil import config
from thmas_hil.assembly import module_rack, rack_spec, rack_thread
from thmas_hil.cli.main import main
from thmas_hil.config import BusSpec
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import FaultCode, Sync, sync_frames
from thmas_hil.protocol.objects import OBJECTS, PRODUCT_CODE, REVISION
from thmas_hil.system import plant_for

_channels = itertools.count()


def in_state(node: canopen.RemoteNode, state: str) -> Callable[[], bool]:
    """Whether the master has heard ``node`` say ``state`` (its last heartbeat)."""
    return lambda: bool(node.nmt.state == state)


def beat_heard(beats: list[int], code: int) -> Callable[[], bool]:
    """Whether a heartbeat with state ``code`` has been heard (the evidence of a state)."""
    return lambda: code in beats


@pytest.fixture(scope="module")
def eds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("eds") / "thmas_board.eds"
    assert main(["dbc", "--eds", str(path)]) == 0
    return path


@contextmanager
def master_and_boards(
    impl: str, id_offset: int = 0, sniffer: list[can.Message] | None = None
) -> Iterator[tuple[canopen.Network, Any]]:
    """A canopen master on a virtual bus, then the boards of config/pumps.yaml powered on;
    ``sniffer`` gets every frame on the bus."""
    data = config.load("config/pumps.yaml").model_dump(mode="json")
    data["modules"] |= {"impl": impl, "watchdog": 0.3, "heartbeat": 0.2}
    data["can"]["id_offset"] = id_offset
    cfg = config.parse(data)
    channel = f"canopen-{next(_channels)}"
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, receive_own_messages=False)
    tap = can.Bus(interface="virtual", channel=channel)
    notifier = can.Notifier(tap, [sniffer.append] if sniffer is not None else [])
    try:
        spec = rack_spec(cfg, range(1, cfg.system.N + 1), plant_for(cfg))
        rack = module_rack(spec, BusSpec("virtual", channel))
        with rack_thread(rack):
            yield network, rack
    finally:
        network.disconnect()
        notifier.stop()
        tap.shutdown()


@pytest.mark.parametrize("impl", ["python", "c"])
def test_a_stock_canopen_master_drives_the_boards(impl: str, eds: Path) -> None:
    with master_and_boards(impl, id_offset=10) as (network, rack):
        nodes = {i: network.add_node(10 + i, str(eds)) for i in (1, 2, 3, 4)}
        beats: dict[int, list[int]] = {i: [] for i in nodes}  # each node's heartbeats heard
        for i, n in nodes.items():
            n.nmt.add_heartbeat_callback(beats[i].append)
            n.sdo.RESPONSE_TIMEOUT = 60.0  # a hang's limit: a busy host answers late, not wrong
        # boot-up and heartbeats: every board pre-operational
        for node in nodes.values():
            node.nmt.wait_for_heartbeat(30)
            wait(in_state(node, "PRE-OPERATIONAL"), 60, "heartbeat")
        # SDO: the identity object and the device type, by index and by the EDS's names
        node = nodes[2]
        assert node.sdo[0x1000].raw == 0
        identity = node.sdo["Identity object"]
        assert identity["Product code"].raw == PRODUCT_CODE
        assert identity["Revision number"].raw == REVISION
        assert identity["Serial number"].raw == 12  # the node-ID
        assert node.sdo[0x2000].raw == pytest.approx(rack.board(2).x, rel=1e-6)
        node.sdo[0x1017].raw = 50  # heartbeat every 50 ms
        assert node.sdo[0x1017].raw == 50
        with pytest.raises(canopen.SdoAbortedError, match="0x06010002"):
            node.sdo[0x1018][2].raw = 1  # read only
        with pytest.raises(canopen.SdoAbortedError, match="0x06020000"):
            node.sdo.upload(0x6000, 0)  # no such object
        # NMT: start one, stop it, back to pre-operational (each seen in its heartbeat: the
        # master takes a commanded state as its own at once), start all, reset one
        for state, code in (("OPERATIONAL", 5), ("STOPPED", 4), ("PRE-OPERATIONAL", 0x7F)):
            beats[2].clear()
            node.nmt.state = state
            wait(beat_heard(beats[2], code), 60, f"{state} heartbeat")
        assert rack.board(2).nmt.name == "PRE_OPERATIONAL"
        network.nmt.state = "OPERATIONAL"  # node 0: every node on the bus
        for n in nodes.values():
            wait(in_state(n, "OPERATIONAL"), 60, "operational heartbeat")
        # no SYNC comes (no gateway): each board's watchdog trips, said by EMCY 0x8100
        for n in nodes.values():
            wait(lambda: [e.code for e in n.emcy.active] == [FaultCode.SYNC_WATCHDOG], 60, "EMCY")  # noqa: B023
            assert n.emcy.active[0].register == 0x11  # generic and communication error
            assert n.sdo[0x1001].raw == 0x11 and n.sdo[0x2001].raw == FaultCode.SYNC_WATCHDOG
        # the scanner finds them (by their SDO answers), and nothing else (last: its answers
        # would wait in the SDO clients' queues)
        network.scanner.search()
        wait(lambda: set(network.scanner.nodes) >= {11, 12, 13, 14}, 60, "scanner answers")
        assert set(network.scanner.nodes) == {11, 12, 13, 14}
        heard: list[int] = []  # the master's heartbeat callback: 0 is a boot-up
        nodes[3].nmt.add_heartbeat_callback(heard.append)
        nodes[3].nmt.state = "RESET"
        wait(lambda: heard[:2] == [0, 0x7F], 60, "boot-up, then pre-operational, after a reset")


def test_the_eds_is_read_by_canopen(eds: Path) -> None:
    """``thmas-hil dbc --eds``: canopen imports it as a RemoteNode's dictionary, with every
    object of thmas_hil.protocol.objects."""
    od = canopen.import_od(str(eds), 7)
    identity, heartbeat, device = od[0x1018], od[0x1017], od[0x1000]
    assert isinstance(identity, canopen.objectdictionary.ODRecord)
    assert identity[4].default == 7  # $NODEID
    assert (
        isinstance(heartbeat, canopen.objectdictionary.ODVariable) and heartbeat.access_type == "rw"
    )
    assert isinstance(device, canopen.objectdictionary.ODVariable) and device.access_type == "const"
    x = od["State x_i"]
    assert isinstance(x, canopen.objectdictionary.ODVariable)
    assert x.data_type == canopen.objectdictionary.REAL32
    assert {e.index for e in OBJECTS} == set(od.indices)


def write_pcap(path: Path, frames: list[can.Message]) -> None:
    """Frames as a pcap file of link type LINKTYPE_CAN_SOCKETCAN (227), as ``tshark -i vcan0``
    would have captured them."""
    with path.open("wb") as f:
        f.write(struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 227))
        for i, m in enumerate(frames):
            data = bytes(m.data)
            pkt = struct.pack(">IB3x", m.arbitration_id, len(data)) + data.ljust(8, b"\0")
            f.write(struct.pack("<IIII", i, 0, len(pkt), len(pkt)) + pkt)


def test_wireshark_decodes_nmt_heartbeat_emcy_and_sdo_as_canopen(tmp_path: Path) -> None:
    """What a stock master and the boards put on the bus, read by Wireshark's CANopen dissector
    (``tshark``, a Debian package tools/test installs): NMT, boot-up and heartbeat, EMCY, SDO,
    STATE as a PDO; its summary of each frame names it so."""
    tshark = shutil.which("tshark")
    assert tshark, "tshark (Debian package) is needed; tools/test installs it"
    seen: list[can.Message] = []
    with master_and_boards("c", sniffer=seen) as (network, _):
        node = network.add_node(1)
        node.sdo.RESPONSE_TIMEOUT = 60.0  # a hang's limit: a busy host answers late, not wrong
        beats: list[int] = []
        node.nmt.add_heartbeat_callback(beats.append)
        node.nmt.wait_for_heartbeat(30)
        node.nmt.state = "OPERATIONAL"  # (the master takes it as done at once: not evidence)
        wait(beat_heard(beats, 5), 60, "the operational heartbeat")
        codec = Codec(4)
        for seg in sync_frames(0, [1], 4):  # one SYNC: every board's STATE (TPDO1) answers
            network.send_message(codec.frame_id(Sync), bytes(codec.encode(seg).data))
        # then no SYNC: the watchdog trips (EMCY)
        wait(lambda: any(m.arbitration_id == 0x081 for m in seen), 60, "EMCY")
        assert node.sdo.upload(0x1018, 4) == (1).to_bytes(4, "little")
    write_pcap(tmp_path / "bus.pcap", seen)
    done = subprocess.run(
        [tshark, "-r", str(tmp_path / "bus.pcap"), "-d", "can.subdissector,canopen",
         "-T", "fields", "-e", "can.id", "-e", "_ws.col.Info"],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    info = {int(i): text for i, text in (line.split("\t", 1) for line in done.stdout.splitlines())}
    assert info[0x000].startswith("NMT: Start remote node"), info[0x000]
    assert "NMT Error Control" in info[0x701], info[0x701]
    assert info[0x081].startswith("EMCY"), info[0x081]
    assert info[0x181].startswith("PDO1 (tx)"), info[0x181]
    assert "SDO" in info[0x601] and "SDO" in info[0x581], (info[0x601], info[0x581])
    boot = [text for i, text in (line.split("\t", 1) for line in done.stdout.splitlines())
            if int(i) == 0x701]  # fmt: skip
    assert any("Boot-up" in t for t in boot) and any("Operational" in t for t in boot), boot
