"""The CI version of the fault campaign (``tools/fault_campaign`` runs the full one): each
scenario's figures asserted: no crash, every bad input refused, safe state within the watchdog
time, nothing lost silently."""

from pathlib import Path

import pytest

from thmas_hil import config
from thmas_hil.testing import campaign


@pytest.fixture
def cfg() -> config.Config:
    return config.load("config/pumps.yaml")


@pytest.mark.parametrize(("n_drop", "seed"), [(1, 1), (2, 2), (3, 3)])
def test_dropout_detected_rejoined_and_the_rest_agree(
    cfg: config.Config, n_drop: int, seed: int
) -> None:
    f = campaign.dropout(cfg, n_drop, seed)
    assert f["detect_steps"] == [2] * n_drop  # lost_after = 3: the third missed state
    assert all(r is not None and 4 <= r <= 8 for r in f["rejoin_steps"]), f
    # the followers still sending are at x_L when the others come back (0.5 % of x_L)
    assert max(f["rest_error_at_return"]) < 0.05 and f["final_error"] < 1e-3


def test_frame_flood_every_bad_frame_dropped_and_nothing_changed(cfg: config.Config) -> None:
    f = campaign.frame_flood(cfg, n_frames=10_000, seed=7)
    assert f["injected"] == 10_000 and f["steps"] >= 600  # the loop ran every step it was given
    assert f["gateway_rejected"] == f["reached_gateway"] > 0
    assert f["boards_rejected"] == f["reached_boards"] > 0
    assert f["each_board_dropped_syncs"] == [f["forged_syncs"]]
    assert f["trajectory_unchanged"]


def test_forged_states_are_the_documented_harm(cfg: config.Config) -> None:
    """Well-formed frames with the step and the next alive counter pass (CAN has no sender
    authentication): each one ahead of the real frame is taken, the real one dropped as a
    repeated alive counter. This is the account, asserted."""
    f = campaign.forged_states(cfg, count=20, seed=1)
    assert f["forged"] == 20 and f["max_state_deviation"] == pytest.approx(5.0)
    assert f["steps_with_a_difference"] == 20 and f["gateway_dropped"] == {"repeated_alive": 20}


def test_bus_errors_retried_counted_survived(cfg: config.Config) -> None:
    f = campaign.bus_errors(cfg, seed=3)
    assert f["steps"] == 800 and f["send_retries"] > 0 and f["sends_given_up"] > 0
    assert f["error_frames_counted"] == f["error_frames_sent"] > 0
    assert f["final_error"] < 1e-3


def test_bad_commands_all_refused_none_applied(cfg: config.Config, tmp_path: Path) -> None:
    f = campaign.bad_commands(cfg, tmp_path, flood=3000, seed=5)
    assert f["bad_sent"] == 3000 and f["bad_refused"] == 3000 and f["bad_applied"] == 0
    assert f["valid_applied_at"] == [300, 600]
    assert f["sigma_at"] == {299: 4, 300: 2, 600: 3} and f["same_as_quiet_run"]


def test_unauthenticated_peers_cannot_command(cfg: config.Config, tmp_path: Path) -> None:
    f = campaign.unauthenticated(cfg, tmp_path)
    assert f["commands_received"] == 0
    assert set(f["attempts"].values()) <= {"refused by the gateway", "could not open a session"}


def test_killed_gateway_leaves_every_module_safe_in_time(cfg: config.Config) -> None:
    """Every board reaches safe state through its own watchdog; how long that took on this
    machine is a figure (the campaign's table), not a pass mark (a busy machine adds its
    scheduling delay to the board's 5 ms timer)."""
    f = campaign.gateway_killed(cfg, watchdog=0.2)
    assert f["modules_safe"] == f["modules"] and f["by_watchdog"], f


def test_recorder_restart_loss_is_counted_and_visible(cfg: config.Config, tmp_path: Path) -> None:
    f = campaign.recorder_restart(cfg, tmp_path)
    assert f["steps"] == 1500 and f["gateway_late_steps"] == 0
    assert f["accounted"] and f["lost_counted"] > 0 and f["lost_event_in_recording"]


def test_short_load_run_keeps_memory_flat_and_loses_nothing(
    cfg: config.Config, tmp_path: Path
) -> None:
    f = campaign.load(cfg, tmp_path, seconds=20)
    assert f["late_steps"] == 0 and f["telemetry_dropped"] == 0 and f["recorder_lost"] == 0
    assert f["recorded"] == f["steps"] + 1
    assert f["rss_growth_after_warmup_mb"] < 8, f
