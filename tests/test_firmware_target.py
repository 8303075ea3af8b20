"""The board firmware as it is flashed: the core's objects of ``make size`` (Cortex-M4F,
hard-float ABI, soft double from libgcc, newlib, -Os) linked into the frame-script runner
(``firmware_model/c/arm/script.c``) and run in qemu-system-arm's mps2-an386, fed the
differential tests' scenarios; its output must equal the host build's byte for byte (every
frame sent, its format, and x_i, the NMT state, the fault, the step and the receive verdict
after every operation), and the host core is the one the differential tests prove equal to
the Python board. QEMU runs it with ``-icount shift=0`` (one instruction a nanosecond), so the
runner's SysTick counts show the instructions the core spends on each STATE and SYNC it takes
(40 a tick of the 25 MHz SysTick; a real Cortex-M4F needs about as many cycles, more on its
flash wait states and libgcc's soft double). tools/test installs the toolchain and QEMU;
without them this fails, it does not skip."""

import random
import shutil
import subprocess
from pathlib import Path

import pytest

from firmware_model.cboard import SOURCE
from tests.board_scripts import Script, ScriptFile, make, scenario, system

ELF = SOURCE / "build" / "arm" / "script.elf"
HOST = SOURCE / "build" / "script"
#: instructions a SysTick tick stands for under -icount shift=0 (mps2-an386: 25 MHz)
PER_TICK = 40


@pytest.fixture(scope="module")
def built() -> None:
    make("target", "arm-none-eabi-gcc")
    assert shutil.which("qemu-system-arm"), "qemu-system-arm is missing (tools/test installs it)"


def _qemu(script: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["qemu-system-arm", "-M", "mps2-an386", "-cpu", "cortex-m4", "-nographic",
         "-monitor", "none", "-icount", "shift=0", "-semihosting-config",
         f"enable=on,target=native,arg=script,arg={script}", "-kernel", str(ELF)],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip


@pytest.mark.parametrize("seed", range(8))
def test_the_cortex_m4f_binary_runs_as_the_host_core(
    built: None, seed: int, tmp_path: Path
) -> None:
    rng = random.Random(seed)
    n = rng.choice([1, 2, 4, 12, 41, 127])
    x0 = [rng.uniform(50, 150) for _ in range(n)]
    mmc, fd = seed % 2 == 0, seed % 4 < 2  # the MMC plant's sin() and both frame formats
    cfg = system(n, rng.random() < 0.6, rng.choice(["ring", "bidirectional-ring", "star"]),
                 mmc, x0, fd)  # fmt: skip
    module = rng.randint(1, n)
    writer = ScriptFile(cfg, module)
    for _ in scenario(writer, Script(cfg, module, rng), 200):
        pass
    path = tmp_path / "script.txt"
    path.write_text(writer.text())
    host = subprocess.run([str(HOST), str(path)], capture_output=True, text=True, check=False)
    target = _qemu(path)
    assert host.returncode == 0, host.stdout[-2000:]
    assert target.returncode == 0, target.stdout[-2000:] + target.stderr[-2000:]
    assert "\nC " in target.stdout, f"no cost line: {target.stdout[-500:]!r} {target.stderr!r}"
    output, _, costs = target.stdout.rpartition("\nC ")  # the Cortex-M's own last line
    assert output + "\n" == host.stdout
    sent = host.stdout.count("\nS ")
    states = host.stdout.count(f"\nS {0x180 + module:x} {int(fd)} 8 ")
    _, state_n, state_ticks, _, sync_n, sync_ticks = ("C " + costs).split()[1:]
    per_state = int(state_ticks) * PER_TICK / max(int(state_n), 1)
    per_sync = int(sync_ticks) * PER_TICK / max(int(sync_n), 1)
    print(f"seed {seed}: N = {n}, {len(writer.lines)} operations, {sent} frames sent "
          f"({states} STATE), equal on the Cortex-M4F; instructions per frame taken: STATE "
          f"{per_state:.0f} ({state_n}), SYNC {per_sync:.0f} ({sync_n})")  # fmt: skip
    assert sent > 20 and states > 5 and int(sync_n) > 0
    assert 0 < per_sync < 100_000
