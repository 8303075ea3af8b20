"""Rerun: every signal of every step in the .rrd, equal to the telemetry; ``thmas-hil run`` on
both examples against the simulator; ``simulate --rrd``; stopping mid-run."""

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr

from thmas_hil import config
from thmas_hil.cli.main import main
from thmas_hil.config import BusSpec
from thmas_hil.link.messages import StepTelemetry
from thmas_hil.results.rerun_recorder import RerunRecorder, open_stream, read_recording
from thmas_hil.runner import run_system
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import resolve
from thmas_hil.testing.campaign import emulated_rig

SIGNALS = [
    "/x",
    "/q",
    "/sigma",
    "/m",
    "/n",
    "/error/max",
    "/error/rms",
    "/duty",
    "/switches",
    "/bus/tx_frames",
    "/bus/rx_frames",
    "/bus/rejected",
]


def test_every_step_of_every_signal_is_in_the_recording(
    tmp_path: Path, pumps_data: dict[str, Any]
) -> None:
    pumps_data["gateway"] = {"step_timeout": 5.0}
    cfg = config.parse(pumps_data)
    K = 400
    path = tmp_path / "run.rrd"
    stream = open_stream(path, n_modules=4)
    recorder = RerunRecorder(stream, 4, cfg.system.Ts, batch=64)
    seen: list[StepTelemetry] = []
    with emulated_rig(cfg, K) as r:
        r.gateway.hooks += [seen.append, recorder.on_telemetry]
        r.gateway.event_hooks.append(recorder.on_event)
        r.gateway.run(K)
    recorder.flush()
    stream.disconnect()
    data = read_recording(path)
    for signal in SIGNALS:
        steps = sorted(data[signal])
        assert steps == list(range(K + 1 if signal not in ("/n", "/switches") else K)), signal
    by_k = {t.k: t for t in seen}
    for k in range(K + 1):
        t = by_k[k]
        np.testing.assert_array_equal(data["/x"][k], [*t.x, t.x_leader])
        assert data["/sigma"][k] == t.sigma and data["/m"][k] == t.m
        assert data["/q"][k] == [1.0 if i + 1 in t.active else 0.0 for i in range(4)]
        assert data["/error/max"][k] == pytest.approx(t.error)
        assert data["/bus/tx_frames"][k] == t.counters["tx_frames"]
        if k:
            assert data["/n"][k - 1] == list(t.n_prev.astype(float))
        for i in range(4):  # markers at exactly the steps each follower is active
            active = data[f"/x_active/x_{i + 1}"]
            assert (k in active) == (i + 1 in t.active), (k, i)
            if k in active:
                assert active[k] == t.x[i]
    assert any(
        "command_applied" in str(v) or "safe_state" in str(v) for v in data["/events"].values()
    )
    assert recorder.lost == 0 and recorder.logged == K + 1


