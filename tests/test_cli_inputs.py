"""Bad input on the command line and in config files: a one-line error and exit 2, never a
traceback; python-can's bus configuration precedence; outputs never overwritten by surprise."""

import signal
import subprocess
import sys
from pathlib import Path

import pytest

import thmas_hil.cli
from tests.zenoh_rig import write_system
from thmas_hil import config
from thmas_hil.cli.main import main
from thmas_hil.cli.progress import StatusLine
from thmas_hil.errors import ConfigError, GainBoundError
from thmas_hil.results.rerun_recorder import read_recording
from thmas_hil.system import resolve
from thmas_hil.transport.files import Folder

ROOT = Path(__file__).resolve().parent.parent


def cli(*args: str, env: dict[str, str] | None = None, cwd: Path = ROOT) -> tuple[int, str]:
    """thmas-hil in a process of its own (as a user runs it): exit code and stderr."""
    done = subprocess.run(
        [sys.executable, "-m", "thmas_hil.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
        env=env,
        check=False,
    )
    return done.returncode, done.stderr


def one_line_error(code: int, err: str, *expected: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    for text in expected:
        assert text in last, last


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["run", "config/pumps.yaml", "--steps", "0"], ["--steps: expected at least 1"]),
        (["run", "config/pumps.yaml", "--steps", "-3"], ["expected at least 1"]),
        (["gateway", "--config", "config/pumps.yaml", "--steps", "0"], ["at least 1"]),
        (["simulate", "config/pumps.yaml", "--steps", "x"], ["expected a whole number"]),
        (["gateway", "--config", "config/pumps.yaml", "--bus", ":vcan0"], ["INTERFACE:CHANNEL"]),
        (["gateway", "--config", "config/pumps.yaml", "--bus", "nonsense:x"], ["unknown CAN"]),
        (["gateway", "--config", "config/pumps.yaml", "--bus", "udp_multicast:x"], ["loopback"]),
        (["gateway", "--config", "config/pumps.yaml", "-i", "kvaser", "-c", "0"], ["kvaser:0"]),
        (["dbc", "--offset", "100", "--modules", "40", "--export", "/tmp/never.dbc"], ["node 140"]),
        (["dbc", "--modules", "512"], ["expected 1..127 (CANopen node-IDs)"]),
        (["record", "--config", "config/pumps.yaml", "--out", "/proc/nope/x.rrd"], ["/proc"]),
        (["check", "/nonexistent.log", "--config", "config/pumps.yaml"], ["no such trace"]),
    ],
)
def test_bad_arguments_are_one_line(args: list[str], expected: list[str]) -> None:
    one_line_error(*cli(*args), *expected)


def test_socketcan_without_kernel_support_says_so() -> None:
    code, err = cli("gateway", "--config", "config/pumps.yaml", "-i", "socketcan", "-c", "nope0")
    assert code == 2 and "Traceback" not in err
    # on this machine the kernel has no CAN; on one with SocketCAN the interface is missing
    assert "no SocketCAN" in err or "nope0" in err, err


