"""Hostile input: nothing from the network may steer, crash or poison the system.

Zenoh access control is deny by default with an allow list per role; the gateway takes a
command only on its literal command key; commands are parsed defensively and every one whose
id can be read gets exactly one ack; an operator's safe state holds until start; credentials
are never readable by anyone else."""

import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from tests.zenoh_rig import USERS, gateway_process, wait, wait_progress, write_system
from thmas_hil import config
from thmas_hil.apps.bridge import GatewayBridge
from thmas_hil.errors import WireError
from thmas_hil.link.keys import GatewayKeys, SystemKeys
from thmas_hil.link.messages import Action, Command
from thmas_hil.link.wire import decode_command
from thmas_hil.protocol.frames import NmtState
from thmas_hil.testing.campaign import emulated_rig
from thmas_hil.transport.loopback import zenoh_endpoint
from thmas_hil.transport.zenoh_roles import client_spec, gateway_spec, router_spec
from thmas_hil.transport.zenoh_session import Credentials, SessionSpec, matched, open_session

BLOCK = zenoh.CongestionControl.BLOCK
CRASHERS = [
    b'{"schema":1,"id":902,"x_L":' + b"9" * 400 + b"}",
    b'{"schema":1,"id":903,"sigma":' + b"7" * 5000 + b"}",
    b'{"schema":1,"id":904,"x_L":' + b"[" * 500_000 + b"]" * 500_000 + b"}",
    b'{"schema":1,"id":905,"sigma":"' + b"x" * 10_000_000 + b'"}',
]


@pytest.mark.parametrize("payload", CRASHERS, ids=["huge-int", "5000-digits", "deep", "10MB"])
def test_crash_payloads_are_refusals_not_exceptions(payload: bytes) -> None:
    with pytest.raises(WireError) as e:
        decode_command(payload, "zenoh")
    assert len(str(e.value)) < 200  # a short prefix of the bad input, never all of it


@pytest.mark.parametrize(
    ("payload", "cid"),
    [
        (b'{"schema":1,"id":7,"sigma":"2"}', 7),
        (b'{"schema":1,"id":7,"sigma":2.0}', 7),
        (b'{"schema":1,"id":7,"sigma":true}', 7),
        (b'{"schema":1,"id":7,"action":"fire"}', 7),
        (b'{"schema":1,"id":7,"m":-3}', 7),
        (b'{"schema":1,"id":7,"m":1000000000000000000}', 7),
        (b'{"schema":1,"id":-5,"sigma":2}', None),
        (b'{"schema":true,"id":7,"sigma":2}', 7),
        (b'{"schema":1,"id":7,"id":8}', None),
        (b'{"schema":1,"id":7,"sigma":\xff}', None),
    ],
)
def test_bad_commands_name_their_id_when_it_can_be_read(payload: bytes, cid: int | None) -> None:
    with pytest.raises(WireError) as e:
        decode_command(payload, "zenoh")
    assert e.value.command_id == cid


def _bridge_rig(
    tmp_path: Path, gateways: tuple[str, ...] | list[str] = ("gw0",)
) -> tuple[config.Config, ExitStack, GatewayBridge]:
    cfg = config.load(write_system(tmp_path, list(gateways)))
    stack = ExitStack()
    gw = stack.enter_context(open_session(gateway_spec(cfg, "gw0")))
    bridge = GatewayBridge.from_config(gw, cfg, "gw0")
    stack.callback(bridge.close)
    return cfg, stack, bridge


def _as(cfg: config.Config, user: str) -> SessionSpec:
    return SessionSpec(
        listen=(),
        connect=tuple(cfg.zenoh.gateways.values()),
        credentials=Credentials(user, USERS[user]),
    )


WILDCARDS = [
    "**",
    "thmas/**",
    "thmas/pumps/**",
    "thmas/pumps/gw/*/cmd",
    "thmas/pum$*/gw/gw0/cmd",
    "thmas/pumps/gw/gw0/**",
]


