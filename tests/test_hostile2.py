"""Hostile input, round two (issue 24): what the first round's fixes still let through.

Each test here failed on the main branch before this round (c8c1789)."""

import itertools
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import tracemalloc
import types
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
import yaml
import zenoh

from tests.conftest import ROOT, example
from tests.test_firmware_c import Pair
from tests.zenoh_rig import gateway_process, wait, wait_progress, write_system
from thmas_hil import config
from thmas_hil.algorithm.topology import topology
from thmas_hil.apps.bridge import GatewayBridge
from thmas_hil.apps.commands import Limits
from thmas_hil.apps.commands import check as check_command
from thmas_hil.apps.supervisor import BURST
from thmas_hil.cli.main import main
from thmas_hil.errors import CommandError, ConfigError, ThmasError, WireError, ZenohError
from thmas_hil.link.keys import GatewayKeys
from thmas_hil.link.messages import Command, Level, StepTelemetry
from thmas_hil.link.wire import decode_event, decode_telemetry, encode_telemetry
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import (
    FaultCode,
    Frame,
    Gain,
    Nmt,
    NmtCommand,
    NmtState,
    Reference,
    Safe,
    TopologyCode,
    sync_frames,
)
from thmas_hil.system import resolve
from thmas_hil.testing.campaign import emulated_rig
from thmas_hil.transport.canbus import open_bus
from thmas_hil.transport.files import Folder
from thmas_hil.transport.loopback import zenoh_endpoint
from thmas_hil.transport.zenoh_roles import client_spec, gateway_spec, router_spec
from thmas_hil.transport.zenoh_session import (
    SessionSpec,
    build_config,
    check_listen,
    matched,
    open_session,
)


def _foreign_address() -> tuple[str, str] | None:
    """An interface of this machine with a non-loopback IPv4 address (name, address)."""
    for name, addrs in psutil.net_if_addrs().items():
        for a in addrs:
            if a.family == socket.AF_INET and not a.address.startswith("127."):
                return name, a.address
    return None


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/0:7447",
        "tcp/0x0:7447",
        "tcp/0.0.0.0:7447",
        "tcp/[::]:7447",
        "tcp/[::ffff:0.0.0.0]:7447",
        "tcp/[::ffff:0:0]:7447",
        "udp/0:7447",
        "tcp/0.0.0.0:7447#iface=lo",
    ],
)
def test_listening_on_every_interface_is_refused_however_it_is_spelt(endpoint: str) -> None:
    with pytest.raises(ZenohError, match="is every interface"):
        build_config(SessionSpec(listen=(endpoint,)))
    data = example("pumps")
    data["zenoh"] = {"gateways": {"gw0": endpoint}}
    with pytest.raises(ZenohError):  # the gateway's own session, as `gateway --zenoh` opens it
        build_config(gateway_spec(config.parse(data), "gw0"))
    data["zenoh"] = {"router": endpoint}
    with pytest.raises(ZenohError):  # and the router's
        build_config(router_spec(config.parse(data)))


@pytest.mark.parametrize(
    "endpoint",
    ["tcp/127.0.0.1:0", "tcp/127.1:0", "tcp/2130706433:0", "tcp/localhost:0", "tcp/[::1]:0",
     "tcp/[::ffff:127.0.0.1]:0", "tcp/127.0.0.1:0#iface=lo"],
)  # fmt: skip
def test_loopback_is_accepted_however_it_is_spelt(endpoint: str) -> None:
    assert check_listen(endpoint) is None
    build_config(SessionSpec(listen=(endpoint,)))


@pytest.mark.parametrize(
    "endpoint",
    ["unixsock-stream//tmp/zenoh.sock", "vsock/VMADDR_CID_ANY:7447", "serial//dev/ttyS0",
     "tcp/7447", "tcp/127.0.0.1:99999", "tcp/no-such-host.invalid:7447"],
)  # fmt: skip
def test_endpoints_that_are_not_loopback_ip_are_refused(endpoint: str) -> None:
    with pytest.raises(ZenohError, match="listen endpoint"):
        check_listen(endpoint)