@pytest.mark.parametrize("example", ["mmc", "pumps"])
def test_run_on_each_example_matches_the_simulator(
    example: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert main(["run", f"config/{example}.yaml", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    sim = simulate(resolve(config.load(f"config/{example}.yaml")), heard="float32").summary()
    for key in ("steps", "settling_step", "duty_min", "duty_max", "switches_total", "switches_max"):
        assert summary[key] == sim[key], key
    for key in ("final_error", "final_rms_error", "tail_max_error"):
        assert summary[key] == pytest.approx(sim[key], rel=1e-5, abs=1e-6), key
    steps = sim["steps"]
    assert isinstance(steps, int)
    assert summary["recorded_steps"] == steps + 1 and summary["lost_by_recorder"] == 0
    assert f"recording: {out / 'recording.rrd'}" in text
    data = read_recording(out / "recording.rrd")
    assert sorted(data["/x"]) == list(range(steps + 1))
    assert (out / "zenoh-users").stat().st_mode & 0o077 == 0


def test_stopping_mid_run_leaves_safe_modules_and_a_complete_recording(
    tmp_path: Path, pumps_data: dict[str, Any]
) -> None:
    cfg = config.parse(pumps_data)
    result: Any = None
    holder: dict[str, int] = {"k": 0}

    def progress(t: StepTelemetry) -> None:
        holder["k"] = t.k

    (result,) = run_system(
        cfg,
        tmp_path / "run",
        bus=BusSpec("virtual", "stop-test"),
        progress=progress,
        stop=lambda: holder["k"] >= 120,
    ).values()
    assert result.stopped and result.trajectory.steps == 121
    assert any(e.kind == "safe_state" and "stopped" in e.text for e in result.events)
    data = read_recording(result.recording)
    assert sorted(data["/x"]) == list(range(122))


def test_simulate_writes_the_same_signals(tmp_path: Path) -> None:
    path = tmp_path / "sim.rrd"
    assert main(["simulate", "config/pumps.yaml", "--steps", "300", "--rrd", str(path)]) == 0
    data = read_recording(path)
    traj = simulate(resolve(config.load("config/pumps.yaml"), 300))
    for signal in SIGNALS[:9]:  # (not the bus counters: a simulation has no bus)
        assert len(data[signal]) in (300, 301), signal
    np.testing.assert_allclose(data["/x"][150], traj.x[150])
    assert data["/n"][10] == list(traj.u[10])


def test_run_with_the_demand_policy_ends_at_the_total_over_n(
    tmp_path: Path, pumps_data: dict[str, Any]
) -> None:
    """``supervisor.policy: demand`` through ``thmas-hil run``: x_L = total / N (40 L/s over
    four pumps, then 56), not the profile's 12; the pumps follow it; and the run is
    reproducible."""
    pumps_data["supervisor"] |= {
        "policy": "demand",
        "demand": [{"m": 0, "total": 40.0}, {"m": 6, "total": 56.0}],
    }
    cfg = config.parse(pumps_data)
    (result,) = run_system(
        cfg, tmp_path / "run", bus=BusSpec("virtual", "demand"), steps=1200
    ).values()
    assert result.failure is None
    x_leader = result.trajectory.x_leader
    assert x_leader[-1] == pytest.approx(14.0)
    assert x_leader[300] == pytest.approx(10.0)  # period 3: the first total
    assert float(np.max(np.abs(result.trajectory.followers[-1] - 14.0))) < 1.0
    # in lockstep each period's decision is waited for at its boundary: the same run again
    # is the same, bit for bit (sigma too: it depends on the error the supervisor saw)
    (again,) = run_system(
        cfg, tmp_path / "again", bus=BusSpec("virtual", "demand"), steps=1200
    ).values()
    np.testing.assert_array_equal(again.trajectory.x, result.trajectory.x)
    np.testing.assert_array_equal(again.trajectory.sigma, result.trajectory.sigma)


def test_rerun_compares_a_recording_with_itself(tmp_path: Path) -> None:
    """``rerun rrd compare``, rerun's own regression tool, passes a run's recording against
    itself (it fails on NaN placeholders, which the recording therefore has none of)."""
    out = tmp_path / "run"
    assert main(["run", "config/pumps.yaml", "--steps", "150", "--out", str(out)]) == 0
    rrd = str(out / "recording.rrd")
    rerun = Path(sys.executable).with_name("rerun")
    done = subprocess.run(
        [str(rerun), "rrd", "compare", rrd, rrd],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]


def test_a_long_recording_goes_on_in_segments(
    tmp_path: Path, pumps_data: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Rerun's .rrd file sink indexes every chunk until the file closes: a run's recording goes
    on in a new file every SEGMENT_CHUNKS chunks (here a batch of 1,000 steps fills one), each
    a whole .rrd with the series' names, all one recording: read together they hold every
    step."""
    monkeypatch.setattr("thmas_hil.results.rerun_recorder.SEGMENT_CHUNKS", 20)
    cfg = config.parse(pumps_data)
    (result,) = run_system(
        cfg, tmp_path / "run", bus=BusSpec("virtual", "segments"), steps=3500
    ).values()
    assert result.failure is None and result.lost_by_recorder == 0
    names = [p.name for p in result.segments]
    assert len(names) >= 3 and names[:3] == ["recording.rrd", "recording-2.rrd", "recording-3.rrd"]
    assert sorted(tmp_path.joinpath("run").glob("recording*.rrd")) == sorted(result.segments)
    for path in result.segments:  # each file whole (its footer) and named
        reader = rr.chunk.RrdReader(str(path))
        static = {str(c.entity_path) for c in reader.stream().filter(is_static=True).to_chunks()}
        assert {"/x", "/q", "/n"} <= static, path
    data = read_recording(result.recording)
    assert sorted(data["/x"]) == list(range(3501))
    np.testing.assert_array_equal(
        np.array([data["/x"][k][:4] for k in range(3501)], dtype=np.float32),
        result.trajectory.followers.astype(np.float32),
    )
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["recording_segments"] == [str(p) for p in result.segments]
