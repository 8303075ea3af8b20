"""A bus trace checked against the protocol and the paper (``thmas-hil check``).

The trace (any format ``can.LogReader`` reads: ``candump -L`` .log, .asc, .blf, .csv, .trc) is
decoded with the DBC and replayed step by step through the gateway's own schedule (the
scheduler, liveness and decisions of :mod:`thmas_hil.algorithm.leader`, fed with what the
trace says each module answered). Checked, each violation counted by kind with its first
occurrences:

- ``active_set``: a step's SYNC active set is not the scheduler's (losses and rejoins followed);
- ``ref_missing`` / ``gain_missing``: no REF / GAIN before the SYNC of a step k = mM;
- ``state_missing`` / ``state_duplicate`` / ``state_wrong_step``: not exactly one STATE of the
  step from every live module before the next SYNC, or one carrying a step that is none of the
  last few;
- ``state_late``: a module's STATE of step k came, but after the SYNC of a later step (a late
  board, or a replay that stalled): lateness, told apart from a wrong value; the law is
  checked on it all the same, as the step's state;
- ``wrong_input`` / ``wrong_state``: an active board's reported input n_i(k) or state
  x_i(k+1) is not eq. (23)/(30) applied to what it heard and eq. (2) (within float32); an
  inactive board that moved or applied an input;
- ``rejected_frame``: a frame on one of the system's IDs that its checks drop (E2E CRC, length,
  format, range), named with its reason, ID and the step it came in;
- ``ends_early``: fewer steps than the run's K (a cut or killed logger), unless ``partial``.

A trace that cannot be read, or holds no frame, is an error (:class:`TraceError`), not a
verdict.
"""

import math
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import can
import numpy as np

from thmas_hil.algorithm.follower import disagreement, follower_input
from thmas_hil.algorithm.liveness import Liveness
from thmas_hil.algorithm.plant import Plant
from thmas_hil.algorithm.topology import Topology, topology
from thmas_hil.errors import FrameError, ThmasError
from thmas_hil.link.messages import StepTelemetry
from thmas_hil.protocol.codec import Codec, RejectReason
from thmas_hil.protocol.frames import (
    K_MODULO,
    MASK_BITS,
    Frame,
    Gain,
    Reference,
    State,
    Sync,
    active_ids,
    topology_name,
)
from thmas_hil.system import ResolvedSystem

#: first occurrences kept per kind of violation
EXAMPLES = 3
LEADER = 0
#: how many steps back a STATE's step is looked for (beyond: a wrong step)
LATE_WINDOW = 8


@dataclass
class _Step:
    k: int
    t: float
    segments: list[Sync] = field(default_factory=list)
    states: dict[int, list[tuple[float, State]]] = field(default_factory=lambda: defaultdict(list))
    #: the STATEs of this step that came after a later SYNC, and how many steps late
    late: dict[int, list[tuple[State, int]]] = field(default_factory=lambda: defaultdict(list))
    ref: Reference | None = None
    gain: Gain | None = None


@dataclass
class ConformanceReport:
    """What ``check`` found: steps and frames read, violations by kind (with the first ones),
    the answer time of each module (SYNC to its STATE, s)."""

    steps: int = 0
    frames: int = 0
    #: frames on IDs of no frame of this system (another system's, other devices')
    undecodable: int = 0
    #: frames on this system's IDs that its checks dropped
    rejected: int = 0
    violations: Counter[str] = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)
    answer_times: dict[int, list[float]] = field(default_factory=lambda: defaultdict(list))

    @property
    def ok(self) -> bool:
        return not self.violations and self.steps > 0

    def violation(self, kind: str, text: str) -> None:
        self.violations[kind] += 1
        shown = self.examples.setdefault(kind, [])
        if len(shown) < EXAMPLES:
            shown.append(text)

    def __str__(self) -> str:
        lines = [
            f"{self.steps} steps, {self.frames} frames ({self.undecodable} not of this system, "
            f"{self.rejected} rejected); "
            + ("conforms" if self.ok else f"{sum(self.violations.values())} violations")
        ]
        for kind, n in sorted(self.violations.items()):
            lines.append(f"  {kind}: {n}, first: " + "; ".join(self.examples[kind]))
        for module in sorted(self.answer_times):
            t = np.array(self.answer_times[module]) * 1e6
            p50, p99 = np.percentile(t, [50, 99])
            lines.append(
                f"  module {module}: {t.size} answers, SYNC to STATE p50 {p50:.0f} us, "
                f"p99 {p99:.0f} us, max {t.max():.0f} us"
            )
        return "\n".join(lines)