def test_a_network_address_needs_its_interface_named() -> None:
    """An address of a real interface is refused unless the config names that interface
    (then it is listened on, with a warning that says so)."""
    found = _foreign_address()
    assert found is not None, "this machine has no non-loopback IPv4 address to try"
    name, address = found
    endpoint = f"tcp/{address}:0"
    with pytest.raises(ZenohError, match=r"not loopback .* zenoh\.interfaces"):
        check_listen(endpoint)
    with pytest.raises(ZenohError):
        check_listen(endpoint, ("lo",))  # another interface's name does not do
    warning = check_listen(endpoint, (name,))
    assert warning is not None and address in warning and name in warning
    data = example("pumps")
    data["zenoh"] = {"gateways": {"gw0": endpoint}, "interfaces": [name]}
    build_config(gateway_spec(config.parse(data), "gw0"))


# -- boards: a state outside what STATE carries ---------------------------------------------
def _diverging(impl: str) -> config.Config:
    """k_fb far past Theorem 1 (allowed): the states grow without bound."""
    data = example("pumps")
    data["control"] |= {"k_fb": 0.8, "allow_unstable_gain": True}
    data["modules"] = {"impl": impl}
    data["gateway"] = {"lost_after": 3}
    return config.parse(data)


@pytest.mark.parametrize("impl", ["python", "c"])
def test_a_state_the_frame_cannot_carry_is_a_board_fault(impl: str) -> None:
    """Python boards used to let a ProtocolError escape (every board stopped); C boards sent
    states the gateway rejected. Now each board reports STATE_RANGE (EMCY), goes to safe
    state and sends no STATE; the gateway counts no rejected frame and loses them."""
    cfg = _diverging(impl)
    with emulated_rig(cfg, 400) as r:
        r.gateway.run(400)
    faults = [e for e in r.gateway.events if e.kind == "module_fault"]
    assert {e.data["module"] for e in faults} == {1, 2, 3, 4}
    assert all(e.data["fault"] == "STATE_RANGE" for e in faults)
    assert r.gateway.guard.rejected == 0
    assert {e.data["module"] for e in r.gateway.events if e.kind == "module_lost"} == {1, 2, 3, 4}
    assert r.gateway.verdict() is not None  # every module lost: the run failed, and says so


def test_python_and_c_boards_fault_alike_frame_for_frame() -> None:
    """The same diverging steps fed to the Python board and the C core: byte-identical frames
    (STATE while carried, then one EMCY with the fault and no STATE; START refused while the
    state is still out of range), bit-identical states."""
    data = {
        "system": {"name": "div", "N": 2, "Ts": 1.0e-4, "M": 10, "steps": 100},
        "plant": {"kind": "integrator", "w": 5.0},
        "control": {"k_fb": 0.9, "quantised": False, "allow_unstable_gain": True},
        "initial": {"x": [100.0, 0.0]},
        "supervisor": {"profile": [{"m": 0, "sigma": 1, "x_L": 0.0}]},
        "modules": {"watchdog": 5.0, "heartbeat": 60.0},
    }
    cfg = config.parse(data)
    pair = Pair(cfg, 1)
    codec = Codec(2)
    pair.boot()
    for frame in (Nmt(NmtCommand.START, 0), Gain(0.9, 2, TopologyCode.RING, False, 1),
                  Reference(0.0, 0, 1, 1)):  # fmt: skip
        pair.frame(codec.encode(frame))
    for k in range(12):
        for seg in sync_frames(k, [1], 2):
            pair.frame(codec.encode(seg))
    board = pair.py
    assert board.fault == FaultCode.STATE_RANGE and board.nmt == NmtState.SAFE
    assert board.counters.out_of_range == 1 and pair.c.counters.out_of_range == 1
    pair.frame(codec.encode(Nmt(NmtCommand.START, 1)))  # refused: still out of range
    assert board.nmt == NmtState.SAFE and pair.c.nmt == NmtState.SAFE


