"""Zenoh: telemetry out, supervisor commands in, several gateways, and only the supervisor
steers. Gateways run in processes of their own; every session is on loopback, with multicast
scouting off, and closed explicitly."""

import json
import math
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from tests.conftest import ROOT, example
from tests.zenoh_rig import USERS, gateway_process, release, wait, write_system
from thmas_hil import config
from thmas_hil.apps.bridge import GatewayBridge
from thmas_hil.apps.supervisor import Supervisor
from thmas_hil.errors import ZenohError
from thmas_hil.link.keys import GatewayKeys
from thmas_hil.link.messages import Command, StepTelemetry
from thmas_hil.link.wire import (
    command_json,
    decode_command,
    decode_telemetry,
    encode_telemetry,
)
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import resolve
from thmas_hil.testing import campaign
from thmas_hil.transport.zenoh_roles import client_spec, gateway_spec
from thmas_hil.transport.zenoh_session import (
    Credentials,
    SessionSpec,
    build_config,
    open_session,
)


class Scripted:
    """A policy that sends given commands when a gateway comes alive."""

    every_period = False

    def __init__(self, commands: list[Command]) -> None:
        self.commands = commands

    def pending(self, gateway: str) -> int:
        return len(self.commands)

    def on_gateway(self, sup: Supervisor, gateway: str) -> None:
        for cmd in self.commands:
            sup.send(gateway, cmd)

    def on_period(self, sup: Supervisor, gateway: str, rec: StepTelemetry) -> None:
        return


class SupervisorLog:
    """Everything a supervisor sees, kept per gateway."""

    def __init__(
        self, sup: Supervisor, session: zenoh.Session, gateways: list[str], system: str
    ) -> None:
        self.sup = sup
        self.subs = {
            g: session.declare_subscriber(
                GatewayKeys(system, g).telemetry, zenoh.handlers.FifoChannel(100_000)
            )
            for g in gateways
        }
        self.records: dict[str, list[StepTelemetry]] = {g: [] for g in gateways}

    def poll(self) -> None:
        self.sup.poll()
        for g, sub in self.subs.items():
            while (s := sub.try_recv()) is not None:
                self.records[g].append(decode_telemetry(s.payload.to_bytes()))

    def close(self) -> None:
        for sub in self.subs.values():
            sub.undeclare()  # type: ignore[no-untyped-call]


@pytest.fixture
def supervise(tmp_path: Path) -> Iterator[Any]:
    """Open a supervisor session (closed at the end) for a system file."""
    closers: list[Any] = []

    def make(cfg_path: Path, gateways: list[str], commands: list[Command]) -> SupervisorLog:
        cfg = config.load(cfg_path)
        ctx = open_session(client_spec(cfg, "supervisor", gateways))
        session = ctx.__enter__()
        sup = Supervisor(session, cfg, gateways, policy=Scripted(commands), report=lambda s: None)
        rec = SupervisorLog(sup, session, gateways, cfg.system.name)
        closers.extend([rec.close, sup.close, lambda: ctx.__exit__(None, None, None)])
        return rec

    yield make
    for close in closers:
        close()


def test_supervisor_changes_sigma_and_reference_at_the_boundary(
    tmp_path: Path, supervise: Any
) -> None:
    path = write_system(tmp_path, ["gw0"])
    commands = [Command(sigma=2, x_leader=11.0, m=3), Command(sigma=3, m=4)]
    with gateway_process(path, "gw0", tmp_path / "gw0.log") as proc:
        rec = supervise(path, ["gw0"], commands)
        wait(lambda: proc.poll() is not None, 120, "the gateway to finish", rec.poll)
        wait(lambda: len(rec.records["gw0"]) == 601, 120, "all telemetry", rec.poll)
    assert proc.returncode == 0, (tmp_path / "gw0.log").read_text()
    acks = sorted(rec.sup.view["gw0"].acks, key=lambda a: a["id"])
    assert [(a["id"], a["status"], a["k"]) for a in acks] == [
        (1, "applied", 300),
        (2, "applied", 400),
    ]
    tel = {r.k: r for r in rec.records["gw0"]}
    assert sorted(tel) == list(range(601))  # x(K) too, after the last step
    assert (tel[299].sigma, tel[300].sigma, tel[400].sigma) == (4, 2, 3)
    assert tel[300].x_leader == 10.0 and tel[301].x_leader == 11.0
    assert len(tel[350].active) == 2 and len(tel[450].active) == 3
    # until the supervisor's first command it is the config's own first decision
    cfg = config.load(path)
    sim = simulate(resolve(cfg, 300), heard="float32")
    got = np.array([tel[k].x for k in range(300)], dtype=np.float32)
    np.testing.assert_array_equal(got, sim.followers[:300].astype(np.float32))


