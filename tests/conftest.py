"""Shared fixtures: example configs, a builder for small random systems, a process's children;
hypothesis without its per-example deadline (a wall-clock limit: a busy machine would fail
it)."""

import copy
import os
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import settings

from thmas_hil import config

settings.register_profile("thmas", deadline=None)
settings.load_profile("thmas")

ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = ROOT / "config"


def example(name: str) -> dict[str, Any]:
    """The raw data of ``config/<name>.yaml`` (a fresh copy each call)."""
    data = yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text())
    assert isinstance(data, dict)
    return copy.deepcopy(data)


def children(pid: int) -> list[int]:
    """The process ids of process ``pid``'s children, from ``/proc`` (no process started: it
    is called from a running rig's hooks, where a fork beside Zenoh's threads can hang)."""
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            found += [int(p) for p in task.read_text().split()]
        except OSError:  # (a thread that ended meanwhile)
            continue
    return found


def small_system(
    N: int,
    sigma: int,
    x0: list[float],
    x_leader: float,
    k_fb: float,
    *,
    w: float = 1.0,
    M: int = 1000,
    steps: int = 1000,
    quantised: bool = False,
    topology: str = "ring",
    scheduler: str = "paper",
) -> config.Config:
    """A single-integrator system with a constant leader (Assumption 1)."""
    return config.parse(
        {
            "system": {"name": "t", "N": N, "Ts": 1.0, "M": M, "steps": steps},
            "plant": {"kind": "integrator", "w": w},
            "control": {
                "k_fb": k_fb,
                "quantised": quantised,
                "topology": topology,
                "scheduler": scheduler,
            },
            "initial": {"x": x0},
            "supervisor": {"profile": [{"m": 0, "sigma": sigma, "x_L": x_leader}]},
        }
    )


@pytest.fixture
def mmc_data() -> dict[str, Any]:
    return example("mmc")


@pytest.fixture
def pumps_data() -> dict[str, Any]:
    return example("pumps")


def pytest_sessionstart(session: pytest.Session) -> None:
    """With ``THMAS_OUTCOMES`` set (tools/test does), say that the session started: a lane
    whose guest is killed later still reports what it did (tools/test_report)."""
    if path := os.environ.get("THMAS_OUTCOMES"):
        with open(path, "a") as f:
            f.write("session started\n")


#: the vcan lane's one file: its slow emulated guest collects this file alone (tools/test)
LANE = "test_vcan.py"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A ``vcan`` test anywhere but in :data:`LANE` would never run in the lane: refused."""
    stray = [i.nodeid for i in items if i.get_closest_marker("vcan") and i.path.name != LANE]
    if stray:
        raise pytest.UsageError(f"vcan tests belong in tests/{LANE} (the lane's file): {stray}")


def pytest_collection_finish(session: pytest.Session) -> None:
    """How many tests the session is to run: those a killed lane never reached did not run."""
    if path := os.environ.get("THMAS_OUTCOMES"):
        with open(path, "a") as f:
            f.write(f"collected {len(session.items)}\n")


def pytest_runtest_logstart(nodeid: str, location: tuple[str, int | None, str]) -> None:
    """Which test is running: the one a killed lane was in the middle of."""
    if path := os.environ.get("THMAS_OUTCOMES"):
        with open(path, "a") as f:
            f.write(f"start {nodeid}\n")


def pytest_collectreport(report: pytest.CollectReport) -> None:
    """A module that failed to collect is a failure too."""
    if report.failed and (path := os.environ.get("THMAS_OUTCOMES")):
        with open(path, "a") as f:
            f.write(f"collect failed {report.nodeid}\n")


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Each test's outcome, one line per phase as it ends (appended, flushed at once)."""
    if path := os.environ.get("THMAS_OUTCOMES"):
        with open(path, "a") as f:
            f.write(f"{report.when} {report.outcome} {report.nodeid}\n")
