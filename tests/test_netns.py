"""Across hosts, for real: the three-phase converter of ``config/mmc-3phase.yaml`` with its Zenoh
router, supervisor (and recorder) and six arm gateways (each with its boards) in eight network
namespaces of their own, joined by veth pairs on a bridge in the router's namespace
(10.231.0.0/24, nothing beyond this machine). Every Zenoh link crosses a real network stack.

Faults: the router killed and started again; one arm's link cut for longer than the Zenoh lease
and restored; SAFE commands put on wildcard keys, from an account that may not command and
from the supervisor's. Each arm holds in safe state while it has no supervisor
(``gateway.supervisor_timeout``; lockstep holds its step) and comes back; stopped (Ctrl-C) once
the faults are over, whatever the machine's speed, each arm's run is the simulation of its
arm for as many steps; every telemetry gap is counted by the recorder; nothing crashes.

Needs root (``ip netns``); the test fails, loudly, where that is not possible."""

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from tests.conftest import example
from tests.zenoh_rig import USERS
from thmas_hil import config
from thmas_hil.results.rerun_recorder import read_recording
from thmas_hil.simulation.simulator import measure
from thmas_hil.system import arm_config, resolve

ROOT = Path(__file__).resolve().parent.parent
TAG = f"t{os.getpid() % 100000}"
ARMS = [a["name"] for a in example("mmc-3phase")["arms"]]
HOSTS = ["r", "s", *(f"g{i}" for i in range(1, len(ARMS) + 1))]
NS = {role: f"thmas-{TAG}-{role}" for role in HOSTS}
ADDR = {role: f"10.231.0.{i}" for i, role in enumerate(HOSTS, start=1)}
GATEWAY_OF = {f"g{i}": arm for i, arm in enumerate(ARMS, start=1)}
#: longer than any machine takes for the faults below: the arms are stopped (Ctrl-C) after them
STEPS = 400_000


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, timeout=30)


@pytest.fixture
def namespaces() -> Iterator[dict[str, str]]:
    assert os.geteuid() == 0, "the namespace test needs root (ip netns)"
    bridge = f"br{TAG}"
    try:
        for ns in NS.values():
            sh("ip", "netns", "add", ns)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        r = NS["r"]
        sh("ip", "-n", r, "link", "add", bridge, "type", "bridge")
        sh("ip", "-n", r, "addr", "add", f"{ADDR['r']}/24", "dev", bridge)
        sh("ip", "-n", r, "link", "set", bridge, "up")
        for role in HOSTS[1:]:
            inner, outer = f"v{TAG}{role}", f"p{TAG}{role}"
            sh("ip", "link", "add", inner, "netns", NS[role], "type", "veth", "peer", "name",
               outer, "netns", r)  # fmt: skip
            sh("ip", "-n", r, "link", "set", outer, "master", bridge)
            sh("ip", "-n", r, "link", "set", outer, "up")
            sh("ip", "-n", NS[role], "addr", "add", f"{ADDR[role]}/24", "dev", inner)
            sh("ip", "-n", NS[role], "link", "set", inner, "up")
        yield NS
    finally:
        for ns in NS.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)


def start(ns: str, log: Path, *args: str) -> subprocess.Popen[bytes]:
    out = log.open("w")
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, "-m", "thmas_hil.cli.main", *args],
        cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
    )  # fmt: skip