def test_two_gateways_one_supervisor(tmp_path: Path, supervise: Any) -> None:
    path = write_system(tmp_path, ["arm0", "arm1"], steps=400)
    with (
        gateway_process(path, "arm0", tmp_path / "arm0.log") as p0,
        gateway_process(path, "arm1", tmp_path / "arm1.log") as p1,
    ):
        rec = supervise(path, ["arm0", "arm1"], [Command(sigma=1, x_leader=9.0, m=2)])
        wait(
            lambda: p0.poll() is not None and p1.poll() is not None,
            180,
            "both gateways to finish",
            rec.poll,
        )
        wait(lambda: all(len(r) == 401 for r in rec.records.values()), 120, "telemetry", rec.poll)
    for g in ("arm0", "arm1"):
        acks = rec.sup.view[g].acks
        assert [(a["status"], a["k"]) for a in acks] == [("applied", 200)], g
        tel = {r.k: r for r in rec.records[g]}
        assert tel[200].sigma == 1 and tel[201].x_leader == 9.0
        assert abs(tel[399].x - 9.0).max() < 0.05


def put_as(endpoint: str, creds: Credentials | None, key: str, payload: bytes) -> str:
    """Try to put one command from another peer; returns how it went."""
    try:
        with open_session(SessionSpec(listen=(), connect=(endpoint,), credentials=creds)) as s:
            time.sleep(0.5)
            s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.3)
            return "sent"
    except Exception as e:
        return f"failed: {e}"