# -- forged well-formed frames on the gateway's own IDs -------------------------------------
def _forge_during(cfg: config.Config, steps: int) -> tuple[Any, list[str]]:
    """A run in which another node sends, at k = 50, a REF with x_L + 40, a GAIN with 400 x
    k_fb, a SAFE and a SYNC for the next step, each well formed (a valid CRC). (NMT on 0x000 is
    not the gateway's own: CiA 301 lets any NMT master send it.)"""
    with emulated_rig(cfg, steps) as r:
        codec = r.codec
        tap = open_bus(r.bus)
        sent: list[str] = []

        def forge() -> None:
            while r.gateway.k < 50:
                time.sleep(0.001)
            k = r.gateway.k
            frames: list[Frame] = [
                Reference(cfg.supervisor.profile[0].x_L + 40.0, 0, 4, 9),  # type: ignore[operator]
                Gain(cfg.control.k_fb * 400, cfg.system.N, TopologyCode.RING, False, 9),
                Safe(0),
                *sync_frames(k + 1, [1, 2], cfg.system.N),
            ]
            for frame in frames:
                tap.send(codec.encode(frame))
                sent.append(type(frame).__name__)

        thread = threading.Thread(target=forge)
        thread.start()
        r.gateway.run(steps)
        thread.join(10)
        tap.shutdown()
    return r.gateway, sent


def test_frames_on_the_gateways_own_ids_that_it_did_not_send_are_counted() -> None:
    data = example("pumps")
    gw, sent = _forge_during(config.parse(data), 200)
    assert sent == ["Reference", "Gain", "Safe", "Sync"]
    assert gw.counters.foreign_frames == 4
    events = [e for e in gw.events if e.kind == "foreign_frame"]
    assert events and events[0].level == Level.ERROR and "another node sends" in events[0].text


def test_a_foreign_frame_can_stop_the_run() -> None:
    """``gateway.on_foreign_frame: stop``: the first forged frame ends the run, every module
    to safe state, and the run fails with the reason."""
    data = example("pumps")
    data["gateway"] = {"on_foreign_frame": "stop"}
    gw, _ = _forge_during(config.parse(data), 2000)
    assert gw.k < 2000 and gw.halted is not None and "on_foreign_frame = stop" in gw.halted
    assert gw.verdict() == gw.halted
    assert any(e.kind == "safe_state" for e in gw.events)


