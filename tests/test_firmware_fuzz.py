"""Coverage-guided fuzzing of the board core's receive path: libFuzzer (clang) under
AddressSanitizer and UndefinedBehaviorSanitizer, from the seed corpus of real traces kept in
``firmware_model/c/fuzz/corpus`` (``tools/fuzz_corpus`` writes it). A short run here, counted
in inputs, not seconds (the same work on any machine); ``tools/c_check --fuzz S`` runs it for
S seconds. Any sanitizer report, or the target's own checks (a frame of more than 8 bytes or
off the board's IDs, a state outside NMT's), is a crash and fails it."""

import shutil
import subprocess
from pathlib import Path

from firmware_model.cboard import SOURCE
from tests.board_scripts import make

CORPUS = SOURCE / "fuzz" / "corpus"


def test_libfuzzer_finds_nothing_in_the_receive_path(tmp_path: Path) -> None:
    make("fuzz", "clang-14 with libFuzzer")
    seeds = sorted(CORPUS.glob("*.bin"))
    assert len(seeds) >= 8
    corpus = tmp_path / "corpus"
    shutil.copytree(CORPUS, corpus)
    run = subprocess.run(
        [str(SOURCE / "build" / "fuzz"), "-runs=30000", "-seed=1", "-max_len=4096",
         f"-artifact_prefix={tmp_path}/", str(corpus)],
        capture_output=True, text=True, timeout=1200, check=False,
    )  # fmt: skip
    log = run.stderr
    assert run.returncode == 0, log[-3000:]
    inited = next(line for line in log.splitlines() if "INITED" in line)
    done_line = next(line for line in log.splitlines() if "DONE" in line)
    print(f"seeds: {inited.split('cov:')[1].split()[0]} edges; after 30,000 inputs: "
          f"{done_line.split('cov:')[1].split()[0]}")  # fmt: skip
    assert "Done 30000 runs" in log and not list(tmp_path.glob("crash-*"))
    assert int(done_line.split("cov:")[1].split()[0]) > int(inited.split("cov:")[1].split()[0])