def wait_for(log: Path, what: str, count: int = 1, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.read_text().count(what) >= count:
            return
        time.sleep(0.2)
    pytest.fail(f"{log.name} never said {what!r} {count} times:\n{log.read_text()}")


PUT_AS = """
import sys, time, zenoh
from thmas_hil import config
from thmas_hil.transport.zenoh_roles import client_spec
from thmas_hil.link.messages import Action, Command
from thmas_hil.link.wire import command_json
from thmas_hil.transport.zenoh_session import open_session
cfg = config.load(sys.argv[1])
with open_session(client_spec(cfg, sys.argv[2])) as s:
    time.sleep(1)
    for key in sys.argv[3:]:
        s.put(key, command_json(Command(action=Action.SAFE, id=99)),
              congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(1)
print("put", len(sys.argv) - 3, "commands as", sys.argv[2])
"""


def test_three_phase_across_namespaces_through_a_router(
    namespaces: dict[str, str], tmp_path: Path
) -> None:
    users = tmp_path / "users"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    os.chmod(users, 0o600)
    lease = tmp_path / "zenoh.json5"  # a 3 s lease: a cut link is noticed in seconds
    lease.write_text("{transport: {link: {tx: {lease: 3000, keep_alive: 4}}}}")
    data = example("mmc-3phase")
    data["system"]["steps"] = STEPS
    data["gateway"] = {"supervisor_timeout": 0.5, "step_timeout": 5.0}
    data["zenoh"] = {
        "router": f"tcp/{ADDR['r']}:7447",
        "interfaces": [f"br{TAG}"],  # the router listens on its bridge, as told to
        "credentials": str(users),
        "config_file": str(lease),
    }
    cfg_path = tmp_path / "system.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    c = str(cfg_path)
    log = {name: tmp_path / f"{name}.log" for name in ["router", "sup", "rec", *GATEWAY_OF]}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        procs["router"] = start(namespaces["r"], log["router"], "router", "--config", c)
        time.sleep(2)
        procs["rec"] = start(namespaces["s"], log["rec"], "record", "--config", c, "--out",
                             str(tmp_path / "rec.rrd"), "--until-gone")  # fmt: skip
        wait_for(log["rec"], "waiting for telemetry")
        for g, arm in GATEWAY_OF.items():
            procs[g] = start(namespaces[g], log[g], "gateway", "--config", c, "--name", arm,
                             "--bus", f"virtual:{arm}", "--zenoh", "--with-modules",
                             "--wait-supervisor", "120")  # fmt: skip
        # the supervisor once every arm waits for it: they all start stepping together, so
        # none can end its run (on a busy machine) before the faults below
        for g in GATEWAY_OF:
            wait_for(log[g], "for the supervisor on", timeout=180)
        procs["sup"] = start(namespaces["s"], log["sup"], "supervisor", "--config", c,
                             "--until-gone")  # fmt: skip
        for g in GATEWAY_OF:  # every arm stepping (its decisions all there), not only alive
            wait_for(log[g], "steps on", timeout=180)
        # the router killed and started again: every arm loses its supervisor, holds, rejoins
        procs["router"].send_signal(signal.SIGKILL)
        procs["router"].wait(10)
        time.sleep(2)
        procs["router"] = start(namespaces["r"], log["router"], "router", "--config", c)
        for arm in ARMS:
            wait_for(log["sup"], f"gateway {arm} alive", count=2, timeout=120)
        # SAFE on wildcard keys: from an account that may not command (the router's access
        # control drops it), and from the supervisor's (each gateway takes only its own key)
        wild = ["thmas/mmc3/gw/*/cmd", "thmas/mmc3/**", "thmas/**"]
        for user in ("recorder", "supervisor"):
            done = subprocess.run(
                ["ip", "netns", "exec", namespaces["s"], sys.executable, "-c", PUT_AS, c, user,
                 *wild],
                cwd=ROOT, capture_output=True, text=True, timeout=120, check=False,
            )  # fmt: skip
            assert done.returncode == 0 and "put 3 commands" in done.stdout, done.stderr
        # one arm's link cut for longer than the lease, then restored
        link = f"v{TAG}g1"
        subprocess.run(["ip", "-n", namespaces["g1"], "link", "set", link, "down"], check=True)
        time.sleep(8)
        subprocess.run(["ip", "-n", namespaces["g1"], "link", "set", link, "up"], check=True)
        wait_for(log["sup"], f"gateway {ARMS[0]} alive", count=3, timeout=120)  # back again
        for g in GATEWAY_OF:  # Ctrl-C: each arm stops, its modules safe, with its summary
            assert procs[g].poll() is None, f"{g} ended before it was stopped"
            procs[g].send_signal(signal.SIGINT)
        for g in GATEWAY_OF:
            assert procs[g].wait(120) == 130, log[g].read_text()
        assert procs["sup"].wait(120) == 0, log["sup"].read_text()
        assert procs["rec"].wait(120) == 0, log["rec"].read_text()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
                p.wait(10)
    cfg = config.load(cfg_path)
    sup_log = log["sup"].read_text()
    rec_log = log["rec"].read_text()
    ran_for: dict[str, int] = {}
    for g, arm in GATEWAY_OF.items():
        text = log[g].read_text()
        assert "Traceback" not in text and "alive 6/6" in text, text
        ran = re.search(r"mmc3: (\d+) steps on", text)
        assert ran is not None, text
        steps = ran_for[arm] = int(ran.group(1))
        # held through every gap: the router restart (all), the cut (g1)
        assert text.count("supervisor_lost") >= (2 if g == "g1" else 1), text
        assert text.count("supervisor_back") == text.count("supervisor_lost"), text
        # and its states still the simulation of its arm (lockstep holds its step while safe;
        # the inputs reported around a hold show the modules bypassed, as they were)
        arm_cfg = next(a for a in cfg.arms if a.name == arm)
        _, sim = measure(resolve(arm_config(cfg, arm_cfg, steps), steps), heard="float32",
                         tolerance=cfg.metrics.tolerance)  # fmt: skip
        want = sim.summary()
        for label, key in (("final consensus error", "final_error"),
                           ("max error over the last window", "tail_max_error"),
                           ("duty min", "duty_min"), ("duty max", "duty_max")):  # fmt: skip
            shown = re.search(rf"^{re.escape(label)}.*?  ([-0-9.e+]+)", text, re.MULTILINE)
            assert shown is not None, text
            # 6 digits shown; the boards' states are float32 on the wire (~100 V: 8e-6 V apart)
            assert float(shown.group(1)) == pytest.approx(want[key], rel=2e-5, abs=5e-5), (
                arm, label)  # fmt: skip
        # every gap in its telemetry counted by the recorder, which heard the rest
        got = re.search(rf"gateway {arm}: (\d+) steps recorded, (\d+) lost", rec_log)
        assert got is not None, rec_log
        recorded, lost = map(int, got.groups())
        assert lost > 0 and recorded + lost == steps + 1, (arm, recorded, lost)
    assert sup_log.count(f"gateway {ARMS[0]} alive") >= 3, sup_log  # start, router, cut
    assert "waiting for gateways" in sup_log, sup_log
    recording = read_recording(tmp_path / "rec.rrd")
    for arm in ARMS:
        # what an arm says while it has no route is lost with the route: the recorder counts
        # the gap in its telemetry, and the telemetry counts the arm's gaps in supervision
        counted = recording[f"/{arm}/bus/lost_by_recorder"]
        shown = re.search(rf"gateway {arm}: \d+ steps recorded, (\d+) lost", rec_log)
        assert shown is not None and counted[max(counted)] == int(shown.group(1)) > 0, arm
        gaps = recording[f"/{arm}/bus/supervisor_gaps"]
        assert gaps[max(gaps)] >= (2 if arm == ARMS[0] else 1), (arm, gaps[max(gaps)])
        assert len(recording[f"/{arm}/x"]) > ran_for[arm] // 2
