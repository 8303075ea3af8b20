"""The README and the pages of docs/ say what the product does: their commands parse, their
options and config keys exist, their links resolve, and the Zenoh example client decodes a
gateway's telemetry as the product itself does."""

import argparse
import importlib
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import pydantic

from tests.conftest import ROOT
from tests.zenoh_rig import USERS, gateway_process, wait, write_system
from thmas_hil import config
from thmas_hil.cli.main import build_parser

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: config sections (a key is written ``section.key[.key]`` in the pages)
SECTIONS = tuple(config.Config.model_fields)


def _blocks(text: str) -> list[str]:
    return re.findall(r"```sh\n(.*?)```", text, re.S)


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _parsers() -> dict[str, argparse.ArgumentParser]:
    """Each subcommand's full parser (built as when it is chosen), and the top level's."""
    top = build_parser(["--help"])
    return {n: _subparsers(build_parser([n]))[n] for n in _subparsers(top)} | {"": top}


def test_the_readme_opens_with_the_two_commands_ci_runs() -> None:
    first = _blocks((ROOT / "README.md").read_text())[0].split("\n")
    assert first[:2] == ["./tools/thmas-hil run config/mmc.yaml", "./tools/test"], first
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line[:1] != "#"]
    assert first[0] in ci and first[1] in ci, ci


def test_every_link_of_every_page_resolves() -> None:
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#]+)\)", page.read_text()):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.name}: {target}"
    readme = (ROOT / "README.md").read_text()
    for page in PAGES[1:]:
        assert f"(docs/{page.name})" in readme, f"the README's map lacks {page.name}"


def test_every_command_in_a_code_block_parses() -> None:
    seen = 0
    for page in PAGES:
        for block in _blocks(page.read_text()):
            for line in block.splitlines():
                words = shlex.split(line.split(" #", 1)[0])
                if not words or not words[0].endswith("thmas-hil"):
                    continue
                argv = words[1:]
                try:
                    build_parser(argv).parse_args(argv)
                except SystemExit:
                    raise AssertionError(f"{page.name}: {line}") from None
                seen += 1
    assert seen >= 5


def test_every_option_named_beside_a_subcommand_exists() -> None:
    """``thmas-hil SUB ... --option`` written inline: SUB is a subcommand, and each --option
    written with it is one of its options (or the top level's)."""
    parsers = _parsers()
    options = {
        name: {o for a in p._actions for o in a.option_strings} for name, p in parsers.items()
    }
    checked = 0
    for page in PAGES:
        for inline in re.findall(r"`((?:\./tools/)?thmas-hil [^`]+)`", page.read_text()):
            words = inline.split()[1:]
            sub = next((w for w in words if not w.startswith("-")), "")
            if sub not in parsers:
                continue  # (a placeholder such as COMMAND)
            for opt in re.findall(r"(?<![\w-])(--?[a-z][\w-]*)", inline):
                assert opt in options[sub] | options[""], f"{page.name}: {inline}: {opt}"
                checked += 1
    assert checked >= 20


def _has_key(model: type[pydantic.BaseModel], path: list[str]) -> bool:
    field = model.model_fields.get(path[0])
    if field is None:
        return False
    if len(path) == 1:
        return True
    for kind in (field.annotation, *getattr(field.annotation, "__args__", ())):
        inner = getattr(kind, "__args__", (kind,))
        for k in (kind, *inner):
            if isinstance(k, type) and issubclass(k, pydantic.BaseModel) and _has_key(k, path[1:]):
                return True
    return isinstance(field.annotation, type) and field.annotation is dict


def _is_code(parts: list[str]) -> bool:
    """Whether ``a.b`` names code: an attribute of module ``thmas_hil.a`` or of python-can."""
    for module in (f"thmas_hil.{parts[0]}", parts[0]):
        try:
            if hasattr(importlib.import_module(module), parts[1]):
                return True
        except ImportError:
            continue
    return False


def test_every_config_key_named_exists() -> None:
    pattern = re.compile(rf"`((?:{'|'.join(SECTIONS)})(?:\.[a-z_]+)+)\b(?![.(])")
    checked = 0
    for page in PAGES:
        for key in pattern.findall(page.read_text()):
            parts = key.split(".")
            if parts[-1] in ("py", "yaml", "c", "h", "dbc") or _is_code(parts):
                continue  # a file (system.py) or code (system.arm_config), not a key
            if parts[0] == "zenoh" and len(parts) > 2 and parts[1] == "gateways":
                parts = parts[:2]  # (zenoh.gateways.<name>)
            assert _has_key(config.Config, parts), f"{page.name}: {key}"
            checked += 1
    assert checked >= 30


def test_the_example_client_decodes_the_telemetry(tmp_path: Path) -> None:
    """``docs/examples/zenoh_client.py`` (zenoh and struct only) against a gateway process,
    logged in as the recorder: consecutive steps, N states, x_L as the profile gives it."""
    path = write_system(tmp_path, ["gw0"], steps=10**6)
    cfg = config.load(path)
    sup = subprocess.Popen(
        [sys.executable, "-m", "thmas_hil.cli.main", "supervisor", "--config", str(path)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        with gateway_process(path, "gw0", tmp_path / "gw0.log") as gw:
            wait(lambda: "steps on" in (tmp_path / "gw0.log").read_text(), 300, "the gateway")
            done = subprocess.run(
                [sys.executable, str(ROOT / "docs" / "examples" / "zenoh_client.py"),
                 "--connect", cfg.zenoh.gateways["gw0"], "--system", cfg.system.name,
                 "--user", "recorder", "--password", USERS["recorder"], "--samples", "20"],
                capture_output=True, text=True, timeout=600, check=False,
            )  # fmt: skip
            assert gw.poll() is None
    finally:
        sup.terminate()
        sup.wait(60)
    assert done.returncode == 0, done.stderr
    samples: list[dict[str, Any]] = [json.loads(line) for line in done.stdout.splitlines()]
    assert len(samples) == 20
    ks = [s["k"] for s in samples]
    assert ks == list(range(ks[0], ks[0] + 20))  # every step, in order
    # the profile's references (where in it the client came in depends on the host's load)
    references = {e.x_L for e in cfg.supervisor.profile}
    assert all(len(s["x"]) == cfg.system.N and s["x_L"] in references for s in samples)
    assert all(1 <= len(s["active"]) <= cfg.system.N for s in samples)
