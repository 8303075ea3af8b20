"""C code of this project built with the system compiler on first use (the C firmware core,
the simulator's compiled kernel), cached beside its sources by a hash of what went in."""

import hashlib
import os
import subprocess
from pathlib import Path

from thmas_hil.errors import ThmasError

CFLAGS = [
    "-std=c99",
    "-Wall",
    "-Wextra",
    "-Wconversion",
    "-Wshadow",
    "-Werror",
    "-O2",
    "-ffp-contract=off",  # rounding as numpy's: no fused multiply-add
    # GCC 12.2's basic-block vectorizer drops the float32 rounding (double)(float)v of two
    # adjacent doubles that are also stored unrounded (o->a = l->a; o->b = l->b; then
    # o->ha = (double)(float)l->a; o->hb = likewise: ha, hb come out unrounded at -O2): the C
    # leader heard x_L and k_fb unrounded (tests/test_cleader.py caught it)
    "-fno-tree-slp-vectorize",
    "-fPIC",
    "-shared",
]
SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-g"]


def build(
    out: Path, flags: list[str], sources: list[Path], headers: list[Path], cc: str = "gcc"
) -> Path:
    """Compile ``sources`` with ``flags`` into ``out`` (once per content: the file name carries
    a hash of sources, headers and flags; built to a temporary name, then moved in place)."""
    digest = hashlib.sha256(" ".join(flags).encode())
    for src in [*sources, *headers]:
        digest.update(src.read_bytes())
    target = out.with_name(f"{out.stem}-{digest.hexdigest()[:12]}{out.suffix}")
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(f".{os.getpid()}.tmp")
    includes = sorted({f"-I{h.parent}" for h in headers})
    cmd = [cc, *flags, *includes, *map(str, sources), "-o", str(tmp), "-lm"]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    except OSError as e:
        raise ThmasError(f"cannot build {target.name}: {cc}: {e}") from None
    if done.returncode != 0:
        # the first line (what a one-line warning keeps) carries the compiler's first error
        said = done.stderr.strip().splitlines() or [f"{cc} exited with {done.returncode}"]
        first = next((line for line in said if "error" in line), said[0])
        raise ThmasError(f"building {target.name} failed: {first}\n" + "\n".join(said))
    tmp.replace(target)
    return target