def test_no_account_but_the_supervisor_steers_not_even_through_wildcards(
    tmp_path: Path,
) -> None:
    """Puts on overlapping or wildcard keys (and, from other accounts, on the exact key)
    reach no gateway; the supervisor's put on the exact key does."""
    cfg, stack, bridge = _bridge_rig(tmp_path)
    cmd = GatewayKeys(cfg.system.name, "gw0").cmd
    payload = json.dumps({"schema": 1, "id": 7002, "sigma": 1, "x_L": 99}).encode()
    with stack:
        for user in ("recorder", "gateway", "supervisor"):
            with open_session(_as(cfg, user)) as s:
                time.sleep(0.3)
                for key in [*WILDCARDS, *([cmd] if user != "supervisor" else [])]:
                    s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                time.sleep(0.3)
            assert bridge.poll() == 0, user
            # the access control stops every other account's put; the supervisor's put on
            # thmas/pumps/gw/*/cmd is inside its own key space and passes it, and the
            # gateway drops it as not literally its command key
            assert bridge.foreign == (1 if user == "supervisor" else 0), user
        with open_session(_as(cfg, "supervisor")) as s:
            time.sleep(0.3)
            s.put(cmd, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            wait(lambda: bridge.poll() == 1, 120, "the supervisor's command")


def test_tokens_and_telemetry_of_a_wrong_account_are_denied(tmp_path: Path) -> None:
    """The recorder cannot pose as the supervisor (``gateway --wait-supervisor``), nor
    publish a gateway's telemetry, events or acks to a listening gateway."""
    cfg, stack, _ = _bridge_rig(tmp_path, ["gw0", "gw1"])
    keys = SystemKeys(cfg.system.name)
    gk = keys.gateway("gw0")
    with stack:
        gw_session = stack.enter_context(open_session(gateway_spec(cfg, "gw1")))
        seen = gw_session.declare_subscriber("thmas/**", zenoh.handlers.FifoChannel(100))
        with open_session(_as(cfg, "recorder")) as rec:
            token = rec.liveliness().declare_token(keys.supervisor_alive)
            for key in (gk.telemetry, gk.events, gk.ack):
                rec.put(key, b"forged")
            time.sleep(0.5)
            replies = [
                r.ok for r in gw_session.liveliness().get(keys.supervisor_alive, timeout=0.5)
            ]
            token.undeclare()  # type: ignore[no-untyped-call]
        assert [r for r in replies if r is not None] == []
        assert seen.try_recv() is None
    del seen


#: commands sent before their answers are waited for
BURST = 2_000


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for process {pid}")


@pytest.mark.timeout(3600)  # (its waits are by evidence: acks keep coming)
def test_a_battery_of_bad_commands_leaves_the_gateway_running_with_one_ack_each(
    tmp_path: Path,
) -> None:
    """100,000 bad commands in five batteries (the crash payloads in each) from the
    supervisor's own account to a gateway process: it keeps running, its memory stays flat,
    every readable id gets exactly one refusal ack, and a good command after them is
    applied."""
    # real time at T_s = 10 ms: the gateway steps on while the battery runs, and its loop
    # leaves the receive thread the time to answer (lockstep would race the battery for the GIL)
    path = write_system(
        tmp_path,
        ["gw0"],
        steps=10**6,
        gateway={"mode": "realtime", "keep_trajectory": False},
    )
    cfg = config.load(path)
    gk = GatewayKeys(cfg.system.name, "gw0")
    acks: dict[int, list[str]] = {}
    # the acks wait in Zenoh's own channel (no interpreter lock needed to take them in): a
    # Python callback here was starved by this test's own flood of puts, and once it had not
    # taken the acks for 5 s Zenoh closed the link and dropped what was queued (ci21, busy)
    inbox: zenoh.handlers.FifoChannel[zenoh.Sample] = zenoh.handlers.FifoChannel(1_000_000)

    def taken() -> int:
        while (sample := sub.try_recv()) is not None:
            a = json.loads(sample.payload.to_bytes())
            acks.setdefault(a["id"], []).append(a["status"])
        return len(acks)

    with (
        gateway_process(path, "gw0", tmp_path / "gw0.log") as proc,
        open_session(client_spec(cfg, "supervisor")) as sup,
    ):
        token = sup.liveliness().declare_token(SystemKeys(cfg.system.name).supervisor_alive)
        sub = sup.declare_subscriber(gk.ack, inbox)
        pub = sup.declare_publisher(gk.cmd, congestion_control=zenoh.CongestionControl.BLOCK)
        wait(lambda: matched(pub), 120, "the gateway's command subscriber")
        pub.put(b'{"schema":1,"id":1,"sigma":999}')
        wait(lambda: 1 in acks, 120, "the first ack (the gateway hears our ack subscriber)", taken)
        n = 20_000  # five batteries: 100,000 commands in all
        kinds = [
            '{{"schema":1,"id":{i},"sigma":"2"}}',
            '{{"schema":1,"id":{i},"m":{big}}}',
            '{{"schema":1,"id":{i},"sigma":999}}',
            '{{"schema":1,"id":{i},"x_L":1e300}}',
            '{{"schema":1,"id":{i},"action":"fire"}}',
        ]

        def battery(first: int) -> None:
            # in bursts of 2,000, each sent once the one before is answered (by evidence): a
            # flood with nothing taken for 5 s has Zenoh close the link and drop what was
            # queued (its BLOCK limit), which a busy host reaches with 20,000 in flight (ci21)
            for start in range(0, n, BURST):
                for i in range(start, min(start + BURST, n)):
                    pub.put(kinds[i % len(kinds)].format(i=first + i, big=10**18).encode())
                last = first + min(start + BURST, n) - 1
                wait_progress(lambda last=last: last in acks, taken, 120, "a burst's acks")
            for c in CRASHERS:
                pub.put(c)
            pub.put(b'{"schema":1,"id":%d,"sigma":999}' % (first - 1))  # its last answer

        # warm-up: two batteries fill Zenoh's buffers (the gateway bounds glibc's per-thread
        # arenas, which otherwise grow in steps); what one more adds is what it keeps
        rss = [_rss_mb(proc.pid)]
        for w in range(2, 7):
            battery(w * 10**6)
            last = w * 10**6 - 1
            wait_progress(lambda last=last: last in acks, taken, 120, "the acks")
            time.sleep(0.5)
            rss.append(_rss_mb(proc.pid))
        pub.put(b'{"schema":1,"id":424242,"sigma":2}')
        wait(lambda: 424242 in acks, 300, "the good command's ack", taken)
        print("gateway RSS (MB) after each battery:", " ".join(f"{r:.1f}" for r in rss))
        assert proc.poll() is None  # still running
        proc.terminate()
        proc.wait(30)
        sub.undeclare()  # type: ignore[no-untyped-call]
        token.undeclare()  # type: ignore[no-untyped-call]
    # one ack for each readable id (each crash payload is sent once a battery): 903 is longer
    # than a command may be, refused with its id read from a bounded prefix; 904 and 905 are
    # longer than a Zenoh message may be (256 KB): the transport drops them, unseen
    for crasher in (902, 903):
        assert acks.pop(crasher) == ["refused"] * 5, crasher
    assert 904 not in acks and 905 not in acks
    assert len(acks) == 5 * n + 7 and all(len(v) == 1 for v in acks.values())
    assert acks[424242] == ["applied"]
    assert all(acks[6 * 10**6 + i] == ["refused"] for i in range(n))
    # memory: Zenoh's receive buffers grow for the first oversize payloads and the allocator
    # in steps; a leak would grow with every battery. After two batteries of warm-up, the
    # median growth a battery is under 5 MB.
    growth = sorted(b - a for a, b in itertools.pairwise(rss[2:]))
    assert growth[len(growth) // 2] < 5, rss


def test_operator_safe_state_holds_until_start(pumps_data: dict[str, Any]) -> None:
    """``safe`` at m = 2 holds (no automatic NMT START while every module reports safe)
    until ``start`` at m = 5; then the modules come back and the run goes on."""
    pumps_data["gateway"] = {"step_timeout": 0.5}
    cfg = config.parse(pumps_data)

    class Source:
        def take(self, m: int) -> list[Command]:
            return {
                2: [Command(action=Action.SAFE, id=1)],
                5: [Command(action=Action.START, id=2)],
            }.get(m, [])

        def silent_for(self) -> float | None:
            return None

    with emulated_rig(cfg, 800, source=Source()) as r:
        traj = r.gateway.run(800)
    ev = list(r.gateway.events)
    restarts = [e.k for e in ev if e.kind == "module_restart"]
    assert not [k for k in restarts if 200 <= k < 500]
    assert r.gateway.held is None
    np.testing.assert_array_equal(traj.sigma[210:500], 0)  # every module held safe: nobody
    assert traj.sigma[-1] == 4 and r.gateway.verdict() is None  # back, at sigma(0) = 4
    assert any(e.kind == "no_module_alive" and 200 <= e.k < 210 for e in ev)
    assert all(b.nmt == NmtState.SAFE for b in r.rack.boards)  # the final safe stop


def test_credentials_are_never_readable_by_another_user(tmp_path: Path) -> None:
    """A watcher running as ``nobody`` polls for the run's credentials file while runs
    create it: it never opens it (the run folder is 0700, the file 0600 from its first
    byte); and a password without an accounts file is a clear error."""
    out = Path(tempfile.mkdtemp(prefix="thmas-watch-"))  # /tmp: the watcher can list it
    os.chmod(out, 0o777)
    watcher = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import os, sys, time\n"
            "os.setgid(65534); os.setuid(65534)\n"
            "root, hits, end = sys.argv[1], 0, time.monotonic() + 60\n"
            "while time.monotonic() < end and not os.path.exists(root + '/stop'):\n"
            "    for d in os.listdir(root):\n"
            "        try:\n"
            "            open(os.path.join(root, d, 'zenoh-users')).read(); hits += 1\n"
            "        except OSError:\n"
            "            pass\n"
            "print(hits)\n",
            str(out),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    for i in range(3):
        folder = out / f"run{i}"
        subprocess.run(
            [
                sys.executable,
                "-m",
                "thmas_hil.cli.main",
                "run",
                "config/pumps.yaml",
                "--steps",
                "5",
                "--out",
                str(folder),
            ],
            check=True,
            capture_output=True,
            cwd=Path(__file__).resolve().parent.parent,
        )
        assert folder.stat().st_mode & 0o777 == 0o700
        assert (folder / "zenoh-users").stat().st_mode & 0o777 == 0o600
    (out / "stop").touch()
    stdout, _ = watcher.communicate(timeout=60)
    assert watcher.returncode == 0 and stdout.strip() == "0"
    env = {**os.environ, "THMAS_ZENOH_PASSWORD": "x"}
    env.pop("THMAS_ZENOH_CREDENTIALS", None)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "thmas_hil.cli.main",
            "supervisor",
            "--config",
            "config/pumps.yaml",
            "--duration",
            "1",
        ],
        check=False,
        capture_output=True,
        text=True,
        env=env,
        cwd=Path(__file__).resolve().parent.parent,
    )
    assert proc.returncode == 2 and "THMAS_ZENOH_PASSWORD is set but no credentials" in proc.stderr


