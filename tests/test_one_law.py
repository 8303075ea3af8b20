"""Each paper equation is computed in one function: the places that run the closed loop (the
simulator, the dense reference, the gateway, the boards) call the follower law and the plant
model instead of writing eq. (23)'s sum, eq. (30)'s sign or eq. (2)'s update again."""

import re
from pathlib import Path

from tests.conftest import ROOT

LOOP = [
    *sorted((ROOT / "thmas_hil" / "simulation").glob("*.py")),
    *sorted((ROOT / "thmas_hil" / "apps").glob("*.py")),
    *sorted((ROOT / "firmware_model").glob("*.py")),
]


def _code(path: Path) -> str:
    """The source without comments and docstrings (good enough for these patterns)."""
    text = re.sub(r'"""(.|\n)*?"""', "", path.read_text())
    return "\n".join(line.split("#", 1)[0] for line in text.splitlines())


def test_no_second_sign_sum_or_update() -> None:
    assert LOOP
    for path in LOOP:
        code = _code(path)
        assert "np.sign(" not in code, f"{path}: eq. (30) belongs to algorithm/follower.py"
        assert not re.search(r"\bpull\s*\+?=", code), f"{path}: eq. (23)'s sum is written again"
        assert not re.search(r"x\s*\+\s*\(?\s*\w*\s*\*", code), f"{path}: eq. (2) written again"


def test_the_law_and_the_plant_are_where_the_user_guide_says() -> None:
    readme = (ROOT / "docs" / "user-guide.md").read_text()
    for where in (
        "algorithm/follower.py:disagreement",
        "algorithm/follower.py:quantise",
        "algorithm/plant.py:Plant.step",
        "algorithm/leader.py:leader_reference",
    ):
        assert where in readme, where
        module, _, name = where.partition(":")
        assert f"def {name.split('.')[-1]}(" in (ROOT / "thmas_hil" / module).read_text()
