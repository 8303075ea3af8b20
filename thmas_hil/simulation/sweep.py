"""Sweeps: one system run over a grid of schedulers, topologies, sigma and k_fb, each over
seeds of random initial states, with the metrics the paper and an MMC engineer compare
(``thmas-hil compare``). Each run goes through the compiled kernel, which takes its metrics on
the fly and keeps no trajectory (memory per run: O(N) and its consensus error over k, for the
figure); the result exports itself as a table,
CSV and PNG (consensus error over time per case, duty per module per case).
"""

import csv
import io
import itertools
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np

from thmas_hil import config
from thmas_hil.config import Config
from thmas_hil.simulation.simulator import measure, simulate
from thmas_hil.system import resolve

if TYPE_CHECKING:
    from thmas_hil.transport.files import Output

#: (name, unit, what) of each metric, in table order
METRICS = (
    ("settling_s", "s", "settling time to the band (NaN: never)"),
    ("limit_cycle", "x", "max |x_i - x_L| over the final window"),
    ("rms_error", "x", "RMS of x_i - x_L over the final window"),
    ("duty_spread", "", "max - min of the modules' duty"),
    ("switch_rate", "1/s", "switching events per module per second"),
    ("worst_module", "", "module that switched most (the most frequent over the seeds)"),
)


@dataclass(frozen=True)
class Case:
    scheduler: str
    topology: str
    sigma: int | None
    k_fb: float | None

    def path(self) -> str:
        """The label as one entity path part."""
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", self.label())

    def label(self) -> str:
        parts = [self.scheduler, self.topology]
        if self.sigma is not None:
            parts.append(f"sigma={self.sigma}")
        if self.k_fb is not None:
            parts.append(f"k_fb={self.k_fb:g}")
        return " ".join(parts)


def with_case(cfg: Config, case: Case, seed: int) -> Config:
    """``cfg`` for one case and seed: seed 0 is the config's own x(0); seed s > 0 draws each
    x_i(0) uniformly between the config's lowest and highest."""
    data = cfg.model_dump(mode="json")
    data["control"] |= {"scheduler": case.scheduler, "topology": case.topology}
    if case.k_fb is not None:
        data["control"]["k_fb"] = case.k_fb
        for entry in data["supervisor"]["profile"]:
            entry["k_fb"] = None
    if case.sigma is not None:
        for entry in data["supervisor"]["profile"]:
            if entry.get("sigma") is not None:
                entry["sigma"] = min(case.sigma, cfg.system.N)
    if seed:
        x0 = cfg.initial.x
        rng = np.random.default_rng(seed)
        data["initial"]["x"] = [float(v) for v in rng.uniform(min(x0), max(x0), len(x0))]
    return config.parse(data, f"{cfg.source} (case {case}, seed {seed})")


def metrics(
    cfg: Config, tolerance: float | None
) -> tuple[dict[str, float], np.ndarray, np.ndarray]:
    """The metrics of one run (taken on the fly by the kernel: no trajectory is kept), its
    consensus error over k and each module's duty."""
    _, got = measure(resolve(cfg), curves=True, tolerance=tolerance)
    assert got.error is not None
    ts, k = cfg.system.Ts, got.steps
    settle = got.settling_step
    duty = got.duty()
    sw = got.switches
    out = {
        "settling_s": math.nan if settle is None else settle * ts,
        "limit_cycle": got.tail_max_error,
        "rms_error": got.tail_rms,
        "duty_spread": float(duty.max() - duty.min()),
        "switch_rate": float(sw.sum()) / sw.size / (k * ts),
        "worst_module": float(int(np.argmax(sw)) + 1),
    }
    return out, got.error, duty