# -- config and signals ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "said"),
    [
        ("system: {N: " + "9" * 5000 + "}\n", "not a usable config"),
        ("system: " + "[" * 20000 + "]" * 20000 + "\n", "not a usable config"),
        ("x: " + "a" * (2 << 20) + "\n", "at most"),
        ("\xff\xfe\n", "not UTF-8"),
    ],
    ids=["5000-digits", "deep", "huge", "not-utf8"],
)
def test_a_hostile_config_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, said: str
) -> None:
    path = tmp_path / "bad.yaml"
    path.write_bytes(text.encode("utf-8", "surrogateescape") if "\xff" not in text else b"\xff\xfe")
    assert main(["simulate", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0] and "Traceback" not in err[0], err


def test_a_step_count_past_the_bound_is_refused_with_its_key() -> None:
    data = example("pumps")
    data["system"]["steps"] = 10**13
    with pytest.raises(ConfigError, match=r"system\.steps"):
        config.parse(data)


def test_nothing_of_size_k_is_allocated_before_it_is_needed() -> None:
    """``steps: 1e8`` allocated 1.7 GB before step 0 (w(k) for every k, for Theorem 1's w):
    resolving the system now holds a few MB, whatever K is."""
    data = example("mmc")
    data["system"]["steps"] = 10**8
    cfg = config.parse(data)
    tracemalloc.start()
    try:
        system = resolve(cfg)
        assert system.w_max > 0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 64e6, peak


def test_a_run_too_big_for_this_machine_is_refused_before_it_starts(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``steps: 1e12`` was a numpy MemoryError traceback: the memory a run would hold is
    checked against the machine's first, in one line with the numbers."""
    assert main(["simulate", "config/pumps.yaml", "--steps", str(10**12)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "system.steps" in err[0] and "GB" in err[0], err


@pytest.mark.parametrize("k_fb", [1e-320, 1e-39, 2e6])
def test_a_gain_gain_cannot_carry_is_refused_with_the_number(k_fb: float) -> None:
    """k_fb = 1e-320 was "applied" while the float32 GAIN frame carried 0.0."""
    data = example("pumps")
    data["control"] |= {"k_fb": k_fb, "allow_unstable_gain": True}
    with pytest.raises(ConfigError, match=r"GAIN carries a float32"):
        config.parse(data)
    cmd = Command(k_fb=k_fb, id=7)
    lim = Limits(4, 4, 4, 0.002, 200.0, topology("ring"), False, True)
    with pytest.raises(CommandError, match=r"GAIN carries a float32"):
        check_command(cmd, lim)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_while_run_starts_stops_it_at_once_with_the_true_reason(
    tmp_path: Path, sig: int
) -> None:
    """SIGINT or SIGTERM in the first moments of ``run`` (it was ignored by the start-up
    waits, and the run then ended "no module answered in 0 steps"): exit 130, no steps run,
    no traceback and no wrong reason."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "thmas_hil.cli", "run", "config/mmc-3phase.yaml", "--out",
         str(tmp_path / "run")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stderr is not None
    assert "run folder" in proc.stderr.readline()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, out + err
    assert "Traceback" not in err and "no module answered" not in err, err


# -- files and symlinks ---------------------------------------------------------------------
def test_run_force_into_a_folder_of_symlinks_replaces_them(tmp_path: Path) -> None:
    """``run --force`` into a folder whose entries are symlinks to someone's files: the links
    are replaced by the run's files; nothing is written through them."""
    out = tmp_path / "run"
    out.mkdir()
    victims = {}
    for name in ("recording.rrd", "config.json", "summary.json", "events.log", "zenoh-users"):
        victim = tmp_path / f"victim-{name}"
        victim.write_text("precious")
        (out / name).symlink_to(victim)
        victims[name] = victim
    assert main(["run", "config/pumps.yaml", "--steps", "30", "--out", str(out), "--force"]) == 0
    for name, victim in victims.items():
        assert victim.read_text() == "precious", name
        assert not (out / name).is_symlink() and (out / name).stat().st_size > 0, name


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "config/pumps.yaml", "--steps", "20", "--out", "{link}"],
        ["simulate", "config/pumps.yaml", "--steps", "20", "--rrd", "{link}"],
        ["run", "config/pumps.yaml", "--steps", "20", "--log", "{link}"],
        ["check", "config/pumps.yaml", "--config", "config/pumps.yaml", "--rrd", "{link}"],
    ],
    ids=["simulate-out", "simulate-rrd", "run-log", "check-rrd"],
)
def test_a_dangling_symlink_as_an_output_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str]
) -> None:
    """A dangling symlink given as an output used to create its target."""
    target = tmp_path / "elsewhere" / "target"
    target.parent.mkdir()
    suffix = {"--out": ".npz", "--rrd": ".rrd", "--log": ".log"}[args[-2]]
    link = tmp_path / f"out{suffix}"
    link.symlink_to(target.with_suffix(suffix))
    argv = [a.replace("{link}", str(link)) for a in args]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "symbolic link" in err[0], err
    assert not target.with_suffix(suffix).exists()
    # with --force the link itself is replaced, never followed
    if args[0] == "simulate":
        assert main([*argv, "--force"]) == 0
        assert not link.is_symlink() and not target.with_suffix(suffix).exists()


