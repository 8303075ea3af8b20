"""Across hosts, for real: a Zenoh router, a supervisor and two arm gateways (each with its
boards) in four network namespaces of their own, joined by veth pairs on a bridge in the
router's namespace (10.231.0.0/24, nothing beyond this machine). Every Zenoh link crosses a
real network stack. One gateway's link is cut for 12 s (longer than Zenoh's 10 s lease) and
restored: its arm keeps stepping on its last decisions, the supervisor sees it go and come
back, both runs complete, nothing crashes.

Needs root (``ip netns``); the test fails, loudly, where that is not possible."""

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from tests.conftest import example
from tests.zenoh_rig import USERS

ROOT = Path(__file__).resolve().parent.parent
TAG = f"t{os.getpid() % 100000}"
NS = {role: f"thmas-{TAG}-{role}" for role in ("r", "s", "g1", "g2")}
ADDR = {"r": "10.231.0.1", "s": "10.231.0.2", "g1": "10.231.0.3", "g2": "10.231.0.4"}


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
        for role in ("s", "g1", "g2"):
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


def test_router_supervisor_and_gateways_in_namespaces(
    namespaces: dict[str, str], tmp_path: Path
) -> None:
    users = tmp_path / "users"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    data = example("pumps")
    data["system"]["steps"] = 30000
    data["zenoh"] = {
        "router": f"tcp/{ADDR['r']}:7447",
        "gateways": {"g1": "tcp/127.0.0.1:1", "g2": "tcp/127.0.0.1:1"},  # clients: unused
        "credentials": str(users),
    }
    cfg = tmp_path / "system.yaml"
    cfg.write_text(yaml.safe_dump(data))
    c = str(cfg)
    router = start(namespaces["r"], tmp_path / "router.log", "router", "--config", c)
    procs = [router]
    try:
        time.sleep(2)
        sup = start(namespaces["s"], tmp_path / "sup.log", "supervisor", "--config", c,
                    "--until-gone", "--duration", "240")  # fmt: skip
        procs.append(sup)
        gws = {
            g: start(
                namespaces[g],
                tmp_path / f"{g}.log",
                "gateway",
                "--config",
                c,
                "--name",
                g,
                "--bus",
                f"virtual:{g}",
                "--zenoh",
                "--with-modules",
                "--wait-supervisor",
                "60",
            )
            for g in ("g1", "g2")
        }
        procs += gws.values()
        # wait until the supervisor hears both, then cut g1's link for longer than the lease
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            text = (tmp_path / "sup.log").read_text()
            if "gateway g1 alive" in text and "gateway g2 alive" in text:
                break
            time.sleep(0.2)
        else:
            pytest.fail("the supervisor never heard both gateways:\n" + text)
        link = f"v{TAG}g1"
        subprocess.run(["ip", "-n", namespaces["g1"], "link", "set", link, "down"], check=True)
        time.sleep(12)
        subprocess.run(["ip", "-n", namespaces["g1"], "link", "set", link, "up"], check=True)
        assert all(p.poll() is None for p in gws.values()), "a gateway ended during the cut"
        for g, proc in gws.items():
            assert proc.wait(300) == 0, (tmp_path / f"{g}.log").read_text()
        assert sup.wait(120) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(10)
    sup_log = (tmp_path / "sup.log").read_text()
    assert sup_log.count("gateway g1 alive") >= 2, sup_log  # gone while cut, back after
    assert "gateway g1 gone" in sup_log
    assert "waiting for gateways g1, g2" in sup_log, sup_log  # what it waits for, said
    for g in ("g1", "g2"):
        log = (tmp_path / f"{g}.log").read_text()
        assert "30000 steps" in log and "alive 4/4" in log and "Traceback" not in log, log
        assert "waiting up to 60.0 s for the supervisor" in log, log
