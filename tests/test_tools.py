"""Every Python tool in ``tools/`` loads and says how it is used: a tool that imports what
moved or was renamed fails here, not the first time someone runs it."""

import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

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
    assert done.stdout.count("gateway: timing: real time") == 2, done.stdout
    assert "the longest step: leader" in done.stdout
