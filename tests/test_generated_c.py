"""The C code generated from the DBC for module boards: up to date, and byte-for-byte
compatible with the Python codec (compiled with gcc here)."""

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import ROOT
from tests.strategies import frames
from thmas_hil.protocol.codec import Codec
from thmas_hil.protocol.frames import (
    Frame,
    Gain,
    Heartbeat,
    Nmt,
    Reference,
    SdoRequest,
    SdoResponse,
    State,
)

C_DIR = ROOT / "firmware_model" / "c"


def test_generated_code_is_up_to_date(tmp_path: Path) -> None:
    """The C packing code, the Python enums of the DBC's value tables (the one list of codes:
    C and Python use them as generated) and the frames' formats for C."""
    subprocess.run([str(ROOT / "tools" / "gen_c"), str(tmp_path), str(tmp_path)], check=True)
    generated = {"thmas.c": C_DIR, "thmas.h": C_DIR, "thmas_formats.h": C_DIR,
                 "codes.py": ROOT / "thmas_hil" / "protocol"}  # fmt: skip
    for name, where in generated.items():
        assert (tmp_path / name).read_text() == (where / name).read_text(), (
            f"{where / name} is stale: run tools/gen_c"
        )


@pytest.fixture(scope="module")
def roundtrip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    gcc = shutil.which("gcc")
    assert gcc, "gcc is needed for the generated-C round trip (it is on every CI machine)"
    exe = tmp_path_factory.mktemp("c") / "roundtrip"
    subprocess.run(
        [
            gcc,
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-O2",
            "-I",
            str(C_DIR),
            str(C_DIR / "roundtrip.c"),
            str(C_DIR / "thmas.c"),
            "-o",
            str(exe),
        ],
        check=True,
    )
    return exe


@settings(max_examples=30, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(batch=st.lists(frames(127), min_size=1, max_size=60))
def test_c_decodes_and_reencodes_python_frames_byte_for_byte(
    roundtrip: Path, batch: list[Frame]
) -> None:
    codec = Codec(127)
    msgs = [codec.encode(f) for f in batch]
    stdin = "".join(f"{m.arbitration_id:X} {bytes(m.data).hex()}\n" for m in msgs)
    out = subprocess.run(
        [str(roundtrip)], input=stdin, capture_output=True, text=True, check=True
    ).stdout.splitlines()
    assert len(out) == len(msgs)
    for frame, msg, line in zip(batch, msgs, out, strict=True):
        wire, decoded = line.split(" | ")
        assert wire == f"{msg.arbitration_id:03X} {bytes(msg.data).hex()}"
        fields = dict(kv.split("=") for kv in decoded.split())
        # the C side computes the same E2E CRC (CiA 301's frames have none)
        plain = isinstance(frame, (Nmt, Heartbeat, SdoRequest, SdoResponse))
        assert fields["crc_ok"] == ("-" if plain else "1")
        if isinstance(frame, State):
            assert np.float32(fields["x"]) == np.float32(frame.x)
            assert int(fields["k"]) == frame.k and int(fields["n"]) == frame.n_applied
        elif isinstance(frame, Reference):
            assert np.float32(fields["x_l"]) == np.float32(frame.x_l)
        elif isinstance(frame, Gain):
            assert np.float32(fields["k_fb"]) == np.float32(frame.k_fb)
