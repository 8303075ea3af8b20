"""tools/test's last lines say what really happened (tools/test_report)."""

import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT


def report(
    tmp_path: Path, host: str, host_exit: int, lane: str | None, lane_exit: int, limit: int = 900
) -> tuple[int, list[str]]:
    (tmp_path / "host").write_text(host)
    if lane is not None:
        (tmp_path / "lane").write_text(lane)
    done = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "test_report"), str(tmp_path / "host"),
         str(host_exit), str(tmp_path / "lane"), str(lane_exit), str(limit)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    return done.returncode, done.stdout.splitlines()


HOST = "session started\n" + "".join(
    f"setup passed t.py::h{i}\ncall passed t.py::h{i}\nteardown passed t.py::h{i}\n"
    for i in range(5)
)


def test_a_lane_killed_at_its_limit_reports_what_it_ran(tmp_path: Path) -> None:
    lane = "session started\n" + "".join(
        f"setup passed v.py::t{i}\ncall {'failed' if i % 2 else 'passed'} v.py::t{i}\n"
        for i in range(13)
    )
    code, lines = report(tmp_path, HOST, 0, lane, 124)
    assert code == 1
    assert lines == [
        "host suite: 5 passed, 0 failed, 0 skipped",
        "vcan lane: 7 passed, 6 failed, 0 skipped; the guest was stopped at its 900 s limit "
        "before the end",
        "total: 12 passed, 6 failed, 0 skipped",
    ]


def test_the_tests_a_killed_lane_never_reached_did_not_run(tmp_path: Path) -> None:
    """Green tests and a guest stopped at its limit: the report names the test it was in,
    counts the ones it never reached as not run, and is red (CI of 2026-12-15: 15 of 17)."""
    lane = "session started\ncollected 4\n" + "".join(
        f"start v.py::t{i}\nsetup passed v.py::t{i}\ncall passed v.py::t{i}\n"
        f"teardown passed v.py::t{i}\n"
        for i in range(2)
    )
    lane += "start v.py::t2\nsetup passed v.py::t2\n"
    code, lines = report(tmp_path, HOST, 0, lane, 124)
    assert code == 1
    assert lines[1:] == [
        "vcan lane: 2 passed, 0 failed, 0 skipped, 2 not run; the guest was stopped at its "
        "900 s limit during v.py::t2",
        "total: 7 passed, 0 failed, 0 skipped, 2 not run",
    ]


def test_a_lane_that_never_started_did_not_run(tmp_path: Path) -> None:
    code, lines = report(tmp_path, HOST, 0, None, 3)
    assert code == 1 and lines[1].startswith("vcan lane: did not run (exit 3")
    assert lines[2] == "total: 5 passed, 0 failed, 0 skipped"


def test_errors_in_setup_teardown_or_collection_are_failures(tmp_path: Path) -> None:
    host = HOST + "setup failed t.py::s\ncollect failed t_broken.py\n"
    host += "setup passed t.py::d\ncall passed t.py::d\nteardown failed t.py::d\n"
    lane = "session started\nsetup passed v.py::a\ncall passed v.py::a\n"
    code, lines = report(tmp_path, host, 1, lane, 0)
    assert code == 1 and lines[0] == "host suite: 5 passed, 3 failed, 0 skipped"
    assert lines[1] == "vcan lane: 1 passed, 0 failed, 0 skipped"


def test_green_only_when_both_ran_clean(tmp_path: Path) -> None:
    lane = "session started\nsetup passed v.py::a\ncall passed v.py::a\n"
    assert report(tmp_path, HOST, 0, lane, 0)[0] == 0
    # a session that exits non-zero with no failed test (an internal error) is not green
    code, lines = report(tmp_path, HOST, 3, lane, 0)
    assert code == 1 and lines[0].endswith("but it ended with exit 3")


def test_a_session_writes_what_the_report_reads(tmp_path: Path) -> None:
    """tests/conftest.py's hooks: the real session's lines, in the order the report reads."""
    path = tmp_path / "outcomes"
    one = "tests/test_test_report.py::test_green_only_when_both_ran_clean"
    subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", one],
        cwd=ROOT, env={**os.environ, "THMAS_OUTCOMES": str(path)}, capture_output=True,
        check=True,
    )  # fmt: skip
    assert path.read_text().splitlines() == [
        "session started",
        "collected 1",
        f"start {one}",
        f"setup passed {one}",
        f"call passed {one}",
        f"teardown passed {one}",
    ]


def test_a_vcan_test_outside_the_lanes_file_is_refused(tmp_path: Path) -> None:
    """The lane collects tests/test_vcan.py alone: a vcan test elsewhere would never run."""
    stray = tmp_path / "test_stray.py"
    stray.write_text("import pytest\n\n\n@pytest.mark.vcan\ndef test_x() -> None:\n    pass\n")
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "tests.conftest",
         "--rootdir", str(ROOT), "-c", str(ROOT / "pyproject.toml"), str(stray)],
        cwd=ROOT, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert done.returncode == 4, done.stdout + done.stderr  # a usage error
    assert "vcan tests belong in tests/test_vcan.py" in done.stdout + done.stderr


def test_the_testing_page_shows_the_report_as_it_is_printed(tmp_path: Path) -> None:
    """docs/testing.md's example of a lane stopped at its limit is what the report prints for
    such a lane (the same counts, the same words)."""
    page = (ROOT / "docs" / "testing.md").read_text()
    shown = page.split("```text\n", 1)[1].split("```", 1)[0].splitlines()
    running = shown[0].rsplit(" during ", 1)[1]
    lane = "session started\ncollected 17\n" + "".join(
        f"start v.py::t{i}\nsetup passed v.py::t{i}\ncall passed v.py::t{i}\n"
        f"teardown passed v.py::t{i}\n"
        for i in range(15)
    )
    host = "session started\n" + "".join(f"call passed t.py::h{i}\n" for i in range(408))
    code, lines = report(tmp_path, host, 0, lane + f"start {running}\n", 124, 3000)
    assert code == 1 and lines[1:] == shown
