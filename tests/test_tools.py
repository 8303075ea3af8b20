"""Every Python tool in ``tools/`` loads and says how it is used: a tool that imports what
moved or was renamed fails here, not the first time someone runs it."""

import os
import re
import subprocess
import sys
import time

import pytest

from tests.conftest import ROOT, children

#: the tools that are Python programs, but test_report (it takes positional files only)
TOOLS = sorted(
    p.name
    for p in (ROOT / "tools").iterdir()
    if p.is_file()
    and p.read_text(errors="replace").startswith("#!/usr/bin/env python")
    and p.name != "test_report"
)


def test_the_tools_are_found() -> None:
    assert {"bench_sim", "exactness", "load", "soak", "fault_campaign"} <= set(TOOLS), TOOLS


@pytest.mark.parametrize("tool", TOOLS)
def test_every_tool_loads_and_prints_its_usage(tool: str) -> None:
    done = subprocess.run(
        [sys.executable, str(ROOT / "tools" / tool), "--help"],
        cwd=ROOT, capture_output=True, text=True, timeout=120, check=False,
        env=os.environ | {"PYTHONPATH": str(ROOT)},  # (this tree, whatever is installed)
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "usage" in (done.stdout + done.stderr).lower(), done.stdout


def test_the_hil_benchmark_runs_to_its_end() -> None:
    """``tools/bench_hil`` on a few steps (figures are not asserted: a benchmark's, not a
    test's): every section runs, the real-time one beside its cyclictest anchor where
    rt-tests is there."""
    done = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "bench_hil"), "--steps", "30", "--rt-steps", "300"],
        cwd=ROOT, capture_output=True, text=True, timeout=600, check=False,
        env=os.environ | {"PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    for boards, gateway in (("python", "python"), ("c", "python"), ("c", "c")):
        # at 1 ms, 2 ms and 250 us, each run or refused (a loop that needs longer here)
        rows = re.findall(rf"{boards} boards, gateway.impl {gateway}: (timing: real time|refused: "
                          r"gateway.period = 0.00025 s: the gateway's loop needs at least)",
                          done.stdout)  # fmt: skip
        assert len(rows) == 3 and rows[:2] == ["timing: real time"] * 2, done.stdout
    floors = re.findall(r"floor of send \+ collect\): round trip p50 [\d.]+ us.*; \d+ overruns$",
                        done.stdout, re.M)  # fmt: skip
    assert len(floors) == 3, done.stdout
    lockstep = re.findall(r"\(lockstep's floor, N = 12\): round trip p50 [\d.]+ us.*; "
                          r"\d+ frames/s$", done.stdout, re.M)  # fmt: skip
    assert len(lockstep) == 1, done.stdout
    # lockstep with the C boards in their own process: with either gateway, for N = 4, 12, 48
    beside = re.findall(r"^\s+(?:4|12|48)\s+process\s+c\s+(?:python|c)\s", done.stdout, re.M)
    assert len(beside) == 6, done.stdout
    assert "the longest step: leader" in done.stdout
    # the C gateway's loop time against its goal and the socket pair's round trip beside it
    # (at 250 us the C loop may be refused too)
    goals = re.findall(r"^    loop time p99 [\d.]+ us \(goal < 100 us; the socket pair's own "
                       r"round trip in this run: p99 [\d.]+ us\)$", done.stdout, re.M)  # fmt: skip
    assert len(goals) == rows.count("timing: real time"), done.stdout
    assert "numpy" not in done.stderr and "Warning" not in done.stderr, done.stderr[-3000:]


def test_a_terminated_load_stops_its_load_and_its_command() -> None:
    """``kill`` (SIGTERM) of ``tools/load`` stops what it started, as Ctrl-C does: a CPU hog
    left behind would load every run after it (seen: a second load's runs went on)."""
    load = subprocess.Popen(
        [sys.executable, str(ROOT / "tools" / "load"), "--hogs", "1", "--no-guest", "--no-run",
         "--", "sleep", "600"],
        cwd=ROOT, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert load.stderr is not None
    assert "CPU hogs" in load.stderr.readline()  # the load is under way
    started = children(load.pid)
    while len(started) < 2:  # the hog, then the command
        time.sleep(0.05)
        started = children(load.pid)
    load.terminate()
    assert load.wait(60) == 143
    for pid in started:  # gone (reaped by tools/load), not merely signalled
        assert not os.path.exists(f"/proc/{pid}"), pid


def test_a_load_terminated_as_it_starts_its_command_leaves_nothing_running() -> None:
    """SIGTERM right as ``tools/load`` starts its command (no load: it starts at once) is
    taken once the command is known, and the command is stopped with the rest: a SIGTERM
    between the command's fork and its exec used to leave it running (seen under load)."""
    marker = f"{600 + os.getpid() % 1000}.{time.monotonic_ns() % 10**6}"
    for _ in range(15):
        load = subprocess.Popen(
            [sys.executable, str(ROOT / "tools" / "load"), "--hogs", "0", "--no-guest",
             "--no-run", "--", "sleep", marker],
            cwd=ROOT, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert load.stderr is not None
        assert "CPU hogs" in load.stderr.readline()
        load.terminate()
        assert load.wait(60) == 143
    left = subprocess.run(
        ["pgrep", "-f", f"sleep {marker}"], capture_output=True, text=True, check=False
    )
    assert left.stdout == "", f"commands left running: {left.stdout.split()}"
