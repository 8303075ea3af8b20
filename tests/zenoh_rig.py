"""Helpers for Zenoh tests: free loopback ports, credentials, gateway processes."""

import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml

from tests.conftest import ROOT, example
from thmas_hil.config import Config
from thmas_hil.link.keys import SystemKeys
from thmas_hil.transport.loopback import zenoh_endpoint
from thmas_hil.transport.zenoh_roles import client_spec
from thmas_hil.transport.zenoh_session import open_session

USERS = {"supervisor": "sup-pw", "gateway": "gw-pw", "recorder": "rec-pw"}


def write_system(tmp: Path, gateways: list[str], *, steps: int = 600, **over: Any) -> Path:
    """The pumps example with Zenoh on loopback (fresh ports) and password authentication."""
    users = tmp / "users"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    data = example("pumps")
    data["system"]["steps"] = steps
    data["gateway"] = {"step_timeout": 5.0}
    data["zenoh"] = {
        "gateways": {g: zenoh_endpoint() for g in gateways},
        "credentials": str(users),
    }
    data.update(over)
    path = tmp / "system.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@contextmanager
def gateway_process(
    cfg_path: Path, name: str, log: Path, *, held: bool = False
) -> Iterator[subprocess.Popen[str]]:
    """``thmas-hil gateway --zenoh --with-modules`` in a process of its own; ``held``: it
    holds step 0 (``--wait-recorder``) until :func:`release` lets it go, so that a test can
    act on a gateway that is there, however fast or slow its run would be."""
    with log.open("w") as out:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "thmas_hil.cli.main",
                "gateway",
                "--config",
                str(cfg_path),
                "--name",
                name,
                "--bus",
                f"virtual:{name}",
                "--zenoh",
                "--with-modules",
                "--wait-supervisor",
                "30",
                *(["--wait-recorder", "600"] if held else []),
            ],
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.terminate()
            proc.wait(30)


@contextmanager
def release(cfg: Config) -> Iterator[None]:
    """Let a ``held`` gateway take its first step: a recorder's token, declared (for as long
    as this lasts) by the recorder's account; the test's supervisor already subscribes to the
    telemetry, which is what the gateway waits for besides."""
    with open_session(client_spec(cfg, "recorder")) as session:
        token = session.liveliness().declare_token(SystemKeys(cfg.system.name).recorder_alive)
        try:
            yield
        finally:
            token.undeclare()  # type: ignore[no-untyped-call]


def wait_progress(cond: Any, progress: Any, idle: float, what: str) -> None:
    """Wait until ``cond()``, for as long as ``progress()`` (a count) keeps growing: liveness
    by evidence, so a busy host that answers slowly still passes, and one that stopped
    answering fails after ``idle`` s without progress."""
    seen, since = progress(), time.monotonic()
    while not cond():
        if (now := progress()) != seen:
            seen, since = now, time.monotonic()
        elif time.monotonic() - since > idle:
            raise AssertionError(f"no progress for {idle} s (at {seen}) waiting for {what}")
        time.sleep(0.01)


def wait(cond: Any, timeout: float, what: str, poll: Any = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if poll is not None:
            poll()
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
