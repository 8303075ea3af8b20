"""Bad configs are refused with the file, the key path and what was expected."""

from pathlib import Path
from typing import Any

import pytest
import yaml

from thmas_hil import config
from thmas_hil.errors import ConfigError, GainBoundError
from thmas_hil.system import resolve


def refuse(tmp_path: Path, data: Any, *expected: str) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    with pytest.raises(ConfigError) as info:
        config.load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    for part in expected:
        assert part in message, message


def test_missing_key(tmp_path: Path, mmc_data: dict[str, Any]) -> None:
    del mmc_data["control"]["k_fb"]
    refuse(tmp_path, mmc_data, "control.k_fb: missing key")


def test_wrong_type(tmp_path: Path, mmc_data: dict[str, Any]) -> None:
    mmc_data["system"]["N"] = "four"
    refuse(tmp_path, mmc_data, "system.N:", "integer", "'four'")


def test_sigma_above_n(tmp_path: Path, mmc_data: dict[str, Any]) -> None:
    mmc_data["supervisor"]["profile"][2]["sigma"] = 5
    refuse(tmp_path, mmc_data, "supervisor.profile[2].sigma = 5 exceeds N = 4")


def test_sigma_below_one(tmp_path: Path, mmc_data: dict[str, Any]) -> None:
    mmc_data["supervisor"]["profile"][0]["sigma"] = 0
    refuse(tmp_path, mmc_data, "supervisor.profile[0].sigma:", "greater than or equal to 1")


def test_non_finite_number(tmp_path: Path, mmc_data: dict[str, Any]) -> None:
    mmc_data["plant"]["C"] = float("nan")
    refuse(tmp_path, mmc_data, "plant.mmc.C: expected a finite number")


def test_unknown_key(tmp_path: Path, mmc_data: dict[str, Any]) -> None:
    mmc_data["control"]["kfb"] = 0.2
    refuse(tmp_path, mmc_data, "control.kfb: unknown key")


def test_wrong_initial_length(tmp_path: Path, mmc_data: dict[str, Any]) -> None:
    mmc_data["initial"]["x"] = [1.0, 2.0]
    refuse(tmp_path, mmc_data, "initial.x has 2 values; expected N = 4")


def test_not_yaml_and_missing_file(tmp_path: Path) -> None:
    refuse(tmp_path, "system: [unclosed\n", "not valid YAML")
    with pytest.raises(ConfigError, match="cannot read config"):
        config.load(tmp_path / "nope.yaml")


def test_reference_kind_must_match_plant(tmp_path: Path, pumps_data: dict[str, Any]) -> None:
    pumps_data["supervisor"]["profile"][1]["v_C_sum_ref"] = 400.0
    del pumps_data["supervisor"]["profile"][1]["x_L"]
    refuse(tmp_path, pumps_data, "profile[1].v_C_sum_ref is for plant kind mmc")


def test_gain_past_theorem_1_is_refused_with_the_numbers(pumps_data: dict[str, Any]) -> None:
    pumps_data["control"]["k_fb"] = 0.003
    with pytest.raises(GainBoundError) as info:
        resolve(config.parse(pumps_data))
    assert "k_fb = 0.003" in str(info.value)
    assert "1/(2 * 200) = 0.0025" in str(info.value)


def test_gain_past_theorem_1_runs_with_a_loud_warning_when_allowed(
    pumps_data: dict[str, Any],
) -> None:
    pumps_data["control"]["k_fb"] = 0.003
    pumps_data["control"]["allow_unstable_gain"] = True
    warnings = resolve(config.parse(pumps_data)).warnings
    assert any(w.startswith("WARNING: k_fb = 0.003 is outside Theorem 1") for w in warnings)


def test_gain_bound_uses_the_topology_in_use(pumps_data: dict[str, Any]) -> None:
    pumps_data["control"]["k_fb"] = 0.0024
    pumps_data["control"]["topology"] = "bidirectional-ring"
    with pytest.raises(GainBoundError, match=r"max d_i = 3 at sigma = 3"):
        resolve(config.parse(pumps_data))


def test_a_changed_config_is_derived_validated_and_keeps_its_source(tmp_path: Path) -> None:
    """``Config.derive``: sections merged, the whole validated again (a bad value is refused
    naming the file), the source kept (with a note); the original is unchanged."""
    cfg = config.load("config/pumps.yaml")
    out = cfg.derive("test", gateway={"step_timeout": 2.5}, modules={"impl": "c"})
    assert out.gateway.step_timeout == 2.5 and out.modules.impl == "c"
    assert out.gateway.lost_after == cfg.gateway.lost_after  # merged, not replaced
    assert cfg.gateway.step_timeout != 2.5 and out.source == "config/pumps.yaml (test)"
    with pytest.raises(ConfigError, match=r"^config/pumps.yaml: gateway.step_timeout"):
        cfg.derive(gateway={"step_timeout": -1})