@dataclass
class SweepResult:
    """Every run's metrics (one row per case and seed), the mean consensus error over k per
    case, and the time step; exports itself."""

    cases: list[Case]
    seeds: int
    Ts: float
    rows: list[dict[str, Any]] = field(default_factory=list)
    error: dict[Case, np.ndarray] = field(default_factory=dict)
    duty: dict[Case, np.ndarray] = field(default_factory=dict)

    def summary(self) -> list[tuple[Case, dict[str, tuple[float, float]]]]:
        """Per case: metric -> (mean, standard deviation) over the seeds (NaN-aware)."""
        out = []
        for case in self.cases:
            runs = [r for r in self.rows if r["case"] == case.label()]
            stats = {}
            for name, _, _ in METRICS:
                values = np.array([r[name] for r in runs], dtype=float)
                finite = values[np.isfinite(values)]
                if name == "worst_module":
                    ids, counts = np.unique(finite, return_counts=True)
                    stats[name] = (float(ids[np.argmax(counts)]), 0.0)
                elif finite.size:
                    stats[name] = (float(finite.mean()), float(finite.std()))
                else:
                    stats[name] = (math.nan, 0.0)
            out.append((case, stats))
        return out

    def table(self) -> str:
        head = ["case"] + [f"{n} [{u}]" if u else n for n, u, _ in METRICS]
        body = []
        for case, stats in self.summary():
            cells = [case.label()]
            for name, _, _ in METRICS:
                mean, std = stats[name]
                cells.append(f"{mean:.0f}" if name == "worst_module" else f"{mean:.4g} ± {std:.2g}")
            body.append(cells)
        widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
        lines = [
            "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in [head, *body]
        ]
        lines.insert(1, "  ".join("-" * w for w in widths))
        return "\n".join(lines) + f"\n(mean ± standard deviation over {self.seeds} seeds)"

    def to_csv(self, file: BinaryIO) -> None:
        """Every run, a row each, to an open file (:mod:`thmas_hil.transport.files`)."""
        text = io.TextIOWrapper(file, encoding="utf-8", newline="")
        writer = csv.DictWriter(text, fieldnames=["case", "seed", *(n for n, _, _ in METRICS)])
        writer.writeheader()
        writer.writerows(self.rows)
        text.flush()
        text.detach()

    def to_rrd(self, cfg: Config, file: "Output | Path") -> None:
        """Each case's run on the config's own x(0) (seed 0), kept whole this once, under
        ``/<case>/`` with the entities of ``thmas-hil run``."""
        from thmas_hil.results.rerun_recorder import RerunRecorder, open_stream  # noqa: PLC0415

        stream = open_stream(file, n_modules=cfg.system.N, groups=[c.path() for c in self.cases])
        try:
            for case in self.cases:
                traj = simulate(resolve(with_case(cfg, case, 0)))
                RerunRecorder(
                    stream, cfg.system.N, cfg.system.Ts, prefix=f"/{case.path()}"
                ).log_trajectory(traj)
        finally:
            stream.disconnect()

    def to_png(self, file: BinaryIO) -> None:
        """The figure (error over time per case, duty per module per case) as PNG."""
        import matplotlib  # noqa: PLC0415 - 0.5 s to import: only where a figure is made

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # noqa: PLC0415

        fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.5))
        for case, err in self.error.items():
            t = np.arange(err.size) * self.Ts
            ax.semilogy(t, np.maximum(err, 1e-12), label=case.label())
        ax.set_xlabel("t [s]")
        ax.set_ylabel("max_i |x_i - x_L| (mean over seeds)")
        ax.legend(fontsize=7)
        width = 0.8 / max(len(self.duty), 1)
        for j, (case, duty) in enumerate(self.duty.items()):
            modules = np.arange(1, duty.size + 1)
            bx.bar(modules + (j - (len(self.duty) - 1) / 2) * width, duty, width,
                   label=case.label())  # fmt: skip
        bx.set_xlabel("module")
        bx.set_ylabel("duty (time active / K, mean over seeds)")
        bx.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(file, format="png", dpi=110)
        plt.close(fig)


def grid(
    schedulers: Sequence[str],
    topologies: Sequence[str],
    sigmas: Sequence[int | None],
    gains: Sequence[float | None],
) -> list[Case]:
    return [Case(*c) for c in itertools.product(schedulers, topologies, sigmas, gains)]


def sweep(
    cfg: Config,
    cases: list[Case],
    seeds: int,
    progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Run every case over ``seeds`` seeds (seed 0 = the config's own initial states)."""
    result = SweepResult(cases, seeds, cfg.system.Ts)
    total, done = len(cases) * seeds, 0
    for case in cases:
        mean: np.ndarray | None = None
        duty: np.ndarray | None = None
        for seed in range(seeds):
            run = with_case(cfg, case, seed)
            values, err, d = metrics(run, cfg.metrics.tolerance)
            result.rows.append({"case": case.label(), "seed": seed, **values})
            mean = err / seeds if mean is None else mean + err / seeds
            duty = d / seeds if duty is None else duty + d / seeds
            done += 1
            if progress is not None:
                progress(done, total)
        assert mean is not None and duty is not None
        result.error[case] = mean
        result.duty[case] = duty
    return result