def test_a_run_folder_swapped_for_a_symlink_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Whoever owns ``runs/`` could swap a new run folder for a symlink between its making
    and its use: it is entered by descriptor, never through a symlink, and must be ours."""
    victim = tmp_path / "victim"
    victim.mkdir()
    real_mkdir = os.mkdir

    folder = tmp_path / "runs" / "x"

    def swapped(path: Any, mode: int = 0o777, **kw: Any) -> None:
        real_mkdir(path, mode, **kw)
        if Path(path) == folder:
            os.rmdir(path)
            os.symlink(victim, path)  # the swap, as another user would make it

    monkeypatch.setattr(os, "mkdir", swapped)
    with pytest.raises(ThmasError, match="symbolic link"):
        Folder.create(folder)
    monkeypatch.undo()
    assert list(victim.iterdir()) == []
    other = tmp_path / "theirs"
    other.mkdir()
    os.chown(other, 65534, 65534)
    with pytest.raises(ThmasError, match="belongs to another user"):
        Folder.create(other, force=True)


# -- a flood of malformed commands --------------------------------------------------------------
BLOCK = zenoh.CongestionControl.BLOCK


def _rss(pid: int) -> float:
    return psutil.Process(pid).memory_info().rss / 1e6


BATCHES = 8


@pytest.mark.timeout(3600)  # (its waits are by evidence: acks keep coming)
def test_a_flood_of_malformed_commands_leaves_every_process_flat(tmp_path: Path) -> None:
    """400,000 malformed commands from the supervisor's account: the gateway answers each
    readable one (an ack) and summarises them in one event per period instead of an event
    each, so the supervisor (which throttles what it says) and the recorder (which records
    the summaries) stay flat too: after the first 200,000 (warm-up), no process's RSS grows
    with the commands (see below); the supervisor's output is a few lines, not one per
    refusal."""
    path = write_system(
        tmp_path, ["gw0"], steps=10**6, gateway={"mode": "realtime", "keep_trajectory": False}
    )
    cfg = config.load(path)
    gk = GatewayKeys(cfg.system.name, "gw0")
    logs = {n: (tmp_path / f"{n}.log").open("w") for n in ("sup", "rec")}
    cli = [sys.executable, "-m", "thmas_hil.cli.main"]
    procs: dict[str, subprocess.Popen[Any]] = {
        "sup": subprocess.Popen([*cli, "supervisor", "--config", str(path)], cwd=ROOT,
                                stdout=logs["sup"], stderr=subprocess.STDOUT),
        "rec": subprocess.Popen([*cli, "record", "--config", str(path), "--out",
                                 str(tmp_path / "rec.rrd")], cwd=ROOT,
                                stdout=logs["rec"], stderr=subprocess.STDOUT),
    }  # fmt: skip
    acks: list[int] = []  # (the supervisor's own commands are acknowledged too)
    try:
        with (
            gateway_process(path, "gw0", tmp_path / "gw0.log") as gw,
            open_session(client_spec(cfg, "supervisor")) as session,
        ):
            procs["gw"] = gw
            sub = session.declare_subscriber(
                gk.ack, lambda s: acks.append(json.loads(s.payload.to_bytes())["id"])
            )
            pub = session.declare_publisher(
                gk.cmd, congestion_control=zenoh.CongestionControl.BLOCK
            )
            wait(lambda: matched(pub), 120, "the gateway's command subscriber")
            wait(lambda: "recording gw0" in (tmp_path / "rec.log").read_text(), 120, "the recorder")
            rss: list[dict[str, float]] = []
            for batch in range(BATCHES):
                for i in range(50_000):
                    pub.put(b'{"schema":1,"id":%d,"sigma":"two"}' % (10**6 + batch * 50_000 + i))
                wait_progress(
                    lambda b=batch: len(acks) >= (b + 1) * 50_000, acks.__len__, 120, "the acks"
                )
                time.sleep(1.0)
                rss.append({n: _rss(p.pid) for n, p in procs.items()})
            sub.undeclare()  # type: ignore[no-untyped-call]
            assert gw.poll() is None
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
            p.wait(60)
        for f in logs.values():
            f.close()
    print("RSS (MB) after each 50,000:", rss)
    assert sorted(a for a in acks if a >= 10**6) == list(range(10**6, 10**6 + BATCHES * 50_000))
    for name in procs:
        # after four batches of warm-up, half the batches of 50,000 grow under 2.5 MB each:
        # 50 bytes a command (the bug this guards against kept 7 KB a command, 350 MB a
        # batch). Zenoh's buffers and glibc's arenas grow in steps, to the highest backlog a
        # busy host made them hold (measured beside a second lane: one step of 18 MB, then
        # flat); a leak grows with every batch, so the lower median tells them apart.
        growth = sorted(b[name] - a[name] for a, b in itertools.pairwise(rss[3:]))
        assert growth[(len(growth) - 1) // 2] < 2.5, (name, rss)
    said = (tmp_path / "sup.log").read_text().splitlines()
    _assert_summarised(said)


def _assert_summarised(said: list[str]) -> None:
    """The supervisor's refusals are summarised: at most :data:`BURST` lines for each summary
    ("... (and N more like it in 1 s)"), and the lines and counts together say each refusal
    it heard exactly once (its last line: "A/T commands applied", so T - A refused). The
    number of lines itself grows with how long the flood took (a line a second), so it is
    not what is asserted: a busy host makes the flood slower, not the throttle worse."""
    refused = [line for line in said if " refused at k = " in line]
    counts = [int(m[1]) for line in refused if (m := re.search(r"\(and (\d+) more like it", line))]
    told = len(refused) - len(counts) + sum(n + 1 for n in counts)
    end = re.search(r"(\d+)/(\d+) commands applied", said[-1])
    assert end is not None, said[-3:]
    assert told == int(end[2]) - int(end[1]), (told, said[-1])
    assert counts and len(refused) - len(counts) <= BURST * (len(counts) + 1), (
        len(refused),
        len(counts),
    )


# -- every message from the network, whoever sent it --------------------------------------------
EVENT = b'{"schema":1,"k":3,"level":"info","kind":"x","text":"t","data":{},"source":"gw0"}'


@pytest.mark.parametrize(
    "payload",
    [
        EVENT.replace(b'"k":3', b'"k":1e400'),
        EVENT.replace(b'"k":3', b'"k":' + b"9" * 5000),
        EVENT.replace(b'"k":3', b'"k":-1'),
        EVENT.replace(b'"k":3', b'"k":3.5'),
        EVENT.replace(b'"k":3', b'"k":true'),
        EVENT.replace(b'"level":"info"', b'"level":"loud"'),
        EVENT.replace(b'"text":"t"', b'"text":"' + b"t" * 5000 + b'"'),
        EVENT.replace(b'"data":{}', b'"data":{"a":' + b"[" * 20000 + b"]" * 20000 + b"}"),
        EVENT.replace(b'"data":{}', b'"data":{"a":NaN}'),
        EVENT.replace(b'"data":{}', b'"data":{"a":{"b":1}}'),
        EVENT.replace(b'"schema":1', b'"schema":2'),
        EVENT[:-1] + b',"extra":1}',
        b"[1, 2]",
        b"\xff\xfe",
        b"x" * 100_000,
    ],
)
def test_a_malformed_event_is_a_wire_error_and_nothing_else(payload: bytes) -> None:
    """``{"k":1e400}`` from the gateway's account killed the supervisor (OverflowError) and
    the recorder's thread; every decode error is now one WireError."""
    with pytest.raises(WireError):
        decode_event(payload)
    assert decode_event(EVENT).k == 3


