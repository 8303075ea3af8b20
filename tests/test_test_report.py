"""tools/test's last lines say what really happened (tools/test_report)."""

import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT


def report(
    tmp_path: Path, host: str, host_exit: int, lane: str | None, lane_exit: int
) -> tuple[int, list[str]]:
    (tmp_path / "host").write_text(host)
    if lane is not None:
        (tmp_path / "lane").write_text(lane)
    done = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "test_report"), str(tmp_path / "host"),
         str(host_exit), str(tmp_path / "lane"), str(lane_exit), "900"],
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
        "vcan lane: 7 passed, 6 failed, 0 skipped, guest stopped at its 900 s limit before the end",
        "total: 12 passed, 6 failed, 0 skipped",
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