def test_only_the_supervisor_steers(tmp_path: Path, supervise: Any) -> None:
    path = write_system(tmp_path, ["gw0"], steps=500)
    cfg = config.load(path)
    endpoint = cfg.zenoh.gateways["gw0"]
    key = GatewayKeys(cfg.system.name, "gw0").cmd
    with gateway_process(path, "gw0", tmp_path / "gw0.log", held=True) as proc:
        rec = supervise(path, ["gw0"], [Command(x_leader=13.0, m=4)])
        wait(lambda: rec.sup.view["gw0"].alive, 120, "the gateway", rec.poll)
        forged = {
            "another account": Credentials("recorder", USERS["recorder"]),
            "wrong password": Credentials("supervisor", "guess"),
            "no credentials": None,
        }
        outcome = {
            who: put_as(endpoint, c, key, command_json(Command(sigma=1, m=2, id=99)))
            for who, c in forged.items()
        }
        with release(cfg):
            wait(lambda: proc.poll() is not None, 120, "the gateway to finish", rec.poll)
            wait(lambda: len(rec.records["gw0"]) == 501, 120, "telemetry", rec.poll)
    acks = rec.sup.view["gw0"].acks
    assert [(a["id"], a["status"], a["k"]) for a in acks] == [(1, "applied", 400)]
    tel = {r.k: r for r in rec.records["gw0"]}
    assert all(tel[k].sigma == 4 for k in range(500)), "a forged sigma = 1 was applied"
    assert tel[401].x_leader == 13.0
    assert outcome["another account"] == "sent"  # it may connect, but ACL drops its put
    log = (tmp_path / "gw0.log").read_text()
    assert "99" not in "".join(str(a) for a in acks) and "command 99" not in log


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xff\xfe not json", "command is not UTF-8 JSON"),
        (json.dumps({"schema": 2, "id": 5, "sigma": 2}).encode(), "command schema 2, expected 1"),
        (
            json.dumps({"schema": 1, "id": 5, "sigma": 0, "m": 2}).encode(),
            "command sigma = 0: expected an integer in 1..512",
        ),
        (
            json.dumps({"schema": 1, "id": 5, "sigma": 9, "m": 2}).encode(),
            "sigma = 9 outside 1..N_alive = 4",
        ),
        (b'{"schema": 1, "id": 5, "x_L": NaN, "m": 2}', "command x_L = nan: expected a number"),
        (b'{"schema": 1, "id": 5, "x_L": 1e400, "m": 2}', "command x_L = inf: expected a number"),
        (
            b'{"schema": 1, "id": 5, "x_L": 1' + b"0" * 400 + b', "m": 2}',
            "command x_L = 1" + "0" * 36 + "...: expected a number",
        ),
        (b'{"schema": 1, "id": 5, "sigma": 2, "sigma": 3}', "has the key 'sigma' twice"),
        (b'{"schema": true, "id": 5, "sigma": 2}', "command schema True, expected 1"),
        (b'{"schema": 1, "id": 5, "action": "safe", "x_L": 3}', "an action (safe) carries no"),
        (json.dumps({"schema": 1, "id": 5, "sigma": "two"}).encode(), "expected an integer"),
    ],
)
def test_malformed_commands_are_refused_and_change_nothing(
    tmp_path: Path, supervise: Any, payload: bytes, reason: str
) -> None:
    path = write_system(tmp_path, ["gw0"], steps=300)
    cfg = config.load(path)
    with gateway_process(path, "gw0", tmp_path / "gw0.log", held=True) as proc:
        rec = supervise(path, ["gw0"], [])
        wait(lambda: rec.sup.view["gw0"].alive, 120, "the gateway", rec.poll)
        rec.sup._pubs["gw0"].put(payload)
        with release(cfg):
            wait(lambda: proc.poll() is not None, 120, "the gateway to finish", rec.poll)
            wait(lambda: len(rec.records["gw0"]) == 301, 120, "telemetry", rec.poll)
    # one event: the command's own refusal at its boundary, or the period's summary of the
    # malformed ones (saying the first of them)
    kinds = ("command_refused", "commands_refused")
    events = [e for e in rec.sup.view["gw0"].events if e.kind in kinds]
    assert len(events) == 1 and reason in events[0].text, [str(e) for e in events]
    acks = rec.sup.view["gw0"].acks
    if b'"id": 5' in payload:  # a readable id: exactly one ack, a refusal with the reason
        assert len(acks) == 1 and acks[0]["id"] == 5 and acks[0]["status"] == "refused"
        assert reason in str(acks[0]["reason"])
    else:
        assert not acks and rec.sup.view["gw0"].acked == 0
    sim = simulate(resolve(cfg, 300), heard="float32")
    got = np.array([r.x for r in sorted(rec.records["gw0"], key=lambda r: r.k)])
    np.testing.assert_array_equal(got.astype(np.float32), sim.followers.astype(np.float32))


def test_telemetry_encoding_round_trips() -> None:
    rec = StepTelemetry(
        k=70000,
        m=700,
        sigma=3,
        x_leader=12.5,
        x=np.array([1.5, np.nan, 3.25, 4.0]),
        n_prev=np.array([1, 0, -1, 1], dtype=np.int8),
        active=(1, 3, 4),
        alive=(1, 3, 4),
        wall=1.7e9,
        counters={"tx_frames": 5, "rejected": 2},
    )
    back = decode_telemetry(encode_telemetry(rec))
    assert (back.k, back.m, back.sigma, back.x_leader, back.active, back.alive, back.wall) == (
        70000,
        700,
        3,
        12.5,
        (1, 3, 4),
        (1, 3, 4),
        1.7e9,
    )
    np.testing.assert_array_equal(back.x, rec.x)
    assert back.counters["tx_frames"] == 5 and back.counters["rejected"] == 2
    assert math.isnan(back.error) is False
    with pytest.raises(Exception, match="schema 9"):
        decode_telemetry(b"\x09" + encode_telemetry(rec)[1:])
    cmd = decode_command(command_json(Command(sigma=2, v_c_sum_ref=400.0, m=3, id=8)), "t")
    assert (cmd.sigma, cmd.v_c_sum_ref, cmd.m, cmd.id) == (2, 400.0, 3, 8)


