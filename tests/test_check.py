"""Traces: ``--log`` writes every frame in each format python-can has here, and ``thmas-hil check``
passes clean runs and names what is wrong in edited ones (a board that answers late, skips a
step, applies the wrong input; a SYNC with a wrong active set)."""

from pathlib import Path

import can
import numpy as np
import pytest

from thmas_hil import config
from thmas_hil.assembly import hil_rig
from thmas_hil.cli.main import main
from thmas_hil.config import BusSpec
from thmas_hil.errors import BusError
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import State, Sync
from thmas_hil.results.conformance import ConformanceReport, check, read_trace
from thmas_hil.results.rerun_recorder import read_recording
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import resolve
from thmas_hil.transport.canbus import trace_output

STEPS = 120


def _run(example: str, log: Path, steps: int = STEPS, fd: bool = False) -> tuple[int, int]:
    """A gateway and its boards (a thread) for ``steps`` steps with ``--log`` (on a CAN FD
    network with ``fd``); returns the frames sent by the gateway and by the boards."""
    cfg = config.load(f"config/{example}.yaml").derive(can={"fd": fd})
    out = trace_output(str(log), force=True)
    with hil_rig(resolve(cfg, steps), BusSpec("virtual", f"trace-{log.name}"), log=out) as rig:
        rig.gateway.run(steps)
    assert rig.rack is not None
    return rig.gateway.counters.tx_frames, rig.rack.sent


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv", ".trc", ".db"])
def test_log_writes_every_frame_in_every_format(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    tx, boards = _run("pumps", path, 40)
    frames = list(can.LogReader(str(path)))
    assert len(frames) == tx + boards  # both directions, every frame
    assert all(not m.is_extended_id for m in frames)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_an_fd_networks_trace_keeps_the_format_and_conforms(tmp_path: Path, suffix: str) -> None:
    """``can.fd``: the traces that hold CAN FD frames keep them so (SYNC, STATE ... FD with
    bit rate switching, CiA 301's classic), and ``check`` finds the run conforming."""
    path = tmp_path / f"run{suffix}"
    tx, boards = _run("pumps", path, 40, fd=True)
    frames = list(can.LogReader(str(path)))
    assert len(frames) == tx + boards
    codec = Codec(4, fd=True)
    for m in frames:
        frame = codec.decode(m)  # of the format the network gives it, or it raises
        assert m.is_fd is m.bitrate_switch is codec.is_fd(type(frame))
    assert sum(m.is_fd for m in frames) > 40 * 5 > 0
    cfg = config.load("config/pumps.yaml").derive(can={"fd": True})
    report = ConformanceReport()
    assert check(resolve(cfg, 40), read_trace(str(path), codec, report)).ok


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_run_logs_its_default_bus_in_the_formats_that_number_channels(
    tmp_path: Path, suffix: str
) -> None:
    """``run --log x.blf`` on the embedded default bus (``virtual:run-<folder>``, whose name
    ends in the folder's time: a channel number BLF cannot hold) writes the trace, and it
    conforms (it raised struct.error in the trace's thread)."""
    log, out = tmp_path / f"run{suffix}", tmp_path / "pumps-20261215-111345"  # as runs/ names it
    args = ["run", "config/pumps.yaml", "--steps", "20", "--out", str(out), "--log", str(log)]
    assert main(args) == 0
    assert main(["check", str(log), "--config", "config/pumps.yaml", "--steps", "20"]) == 0


@pytest.mark.parametrize("suffix", [".trc", ".csv"])
def test_a_trace_writer_that_loses_fd_frames_is_refused(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    with pytest.raises(BusError, match=rf"{suffix} writer .*use .blf, .asc or .log"):
        _run("pumps", path, 5, fd=True)


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[str]]:
    out = {}
    for example in ("mmc", "pumps"):
        path = tmp_path_factory.mktemp(example) / "run.log"
        _run(example, path)
        out[example] = path.read_text().splitlines()
    return out


def _check(example: str, lines: list[str], tmp_path: Path) -> ConformanceReport:
    path = tmp_path / "edited.log"
    path.write_text("\n".join(lines) + "\n")
    cfg = config.load(f"config/{example}.yaml")
    report = ConformanceReport()
    frames = read_trace(str(path), Codec(cfg.system.N), report)
    return check(resolve(cfg, STEPS), frames)


def _frame(line: str) -> tuple[int, bytes]:
    ident, _, data = line.split()[2].partition("#")
    return int(ident, 16), bytes.fromhex(data)


def _line(line: str, frame_id: int, data: bytes) -> str:
    ts, channel, _ = line.split()[:3]
    return f"{ts} {channel} {frame_id:03X}#{Codec(4).seal(frame_id, data).hex().upper()}"


def _states(lines: list[str], module: int) -> list[int]:
    return [i for i, line in enumerate(lines) if _frame(line)[0] == 0x180 + module]


@pytest.mark.parametrize("example", ["mmc", "pumps"])
def test_a_clean_run_conforms(example: str, clean: dict[str, list[str]], tmp_path: Path) -> None:
    report = _check(example, clean[example], tmp_path)
    assert report.ok, str(report)
    assert report.steps == STEPS + 1 and sorted(report.answer_times) == [1, 2, 3, 4]


def test_a_board_that_skips_a_step(clean: dict[str, list[str]], tmp_path: Path) -> None:
    lines = list(clean["mmc"])
    del lines[_states(lines, 3)[50]]
    report = _check("mmc", lines, tmp_path)
    assert (
        report.violations["state_missing"] == 1
        and "module 3" in report.examples["state_missing"][0]
    )


@pytest.mark.parametrize("steps_late", [1, 3])
def test_a_board_that_answers_late(
    clean: dict[str, list[str]], tmp_path: Path, steps_late: int
) -> None:
    """Module 2's STATE of step 60 comes after the SYNC of step 60 + ``steps_late``: lateness,
    its own verdict, and not a wrong value (the law is checked on the state of its step)."""
    lines = list(clean["pumps"])
    i = _states(lines, 2)[60]
    late = lines.pop(i)
    syncs = [j for j in range(i, len(lines)) if _frame(lines[j])[0] == 0x200]
    lines.insert(syncs[steps_late - 1] + 1, late)
    report = _check("pumps", lines, tmp_path)
    assert dict(report.violations) == {"state_late": 1}, str(report)
    assert f"k = 60: module 2's STATE came after the SYNC of step {60 + steps_late}" in str(report)


def test_a_board_that_applies_the_wrong_input(clean: dict[str, list[str]], tmp_path: Path) -> None:
    """Module 1's STATE of step 80 reports the opposite insertion (and the state that goes
    with it), as a board with its bridge wired the wrong way round would."""
    lines = list(clean["mmc"])
    codec = Codec(4)
    for i in _states(lines, 1):
        frame_id, data = _frame(lines[i])
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
        st = codec.decode(msg)
        assert isinstance(st, State)
        if st.k == 80 and st.n_applied != 0:
            wrong = State(1, st.x, st.k, -st.n_applied, True, False, False, st.alive)
            lines[i] = _line(lines[i], frame_id, bytes(codec.encode(wrong).data))
            break
    else:
        pytest.fail("module 1 applied no input at k = 80")
    report = _check("mmc", lines, tmp_path)
    assert report.violations["wrong_input"] == 1, str(report)
    assert "module 1" in report.examples["wrong_input"][0]


def test_a_sync_with_a_wrong_active_set(clean: dict[str, list[str]], tmp_path: Path) -> None:
    lines = list(clean["pumps"])
    codec = Codec(4)
    syncs = [i for i, line in enumerate(lines) if _frame(line)[0] == 0x200]
    i = syncs[30]
    frame_id, data = _frame(lines[i])
    seg = codec.decode(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
    assert isinstance(seg, Sync)
    wrong = Sync(seg.segment, seg.k, seg.active_mask ^ 0b1111)
    lines[i] = _line(lines[i], frame_id, bytes(codec.encode(wrong).data))
    report = _check("pumps", lines, tmp_path)
    assert report.violations["active_set"] >= 1, str(report)
    assert "k = 30" in report.examples["active_set"][0]


def test_check_cli_exit_codes(
    clean: dict[str, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = tmp_path / "good.log"
    good.write_text("\n".join(clean["pumps"]) + "\n")
    run = ["--config", "config/pumps.yaml", "--steps", str(STEPS)]
    assert main(["check", str(good), *run]) == 0
    assert "conforms" in capsys.readouterr().out
    lines = list(clean["pumps"])
    del lines[_states(lines, 4)[10]]  # a step's STATE of module 4 lost
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(lines) + "\n")
    assert main(["check", str(bad), *run]) == 1
    out = capsys.readouterr()
    assert "state_missing: 1" in out.out and "does not conform" in out.err
    assert main(["check", str(tmp_path / "none.log"), *run]) == 2
    assert "no such trace file" in capsys.readouterr().err


def test_check_is_not_fooled_by_a_damaged_trace(
    clean: dict[str, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Empty and unreadable files are an error (exit 2, one line), not a verdict; a trace cut
    short fails unless --partial; a flipped bit is a CRC error of its ID at its step."""
    run = ["--config", "config/pumps.yaml", "--steps", str(STEPS)]
    for name, content in (("empty.blf", b""), ("junk.blf", b"LOGG" + bytes(50)), ("e.log", b"")):
        (tmp_path / name).write_bytes(content)
        assert main(["check", str(tmp_path / name), *run]) == 2, name
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    cut = tmp_path / "cut.log"
    cut.write_text("\n".join(clean["pumps"][: len(clean["pumps"]) // 3]) + "\n")
    assert main(["check", str(cut), *run]) == 1
    assert "ends_early: 1" in capsys.readouterr().out
    assert main(["check", str(cut), *run, "--partial"]) == 0
    lines = list(clean["pumps"])
    i = _states(lines, 3)[42]
    frame_id, data = _frame(lines[i])
    ts, channel, _ = lines[i].split()[:3]  # one bit flipped, the CRC left as it was
    lines[i] = f"{ts} {channel} {frame_id:03X}#{(bytes([data[0] ^ 0x04]) + data[1:]).hex()}"
    flipped = tmp_path / "flipped.log"
    flipped.write_text("\n".join(lines) + "\n")
    assert main(["check", str(flipped), *run]) == 1
    said = capsys.readouterr().out
    assert "rejected_frame: 1" in said and "1 rejected" in said
    assert f"k = 42: bad_crc: id 0x{frame_id:03X}" in said, said


def test_check_rrd_records_the_trace_as_run_does(
    clean: dict[str, list[str]], tmp_path: Path
) -> None:
    """``check --rrd``: the decoded trace under the entities of ``run``, its states the
    simulator's (float32 frames) at every step, its active sets the scheduler's."""
    trace = tmp_path / "good.log"
    trace.write_text("\n".join(clean["mmc"]) + "\n")
    rrd = tmp_path / "trace.rrd"
    run = ["--config", "config/mmc.yaml", "--steps", str(STEPS), "--rrd", str(rrd)]
    assert main(["check", str(trace), *run]) == 0
    assert main(["check", str(trace), *run]) == 2  # the recording exists: not overwritten
    got = read_recording(rrd)
    ran = tmp_path / "run"
    assert main(["run", "config/mmc.yaml", "--steps", "20", "--out", str(ran)]) == 0
    entities = {e for e in read_recording(ran / "recording.rrd") if not e.startswith("/bus")}
    assert entities - {"/events"} <= set(got)
    sim = simulate(resolve(config.load("config/mmc.yaml"), STEPS), heard="float32")
    for k in (0, 1, 17, STEPS):  # the boards' states as the wire carries them (float32)
        assert got["/x"][k][:4] == sim.followers[k].astype(np.float32).tolist()
    for k in (0, 5, STEPS - 1):
        assert got["/q"][k] == sim.active[k].astype(float).tolist()