@pytest.mark.parametrize("what", ["N0", "N65535", "inf", "wall-nan", "xl-inf", "n5", "c-huge"])
def test_malformed_telemetry_is_a_wire_error(what: str) -> None:
    x, n = np.array([1.0, np.nan]), np.array([1, 0], dtype=np.int8)
    good = StepTelemetry(k=1, m=0, sigma=2, x_leader=1.0, x=x, n_prev=n, active=(1,), alive=(1,))
    raw = bytearray(encode_telemetry(good))
    head = list(struct.unpack_from("<BBHIIHHddH", raw))
    if what == "N0":
        head[2] = 0
    elif what == "N65535":
        head[2] = 65535
    elif what == "wall-nan":
        head[8] = float("nan")
    elif what == "xl-inf":
        head[7] = float("inf")
    elif what == "c-huge":
        head[9] = 65535
    struct.pack_into("<BBHIIHHddH", raw, 0, *head)
    size = struct.calcsize("<BBHIIHHddH")
    if what == "inf":
        struct.pack_into("<f", raw, size, float("inf"))
    if what == "n5":
        raw[size + 8] = 5
    with pytest.raises(WireError):
        decode_telemetry(bytes(raw))
    assert decode_telemetry(encode_telemetry(good)).k == 1


def _listening(host: str, port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex((host, port)) == 0


def test_forged_events_leave_the_supervisor_and_the_recorder_running(tmp_path: Path) -> None:
    """Events ``{"k":1e400}`` and worse put by the gateway's own account through
    ``thmas-hil router`` while the gateway runs: the supervisor and the recorder count and
    drop them, keep going, and the recording holds the run."""
    path = write_system(tmp_path, ["gw0"], steps=10**6)  # ended (SIGTERM) after the forgery
    data = yaml.safe_load(path.read_text())
    data["zenoh"]["router"] = zenoh_endpoint()
    path.write_text(yaml.safe_dump(data))
    cfg = config.load(path)
    gk = GatewayKeys(cfg.system.name, "gw0")
    cli = [sys.executable, "-m", "thmas_hil.cli.main"]
    router = subprocess.Popen([*cli, "router", "--config", str(path)], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    host, port = data["zenoh"]["router"].removeprefix("tcp/").rsplit(":", 1)
    wait(lambda: _listening(host, int(port)), 120, "the router")  # (clients need it up)
    with (tmp_path / "sup.log").open("w") as sup_log, (tmp_path / "rec.log").open("w") as rec_log:
        sup = subprocess.Popen(
            [*cli, "supervisor", "--config", str(path), "--until-gone"],
            cwd=ROOT,
            stdout=sup_log,
            stderr=subprocess.STDOUT,
        )
        rec = subprocess.Popen([*cli, "record", "--config", str(path), "--until-gone", "--out",
                                str(tmp_path / "rec.rrd")], cwd=ROOT,
                               stdout=rec_log, stderr=subprocess.STDOUT)  # fmt: skip
        try:
            with gateway_process(path, "gw0", tmp_path / "gw0.log") as gw:
                wait(lambda: "alive" in (tmp_path / "sup.log").read_text(), 120, "the supervisor")
                wait(lambda: "alive: recording" in (tmp_path / "rec.log").read_text(), 300,
                     "the recorder to see the gateway")  # fmt: skip
                with open_session(client_spec(cfg, "gateway")) as forger:
                    # the run's telemetry flows (the recorder subscribed before it said
                    # "recording", and this later): the forgery comes while it is recorded
                    samples: list[int] = []
                    sub = forger.declare_subscriber(gk.telemetry, lambda s: samples.append(1))
                    wait(lambda: len(samples) > 100, 300, "the gateway's telemetry")
                    for payload in (
                        EVENT.replace(b'"k":3', b'"k":1e400'),
                        EVENT.replace(b'"k":3', b'"k":' + b"9" * 5000),
                        b"\xff",
                    ):
                        for _ in range(100):
                            forger.put(gk.events, payload, congestion_control=BLOCK)  # fmt: skip
                    after = len(samples)
                    wait(lambda: len(samples) > after + 100, 300, "telemetry after the forgery")
                    sub.undeclare()  # type: ignore[no-untyped-call]
                assert gw.poll() is None  # still stepping when the forgery came
                gw.send_signal(signal.SIGTERM)
                wait(lambda: gw.poll() is not None, 300, "the gateway to finish")
            sup.wait(300)
            rec.wait(300)
        finally:
            for p in (sup, rec, router):
                if p.poll() is None:
                    p.kill()
    said_sup = (tmp_path / "sup.log").read_text()
    said_rec = (tmp_path / "rec.log").read_text()
    assert sup.returncode == 0 and "Traceback" not in said_sup, said_sup[-2000:]
    assert rec.returncode == 0 and "Traceback" not in said_rec, said_rec[-2000:]
    assert "bad event dropped" in said_sup
    assert "dropped: 300 bad samples" in said_rec
    recorded = re.search(r"gateway gw0: (\d+) steps recorded", said_rec)
    assert recorded is not None and int(recorded.group(1)) > 0, said_rec


def test_a_command_during_shutdown_is_ignored_not_a_traceback(tmp_path: Path) -> None:
    """A command that arrived while the bridge closed printed a traceback ("Undeclared
    publisher"): now a command heard after close is dropped, and nothing is published."""
    cfg = config.load(write_system(tmp_path, ["gw0"], steps=10))
    with open_session(gateway_spec(cfg, "gw0")) as gw:
        bridge = GatewayBridge.from_config(gw, cfg, "gw0")
        late = types.SimpleNamespace(
            key_expr=bridge.keys.cmd, payload=zenoh.ZBytes(b'{"schema":1,"id":5,"sigma":"x"}')
        )
        bridge.close()
        bridge._on_command(late)  # type: ignore[arg-type]
        assert bridge.refusals.malformed == 0 and bridge.poll() == 0