def test_through_a_router_only_the_supervisor_steers_and_the_telemetry_flows(
    tmp_path: Path,
) -> None:
    """The same access control in a deployment with ``thmas-hil router``: the gateway
    connects to it as a client; the supervisor's command is applied, the recorder gets the
    telemetry, and wildcard or exact puts, forged telemetry and a forged supervisor token
    from the wrong accounts reach nobody."""
    router = zenoh_endpoint()
    cfg = config.load(write_system(tmp_path, ["gw0"], steps=400))
    cfg = cfg.derive(zenoh={"router": router})
    gk = GatewayKeys(cfg.system.name, "gw0")
    spec = router_spec(cfg)
    assert spec.mode == "router" and spec.access_control is not None
    assert gateway_spec(cfg, "gw0").mode == "client"
    payload = json.dumps({"schema": 1, "id": 7002, "sigma": 1, "x_L": 99}).encode()
    with (
        open_session(spec),
        open_session(gateway_spec(cfg, "gw0")) as gw,
        open_session(client_spec(cfg, "recorder")) as rec,
    ):
        bridge = GatewayBridge.from_config(gw, cfg, "gw0")
        try:
            seen = rec.declare_subscriber(gk.telemetry, zenoh.handlers.FifoChannel(10))
            # as a recorder does: its token after its subscriptions (the gateway waits for it)
            rec_token = rec.liveliness().declare_token(SystemKeys(cfg.system.name).recorder_alive)
            for user in ("recorder", "gateway"):
                with open_session(client_spec(cfg, user)) as s:
                    time.sleep(0.3)
                    for key in [*WILDCARDS, gk.cmd]:
                        s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                    time.sleep(0.3)
                assert bridge.poll() == 0 and bridge.foreign == 0, user
            with open_session(client_spec(cfg, "supervisor")) as s:
                time.sleep(0.3)
                s.put(gk.cmd, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                wait(lambda: bridge.poll() == 1, 120, "the supervisor's command")
            wait(bridge.subscribed, 120, "the recorder's subscription through the router")
            # forged telemetry from the supervisor's and the recorder's accounts, and a
            # supervisor token declared by the recorder: the router passes none of them
            for user in ("supervisor", "recorder"):  # (a session of its own, not ``rec``)
                with open_session(client_spec(cfg, user)) as s:
                    time.sleep(0.3)
                    s.put(gk.telemetry, b"forged", congestion_control=BLOCK)
                    if user == "recorder":
                        token = s.liveliness().declare_token(
                            SystemKeys(cfg.system.name).supervisor_alive
                        )
                        time.sleep(0.5)
                        alive = gw.liveliness().get(
                            SystemKeys(cfg.system.name).supervisor_alive, timeout=0.5
                        )
                        assert [r.ok for r in alive if r.ok is not None] == []
                        token.undeclare()  # type: ignore[no-untyped-call]
            time.sleep(0.3)
            assert seen.try_recv() is None
            with emulated_rig(cfg, 5, source=bridge) as r:
                bridge.attach(r.gateway)
                r.gateway.run(5)
            wait(lambda: seen.try_recv() is not None, 120, "telemetry through the router")
            seen.undeclare()  # type: ignore[no-untyped-call]
            rec_token.undeclare()  # type: ignore[no-untyped-call]
        finally:
            bridge.close()