def _steps(frames: Iterable[tuple[float, Frame]], report: ConformanceReport) -> list[_Step]:
    """The trace cut into steps at each SYNC segment 0 (parameters before it belong to it)."""
    steps: list[_Step] = []
    ref: Reference | None = None
    gain: Gain | None = None
    for t, f in frames:
        if isinstance(f, Sync):
            if f.segment == 0:
                steps.append(_Step(f.k, t, ref=ref, gain=gain))
                ref = gain = None
            if steps:
                steps[-1].segments.append(f)
        elif isinstance(f, Reference):
            ref = f
        elif isinstance(f, Gain):
            gain = f
        elif isinstance(f, State) and steps:
            back = _steps_back(steps, f.k)
            if back is None:  # of this step (or of none of the last few: a wrong step)
                steps[-1].states[f.module].append((t, f))
            else:
                steps[-1 - back].late[f.module].append((f, back))
    report.steps = len(steps)
    return steps


def _steps_back(steps: list[_Step], k: int) -> int | None:
    """How many steps back the step of wire step ``k`` is, when it is one of the last
    :data:`LATE_WINDOW` but not the current one."""
    if steps[-1].k == k:
        return None
    return next((j for j in range(1, min(LATE_WINDOW, len(steps))) if steps[-1 - j].k == k), None)


class TraceError(ThmasError):
    """The trace cannot be read, or holds nothing to check."""


def read_trace(path: str, codec: Codec, report: ConformanceReport) -> list[tuple[float, Frame]]:
    """The trace's frames of this system, decoded: the others counted as not of this system,
    those on its IDs that its checks drop counted and named (``rejected_frame``, with the step
    they came in). Raises :class:`TraceError` for a file python-can cannot read, or no frame."""
    out: list[tuple[float, Frame]] = []
    k = -1  # the step in progress: SYNC segments 0 so far
    try:
        for msg in can.LogReader(path):
            if msg.is_error_frame:
                continue
            report.frames += 1
            try:
                frame = codec.decode(msg)
            except FrameError as e:
                if e.rejected.reason == RejectReason.UNKNOWN_ID:
                    report.undecodable += 1
                else:
                    report.rejected += 1
                    report.violation("rejected_frame", f"k = {k}: {e.rejected}")
                continue
            k += isinstance(frame, Sync) and frame.segment == 0
            out.append((msg.timestamp, frame))
    except Exception as e:  # a damaged file: its reader may fail in any way (struct.error, ...)
        raise TraceError(f"{path}: not a readable trace ({type(e).__name__}: {e})") from None
    if report.frames == 0:
        raise TraceError(f"{path}: no CAN frame in it (an empty or cut-off log?)")
    return out