@pytest.mark.parametrize("user_file", [False, True])
def test_every_session_listens_on_loopback_with_scouting_off(
    tmp_path: Path, user_file: bool
) -> None:
    """Even from a user's JSON5 file that turns multicast scouting on and listens on all
    interfaces, the session this project opens does neither."""
    path = tmp_path / "zenoh.json5"
    path.write_text(
        '{scouting: {multicast: {enabled: true}}, listen: {endpoints: ["tcp/[::]:7447"]}}'
    )
    spec = SessionSpec(config_file=path if user_file else None)
    conf = build_config(spec)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    listen = json.loads(conf.get_json("listen/endpoints"))
    endpoints = listen if isinstance(listen, list) else listen.get("peer", listen)
    assert endpoints == ["tcp/127.0.0.1:0"], endpoints
    cfg = config.parse(example("pumps"))
    assert all(e.startswith("tcp/127.0.0.1:") for e in client_spec(cfg, "supervisor").connect)
    with pytest.raises(ZenohError, match="is every interface"):
        build_config(SessionSpec(listen=("tcp/[::]:7447",)))


def test_status_queryable_answers_with_the_gateways_state(tmp_path: Path) -> None:
    cfg = config.load(write_system(tmp_path, ["gw0"], steps=50))
    with (
        campaign.emulated_rig(cfg, 50) as r,
        open_session(gateway_spec(cfg, "gw0")) as gw,
        open_session(client_spec(cfg, "supervisor")) as sup,
    ):
        bridge = GatewayBridge.from_config(gw, cfg, "gw0")
        bridge.attach(r.gateway)
        r.gateway.run(50)
        time.sleep(0.3)
        replies = list(sup.get(GatewayKeys(cfg.system.name, "gw0").status, timeout=5))
        bridge.close()
    reply = replies[0].ok
    assert reply is not None
    status = json.loads(reply.payload.to_bytes())
    assert status["gateway"] == "gw0" and status["k"] == 50
    assert status["alive"] == [1, 2, 3, 4] and status["config"]["system"]["N"] == 4
    assert status["counters"]["tx_frames"] > 50


def test_a_recorder_started_before_the_gateway_records_its_whole_run(tmp_path: Path) -> None:
    """``record --until-gone`` first, then a 3000-step gateway with ``--wait-recorder``: the
    recorder connects as soon as the gateway listens (Zenoh's retry was 4 s: a short run was
    over before it connected), the gateway holds step 0 until the recorder takes its
    telemetry, and the recorder ends with the run: 3001 steps, none lost, exit 0."""
    path = write_system(tmp_path, ["gw0"], steps=3000)
    rec_log = tmp_path / "record.log"
    cli = [sys.executable, "-m", "thmas_hil.cli.main"]
    with rec_log.open("w") as out:
        recorder = subprocess.Popen(
            [*cli, "record", "--config", str(path), "--until-gone", "--out",
             str(tmp_path / "r.rrd")],
            cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            wait(lambda: "waiting for telemetry" in rec_log.read_text(), 300, "the recorder")
            gateway = subprocess.run(
                [*cli, "gateway", "--config", str(path), "--zenoh", "--with-modules",
                 "--wait-recorder", "300"],
                cwd=ROOT, capture_output=True, text=True, timeout=900, check=False,
            )  # fmt: skip
            assert gateway.returncode == 0, gateway.stderr[-3000:]
            assert recorder.wait(300) == 0, rec_log.read_text()
        finally:
            if recorder.poll() is None:
                recorder.kill()
    said = rec_log.read_text()
    assert "gateway gw0: 3001 steps recorded, 0 lost on the way" in said, said