def test_python_can_configuration_is_used_and_checked(tmp_path: Path) -> None:
    """CAN_INTERFACE / CAN_CHANNEL choose the bus when the command line and config do not; a
    bad one is an error (never silently ignored); -i / -c win over them."""
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    code, err = cli("gateway", "--config", "config/pumps.yaml", env=env | {"CAN_INTERFACE": "x"})
    one_line_error(code, err, "CAN_INTERFACE", "'x'")
    code, _ = cli(
        "gateway", "--config", "config/pumps.yaml", "--with-modules", "--steps", "5",
        env=env | {"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "from-env"},
    )  # fmt: skip
    assert code == 0
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from-file\n")
    done = subprocess.run(
        [sys.executable, "-m", "thmas_hil.cli.main", "gateway", "--config", "config/pumps.yaml",
         "--with-modules", "--steps", "5"],
        capture_output=True, text=True, timeout=120, cwd=ROOT, env=env, check=False,
    )  # fmt: skip
    assert done.returncode == 0 and "on virtual:from-file" in done.stdout, done.stderr
    done = subprocess.run(
        [sys.executable, "-m", "thmas_hil.cli.main", "gateway", "--config", "config/pumps.yaml",
         "--with-modules", "--steps", "5", "-i", "virtual", "-c", "from-cli"],
        capture_output=True, text=True, timeout=120, cwd=ROOT, env=env, check=False,
    )  # fmt: skip
    assert done.returncode == 0 and "on virtual:from-cli" in done.stdout


def test_outputs_are_not_overwritten_without_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sim.npz"
    assert main(["simulate", "config/pumps.yaml", "--steps", "10", "--out", str(out)]) == 0
    before = out.read_bytes()
    assert main(["simulate", "config/pumps.yaml", "--steps", "20", "--out", str(out)]) == 2
    assert "exists (add --force to replace it)" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert (
        main(["simulate", "config/pumps.yaml", "--steps", "20", "--out", str(out), "--force"]) == 0
    )
    assert out.read_bytes() != before


def test_run_folders_are_never_shared(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two runs started in the same second get two folders (and two buses)."""
    monkeypatch.chdir(tmp_path)
    a, b = Folder.for_run("x"), Folder.for_run("x")
    assert a.path != b.path and a.path.is_dir() and b.path.is_dir()
    a.close()
    b.close()


def test_yaml_floats_as_yaml_1_2(tmp_path: Path) -> None:
    text = (ROOT / "config" / "mmc.yaml").read_text()
    path = tmp_path / "mmc.yaml"
    path.write_text(text.replace("Ts: 2.5e-6", "Ts: 25e-7"))
    assert config.load(path).system.Ts == 2.5e-6


def _profile(tmp_path: Path, entries: str) -> Path:
    path = tmp_path / "p.yaml"
    path.write_text(
        "system: {name: p, N: 4, Ts: 1e-2, M: 100, steps: 300}\n"
        "plant: {kind: pump, w: 200}\ncontrol: {k_fb: 0.002, quantised: false}\n"
        "initial: {x: [0, 4, 8, 15]}\nsupervisor:\n  profile:\n" + entries
    )
    return path


def test_theorem_1_refusal_names_file_and_key(tmp_path: Path) -> None:
    path = _profile(tmp_path, "    - {m: 0, sigma: 3, x_L: 10}\n    - {m: 2, k_fb: 1.0}\n")
    with pytest.raises(GainBoundError) as e:
        resolve(config.load(path))
    assert e.value.key == "supervisor.profile[1].k_fb" and e.value.source == str(path)
    assert str(e.value).startswith(f"{path}: supervisor.profile[1].k_fb = 1: ")


def test_profile_entries_twice_or_too_late(tmp_path: Path) -> None:
    path = _profile(tmp_path, "    - {m: 0, sigma: 3, x_L: 10}\n    - {m: 0, sigma: 2}\n")
    with pytest.raises(ConfigError, match=r"supervisor.profile\[1\] is for period m = 0 again"):
        config.load(path)
    path = _profile(tmp_path, "    - {m: 0, sigma: 3, x_L: 10}\n    - {m: 7, sigma: 2}\n")
    warnings = resolve(config.load(path)).warnings
    assert any("supervisor.profile[1] is for period m = 7" in w for w in warnings)


def test_key_paths_are_written_one_way(tmp_path: Path) -> None:
    path = _profile(tmp_path, "    - {m: 0, sigma: 3, x_L: 10, bogus: 1}\n")
    with pytest.raises(ConfigError, match=r"supervisor\.profile\[0\]\.bogus: unknown key"):
        config.load(path)


def test_the_wrapper_keeps_the_callers_directory(tmp_path: Path) -> None:
    (tmp_path / "mine.yaml").write_text((ROOT / "config" / "pumps.yaml").read_text())
    done = subprocess.run(
        [str(ROOT / "tools" / "thmas-hil"), "simulate", "mine.yaml", "--steps", "10",
         "--out", "here.npz"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "here.npz").is_file()


def test_record_until_gone_stops_by_itself(tmp_path: Path) -> None:
    """``record --until-gone`` says what it waits for, records the gateway's run and stops when
    the gateway has gone."""
    path = write_system(tmp_path, ["gw0"], steps=4000)
    out = tmp_path / "rec.rrd"
    gw = subprocess.Popen(
        [sys.executable, "-m", "thmas_hil.cli.main", "gateway", "--config", str(path),
         "--name", "gw0", "--bus", "virtual:gw0", "--zenoh", "--with-modules"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        done = subprocess.run(
            [sys.executable, "-m", "thmas_hil.cli.main", "record", "--config", str(path),
             "--out", str(out), "--until-gone", "--duration", "120"],
            cwd=ROOT, capture_output=True, text=True, timeout=150, check=False,
        )  # fmt: skip
        assert gw.wait(60) == 0
    finally:
        gw.kill()
    err = done.stderr
    assert done.returncode == 0, err
    assert "waiting for telemetry" in err and "gateway gw0 alive" in err and "gone: stopping" in err
    assert "--duration" not in err and read_recording(out)["/x"]  # stopped by itself, recorded


@pytest.mark.parametrize("phase", ["thmas_hil.cli.main.build_parser", "thmas_hil.config.load"])
def test_ctrl_c_while_starting_is_exit_130_in_one_line(
    phase: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A Ctrl-C before the command has taken SIGINT for itself (while the command line is
    parsed, while the config loads): exit 130 and one line, never a traceback."""

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(phase, interrupted)
    monkeypatch.setattr(sys, "argv", ["thmas-hil", "run", "config/pumps.yaml"])
    assert thmas_hil.cli.entry_point() == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [err.strip()] and "interrupted" in err, err


def test_ctrl_c_once_started_stops_the_run_cleanly(tmp_path: Path) -> None:
    """SIGINT after start-up (the first line printed): the run stops, the modules go to their
    safe state, a summary is printed and the exit code is 130."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "thmas_hil.cli", "run", "config/mmc.yaml", "--steps", "500000",
         "--out", str(tmp_path / "run")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stderr is not None
    first = proc.stderr.readline()
    assert "run folder" in first, first
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "stopped: modules in safe state" in out, out + err


def test_the_status_line_keeps_other_lines_whole(capsys: pytest.CaptureFixture[str]) -> None:
    """On a terminal, progress redraws one line in place; a line said meanwhile is printed
    whole above it and the status comes back below; nothing is drawn off a terminal."""
    line = StatusLine(enabled=True, every=0.0)
    line.show("k 10")
    line.say("gateway g1 gone")
    line.show("k 20")
    line.end()
    assert capsys.readouterr().err == ("\r\033[Kk 10\r\033[Kgateway g1 gone\nk 10\r\033[Kk 20\n")
    quiet = StatusLine(enabled=False)
    quiet.show("k 10")
    quiet.say("gateway g1 gone")
    quiet.end()
    assert capsys.readouterr().err == "gateway g1 gone\n"


def test_debug_prints_the_traceback_and_verbose_the_loggers(tmp_path: Path) -> None:
    """``-d``: an error's traceback before its one line (as cantools' ``-d``); ``-v``: each
    module's logger on stderr (the gateway's events among them); neither by default."""
    code, err = cli("-d", "simulate", str(tmp_path / "missing.yaml"))
    assert (
        code == 2
        and "Traceback" in err
        and err.strip().splitlines()[-1].startswith("thmas-hil simulate: error:")
    ), err
    out = tmp_path / "run"
    code, err = cli("-v", "run", "config/pumps.yaml", "--steps", "20", "--out", str(out))
    assert code == 0, err
    assert "thmas_hil.apps.gateway INFO: k=0 info module_boot: module 1 booted" in err, err
    code, err = cli("run", "config/pumps.yaml", "--steps", "20", "--out", str(out), "--force")
    assert code == 0 and "thmas_hil.apps.gateway" not in err, err