def check(
    system: ResolvedSystem,
    frames: Iterable[tuple[float, Frame]],
    report: ConformanceReport | None = None,
    on_step: Callable[[StepTelemetry], None] | None = None,
    partial: bool = False,
) -> ConformanceReport:
    """Replay ``frames`` (time, decoded frame) against ``system``; into ``report`` (the one
    :func:`read_trace` counted the frames in) when given. ``on_step`` receives each step as the
    gateway's telemetry would have carried it (what the trace shows), e.g. a recorder's. A
    trace of fewer than ``system.steps`` steps fails (``ends_early``) unless ``partial``."""
    report = report if report is not None else ConformanceReport()
    cfg = system.config
    n, M = system.N, system.M
    steps = _steps(frames, report)
    leader = system.leader(float32=True, nan_heard=True)
    gw = cfg.gateway
    liveness = Liveness(list(range(1, n + 1)), gw.lost_after, gw.rejoin_after)
    heard = np.full(n, np.nan)
    n_prev = np.zeros(n, dtype=np.int8)
    plant = system.plant
    x_l: float | None = None
    k_fb: float | None = None
    topo, quantised = system.topology, cfg.control.quantised
    for i, step in enumerate(steps):
        k = i  # the run's step (the wire carries k mod 4096)
        # the last step: x(K)'s read (no one active), or where a partial trace was cut
        final = i == len(steps) - 1 and (partial or not any(s.active_mask for s in step.segments))
        _check_sync(report, step, k, n, M, final)
        if step.ref is not None:
            x_l = step.ref.x_l
        if step.gain is not None:
            k_fb = step.gain.k_fb
            topo = topology(topology_name(step.gain.topology))
            quantised = step.gain.quantised
        got = active_ids(sorted(step.segments, key=lambda s: s.segment))
        decision = system.decisions.get(k // M) if k % M == 0 else None
        planned = leader.step(k, decision, heard)
        want = sorted(int(j) + 1 for j in planned.active)
        if not final and got != want:
            report.violation("active_set", f"k = {k}: SYNC {got}, the scheduler's {want}")
        expected = set(liveness.alive) if not final else set()
        answered = _check_states(report, step, k, expected, heard, n_prev)
        if i + 1 < len(steps) and x_l is not None and k_fb is not None:
            _check_law(report, k, got, step, steps[i + 1], x_l, k_fb, topo, quantised, plant)
        if on_step is not None:
            on_step(_telemetry(k, M, got, x_l, heard, n_prev, answered, liveness.alive, step.t))
        lost, back = liveness.update(answered)
        if lost or back:
            leader.set_available([j - 1 for j in liveness.alive])
    if len(steps) < system.steps and not partial:  # (a whole run: K steps and x(K)'s SYNC)
        report.violation(
            "ends_early",
            f"the trace ends after {len(steps)} of the run's {system.steps} steps (a cut or "
            "killed logger?); check --partial checks what there is",
        )
    return report


def _telemetry(
    k: int,
    M: int,
    active: list[int],
    x_l: float | None,
    heard: np.ndarray,
    n_prev: np.ndarray,
    answered: set[int],
    alive: list[int],
    wall: float,
) -> StepTelemetry:
    """Step k as the gateway's telemetry would have carried it (NaN: no answer)."""
    x = np.full(heard.size, np.nan)
    idx = [j - 1 for j in answered]
    x[idx] = heard[idx]
    x_leader = math.nan if x_l is None else x_l
    return StepTelemetry(
        k, k // M, len(active), x_leader, x, n_prev.copy(), tuple(active), tuple(sorted(alive)),
        wall,
    )  # fmt: skip


def _check_sync(
    report: ConformanceReport, step: _Step, k: int, n: int, M: int, final: bool
) -> None:
    """Step k's SYNC: its step counter, its segments, REF and GAIN before it at k = mM."""
    if step.k != k % K_MODULO:
        report.violation("active_set", f"SYNC #{k} carries k = {step.k}, expected {k}")
    if k % M == 0 and not final:
        if step.ref is None:
            report.violation("ref_missing", f"k = {k}")
        if step.gain is None:
            report.violation("gain_missing", f"k = {k}")
    if len(step.segments) != -(-n // MASK_BITS):
        report.violation("active_set", f"k = {k}: {len(step.segments)} SYNC segments")


def _check_states(
    report: ConformanceReport,
    step: _Step,
    k: int,
    expected: set[int],
    heard: np.ndarray,
    n_prev: np.ndarray,
) -> set[int]:
    """Step k's STATEs: one of the step from each ``expected`` module; what the gateway
    hears of them goes into ``heard`` and ``n_prev``; the modules that answered operational."""
    answered: set[int] = set()
    for module in range(1, heard.size + 1):
        states = step.states.get(module, [])
        ours = [(t, s) for t, s in states if s.k == step.k]
        for _, s in states:
            if s.k != step.k:
                report.violation("state_wrong_step", f"k = {k}: module {module} k = {s.k}")
        if len(ours) > 1:
            report.violation("state_duplicate", f"k = {k}: module {module} x {len(ours)}")
        if ours:
            heard[module - 1] = ours[0][1].x  # as the gateway's _on_state takes it
            n_prev[module - 1] = ours[0][1].n_applied
        if ours and ours[0][1].operational:
            answered.add(module)
            report.answer_times[module].append(ours[0][0] - step.t)
        elif module in expected and step.late.get(module):
            late = step.late[module][0][1]
            report.violation(
                "state_late",
                f"k = {k}: module {module}'s STATE came after the SYNC of step {k + late}",
            )
        elif module in expected:
            report.violation("state_missing", f"k = {k}: module {module}")
    return answered


def _state_of(step: _Step, module: int) -> State | None:
    """Module ``module``'s operational STATE of ``step`` (of its k; on time, else late)."""
    on_time = [s for _, s in step.states.get(module, []) if s.k == step.k]
    late = [s for s, _ in step.late.get(module, [])]
    found = (on_time + late)[:1]
    return found[0] if found and found[0].operational else None


def _ulps(x: float) -> float:
    return float(np.spacing(np.float32(abs(x)))) * 4


def _check_law(
    report: ConformanceReport,
    k: int,
    active: list[int],
    step: _Step,
    after: _Step,
    x_l: float,
    k_fb: float,
    topo: Topology,
    quantised: bool,
    plant: Plant,
) -> None:
    """Each board's STATE of step k+1 against eqs. (2), (23), (30) applied at step k."""
    modules = set(step.states) | set(step.late) | set(after.states) | set(after.late)
    now = {m: s for m in modules if (s := _state_of(step, m)) is not None}
    x_now = {m: s.x for m, s in now.items()}
    x_next = {m: s for m in modules if (s := _state_of(after, m)) is not None}
    for module, nxt in x_next.items():
        if module not in x_now:
            continue
        own = x_now[module]
        if module in active:
            pos = active.index(module)
            ins = topo.heard_by(active, pos, LEADER)
            if any(j != LEADER and j not in x_now for j in ins):
                continue  # a neighbour's state was not on the bus: the board held (bypassed)
            values = [[x_l if j == LEADER else x_now[j]] for j in ins]
            d = float(disagreement(np.array([own]), values)[0])
            applied = float(follower_input(np.array([own]), values, k_fb, quantised)[0])
            ambiguous = abs(d) <= _ulps(own) * len(ins)  # the board's own x is not rounded
            if not ambiguous and nxt.n_applied != int(np.sign(applied)):
                report.violation(
                    "wrong_input",
                    f"k = {k}: module {module} applied {nxt.n_applied}, eq. 23/30 give "
                    f"{int(np.sign(applied))}",
                )
                continue
            expected = float(plant.step(own, applied if not ambiguous else 0.0, k))
            tol = _ulps(expected) + _ulps(own) + (plant.abs_gain(k) if ambiguous else 0.0)
        else:
            if nxt.n_applied != 0:
                report.violation("wrong_input", f"k = {k}: inactive module {module} applied "
                                                f"{nxt.n_applied}")  # fmt: skip
                continue
            expected, tol = own, _ulps(own)
        if not math.isfinite(nxt.x) or abs(nxt.x - expected) > tol:
            report.violation(
                "wrong_state",
                f"k = {k + 1}: module {module} x = {nxt.x:.9g}, eq. 2 gives {expected:.9g}",
            )
