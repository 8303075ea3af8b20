"""Rerun recorder: every signal of a run, batched with ``send_columns`` so it keeps up with the
gateway's step rate.

Entities (timelines ``k`` step, ``t`` simulated time k T_s and ``wall`` clock):

==================  ============================================================
``/x``              x_1..x_N and x_L (one plot; series named)
``/x_active/x_i``   x_i at the steps follower i is active (markers over ``/x``; no
                    placeholders at the others, so ``rerun rrd compare`` compares them)
``/q``              q_i(k), the active set (0 / 1 per follower)
``/sigma``, ``/m``  sigma(m) and the supervisor period
``/n``              applied input (n_i(k) quantised, u_i(k) continuous), per follower
``/error/max``      max_i |x_i - x_L| over the followers heard; ``/error/rms`` its RMS
``/duty``           time active / steps so far, per follower
``/switches``       switching events so far, per follower
``/bus/<counter>``  frames sent / received, retries, failures, rejected, dropped telemetry
``/recorder/lost``  telemetry steps that never reached the recorder (gaps in k)
``/events``         text log with levels
==================  ============================================================
"""

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from thmas_hil.errors import WireError
from thmas_hil.link.messages import Event, Level, StepTelemetry
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.system import ResolvedSystem
from thmas_hil.transport.files import Output, new_file

APP_ID = "thmas-hil"
#: seconds a live viewer waits for the steps a recorder buffers, at most
LIVE_LATENCY = 1.0
LEVELS = {
    Level.DEBUG: rr.TextLogLevel.DEBUG,
    Level.INFO: rr.TextLogLevel.INFO,
    Level.WARNING: rr.TextLogLevel.WARN,
    Level.ERROR: rr.TextLogLevel.ERROR,
}


def blueprint(n: int, groups: list[str] | None = None) -> rrb.Blueprint:
    """One system: states and reference on top, sigma and error below, the active-set map,
    events. With ``groups`` (the arms of a converter, the cases of a sweep: each logged under
    ``/<group>``): their states side by side, then sigma of every group in one plot (the
    modulation), the currents (``/currents``), the errors, the events."""
    if groups:
        return rrb.Blueprint(
            rrb.Vertical(
                rrb.Horizontal(
                    *(
                        rrb.TimeSeriesView(
                            origin=f"/{g}", contents=[f"/{g}/x"], name=f"{g}: x_i, x_L"
                        )
                        for g in groups
                    )
                ),
                rrb.Horizontal(
                    rrb.TimeSeriesView(
                        origin="/", contents=[f"/{g}/sigma" for g in groups], name="sigma"
                    ),
                    rrb.TimeSeriesView(origin="/currents", name="currents"),
                ),
                rrb.Horizontal(
                    rrb.TimeSeriesView(
                        origin="/",
                        contents=[f"/{g}/error/max" for g in groups],
                        name="consensus error",
                    ),
                    rrb.TextLogView(
                        origin="/", contents=[f"/{g}/events" for g in groups], name="events"
                    ),
                ),
                row_shares=[3, 2, 2],
            ),
            collapse_panels=True,
        )
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/", contents=["/x", "/x_active/**"], name="states x_i, x_L"),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="/", contents=["/sigma"], name="sigma(m)"),
                rrb.TimeSeriesView(origin="/error", name="consensus error"),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="/q", name="active set q_i(k)"),
                rrb.TimeSeriesView(origin="/n", name="applied input"),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="/bus", name="bus and faults"),
                rrb.TextLogView(origin="/events", name="events"),
            ),
            row_shares=[3, 2, 2, 2],
        ),
        collapse_panels=True,
    )


def log_series(
    stream: rr.RecordingStream,
    path: str,
    k: NDArray[np.int_],
    values: NDArray[np.float64],
    Ts: float,
) -> None:
    """One scalar series over the ``k`` and ``t`` timelines (e.g. a current)."""
    stream.send_columns(
        path,
        indexes=[rr.TimeColumn("k", sequence=k), rr.TimeColumn("t", duration=k * Ts)],
        columns=rr.Scalars.columns(scalars=np.ascontiguousarray(values, np.float64)),
    )


class _Block:
    """A batch of steps in arrays made once (each step's telemetry copied into its row): what
    a recorder buffers is fixed by the batch, not a list of objects a step (10,000 steps of
    those held 20 MB)."""

    def __init__(self, rows: int, n: int) -> None:
        self.rows = 0
        self.k = np.empty(rows, np.int64)
        self.wall = np.empty(rows)
        self.x = np.empty((rows, n))
        self.x_leader = np.empty(rows)
        self.active = np.zeros((rows, n), dtype=bool)
        self.n = np.empty((rows, n))
        self.sigma = np.empty(rows, np.int64)
        self.m = np.empty(rows, np.int64)
        #: the counters' names (the first step's) and each step's values in that order
        self.counter_names: tuple[str, ...] = ()
        self.counters = np.empty((rows, 0))


class RerunRecorder:
    """Logs runs of one system to a Rerun recording stream.

    Parameters
    ----------
    stream : rr.RecordingStream
        Where to log (a file sink, a viewer, or both).
    n_modules : int
        N.
    Ts : float
        Sampling time, for the ``t`` timeline.
    batch : int
        Steps buffered per ``send_columns`` call.
    latency : float, optional
        Seconds after which the buffered steps are sent however few (for a live viewer).
    """

    def __init__(
        self,
        stream: rr.RecordingStream,
        n_modules: int,
        Ts: float,
        batch: int = 1000,
        prefix: str = "",
        latency: float | None = None,
    ) -> None:
        self.rec = stream
        self.n = n_modules
        self.Ts = Ts
        self.batch = batch
        self.latency = latency
        #: when the first step now buffered came (monotonic s)
        self._since = 0.0
        self.prefix = prefix
        self.logged = 0
        self.lost = 0
        self.scalars = 0
        #: the last step heard; a run starts at k = 0, so steps before the first one heard
        #: are lost too
        self._last_k = -1
        self._block = _Block(batch, n_modules)
        self._active_count = np.zeros(n_modules)
        self._switches = np.zeros(n_modules)
        self._last_sign: NDArray[np.float64] | None = None
        #: chunks sent so far (a call of ``send_columns`` or ``log``)
        self.chunks = 0
        self.log_static()

    def log_static(self) -> None:
        """The series' names and styles (once per recording file: again in each segment)."""
        names = [f"x_{i}" for i in range(1, self.n + 1)]
        self.rec.log(self.prefix + "/x", rr.SeriesLines(names=[*names, "x_L"]), static=True)
        for name in names:
            self.rec.log(
                f"{self.prefix}/x_active/{name}",
                rr.SeriesPoints(names=[name], marker_sizes=[3.0]),
                static=True,
            )
        for path, symbol in (
            ("/q", "q"),
            ("/n", "n"),
            ("/duty", "duty"),
            ("/switches", "switches"),
        ):
            self.rec.log(
                self.prefix + path,
                rr.SeriesLines(names=[f"{symbol}_{i}" for i in range(1, self.n + 1)]),
                static=True,
            )

    # -- input --------------------------------------------------------------------------------
    def on_telemetry(self, t: StepTelemetry) -> None:
        """Buffer one step (from the gateway's hook or from Zenoh); gaps in k are counted."""
        if t.x.shape != (self.n,):  # (another system's telemetry): dropped, said by the caller
            raise WireError(f"telemetry of {t.x.shape[0]} modules for a recording of {self.n}")
        if t.k > self._last_k + 1:
            gap = t.k - self._last_k - 1
            self.lost += gap
            self.on_event(
                Event(
                    t.k,
                    Level.WARNING,
                    "telemetry_lost",
                    f"{gap} steps of telemetry never reached the recorder "
                    f"(k = {self._last_k + 1}..{t.k - 1})",
                )
            )
        self._last_k = t.k
        b = self._block
        i = b.rows
        if i == 0:
            self._since = time.monotonic()
        b.k[i], b.wall[i], b.x[i], b.x_leader[i] = t.k, t.wall, t.x, t.x_leader
        b.active[i] = False
        b.active[i, [j - 1 for j in t.active]] = True
        b.n[i], b.sigma[i], b.m[i] = t.n_prev, t.sigma, t.m
        if not b.counter_names:  # the gateway's counters, then the recorder's own
            b.counter_names = (*t.counters, "lost_by_recorder")
            b.counters = np.empty((b.k.shape[0], len(b.counter_names)))
        b.counters[i, :-1] = [t.counters.get(name, 0) for name in b.counter_names[:-1]]
        b.counters[i, -1] = self.lost
        b.rows += 1
        if b.rows >= self.batch or (
            self.latency is not None and time.monotonic() - self._since >= self.latency
        ):
            self.flush()

    def on_event(self, e: Event) -> None:
        self.rec.set_time("k", sequence=e.k)
        self.rec.set_time("t", duration=e.k * self.Ts)
        self.rec.log(
            self.prefix + "/events", rr.TextLog(f"{e.kind}: {e.text}", level=LEVELS[e.level])
        )
        self.chunks += 1

    def log_trajectory(self, traj: Trajectory, wall0: float = 0.0) -> None:
        """A whole simulated (or recorded) run at once: the same entities as telemetry."""
        rows = traj.steps + 1
        k = np.arange(rows)
        sigma = np.append(traj.sigma, 0)
        active = np.vstack([traj.active, np.zeros((1, self.n), dtype=bool)])
        self._send(
            k,
            wall=np.full(rows, wall0),
            x=traj.followers,
            x_leader=traj.x_leader,
            active=active,
            sigma=sigma,
            m=k // traj.M,
            counters=None,
        )
        self._send_inputs(k[:-1], traj.u)

    def flush(self) -> None:
        """Send what is buffered."""
        b = self._block
        if not b.rows:
            return
        r = b.rows
        # k, wall and the counters can reach Rerun as they are: copies, for the block's arrays
        # take the next batch (the other columns are converted into new arrays on their way)
        k = b.k[:r].copy()
        self._send(
            k,
            wall=b.wall[:r].copy(),
            x=b.x[:r],
            x_leader=b.x_leader[:r],
            active=b.active[:r],
            sigma=b.sigma[:r],
            m=b.m[:r],
            counters=(b.counter_names, b.counters[:r].copy()),  # (a column can pass as is)
        )
        # the inputs reported with x(k) were applied in step k-1
        keep = k > 0
        self._send_inputs(k[keep] - 1, b.n[:r][keep])
        b.rows = 0

    # -- output -------------------------------------------------------------------------------
    def _index(self, k: NDArray[np.int_], wall: NDArray[np.float64] | None) -> list[rr.TimeColumn]:
        idx = [rr.TimeColumn("k", sequence=k), rr.TimeColumn("t", duration=k * self.Ts)]
        if wall is not None:
            idx.append(rr.TimeColumn("wall", timestamp=wall))
        return idx

    def _series(self, path: str, idx: list[rr.TimeColumn], values: NDArray[np.float64]) -> None:
        rows = values.shape[0]
        width = values.shape[1] if values.ndim == 2 else 1
        cols = rr.Scalars.columns(scalars=np.ascontiguousarray(values, np.float64).ravel())
        self.rec.send_columns(
            path, indexes=idx, columns=cols.partition([width] * rows) if width > 1 else cols
        )
        self.scalars += values.size
        self.chunks += 1

    def _send(
        self,
        k: NDArray[np.int_],
        *,
        wall: NDArray[np.float64],
        x: NDArray[np.float64],
        x_leader: NDArray[np.float64],
        active: NDArray[np.bool_],
        sigma: NDArray[np.int_],
        m: NDArray[np.int_],
        counters: tuple[tuple[str, ...], NDArray[np.float64]] | None,
    ) -> None:
        idx = self._index(k, wall)
        self._series(self.prefix + "/x", idx, np.column_stack([x, x_leader]))
        for i in range(self.n):
            on = active[:, i] & np.isfinite(x[:, i])  # (an active module not heard: no point)
            if on.any():
                at = self._index(k[on], wall[on])
                self._series(f"{self.prefix}/x_active/x_{i + 1}", at, x[on, i])
        self._series(self.prefix + "/q", idx, active.astype(np.float64))
        self._series(self.prefix + "/sigma", idx, sigma.astype(np.float64))
        self._series(self.prefix + "/m", idx, m.astype(np.float64))
        dev = np.abs(x - x_leader[:, None])
        ok = np.isfinite(dev)
        count = ok.sum(axis=1)
        worst = np.where(ok, dev, -np.inf).max(axis=1)
        rms = np.sqrt((np.where(ok, dev, 0.0) ** 2).sum(axis=1) / np.maximum(count, 1))
        heard = count > 0  # (a step nobody answered has no error: no point, not a NaN)
        if heard.any():
            at = idx if heard.all() else self._index(k[heard], wall[heard])
            self._series(self.prefix + "/error/max", at, worst[heard])
            self._series(self.prefix + "/error/rms", at, rms[heard])
        done = self._active_count + np.cumsum(active, axis=0)
        self._series(self.prefix + "/duty", idx, done / (k + 1)[:, None])
        self._active_count = done[-1]
        if counters is not None:
            names, values = counters
            for i, name in enumerate(names):
                self._series(f"{self.prefix}/bus/{name}", idx, values[:, i])
        self.logged += k.shape[0]

    def _send_inputs(self, k: NDArray[np.int_], applied: NDArray[np.float64]) -> None:
        if k.shape[0] == 0:
            return
        idx = self._index(k, None)
        self._series(self.prefix + "/n", idx, applied)
        sign = np.sign(applied)
        prev = sign[:1] if self._last_sign is None else self._last_sign
        changes = np.cumsum(np.diff(np.vstack([prev, sign]), axis=0) != 0, axis=0)
        self._series(self.prefix + "/switches", idx, self._switches + changes)
        self._switches = self._switches + changes[-1]
        self._last_sign = sign[-1:]


def open_stream(
    file: Output | Path | None,
    *,
    connect: str | None = None,
    recording_id: str | None = None,
    n_modules: int = 1,
    groups: list[str] | None = None,
) -> rr.RecordingStream:
    """A recording stream to an .rrd file and/or a viewer at ``connect`` (a gRPC URL), with the
    :func:`blueprint` of one system or of ``groups`` side by side. ``file``: an output made by
    :mod:`thmas_hil.transport.files` (closed here once Rerun has opened it), or a path that is
    replaced (made there the same way)."""
    out = new_file(file, force=True, what="recording") if isinstance(file, Path) else file
    return _stream(out, connect, recording_id, blueprint(n_modules, groups))


def _stream(
    out: Output | None, connect: str | None, recording_id: str | None, bp: rrb.Blueprint
) -> rr.RecordingStream:
    stream = rr.RecordingStream(APP_ID, recording_id=recording_id)
    _sinks(stream, out, connect, bp)
    return stream


def _sinks(
    stream: rr.RecordingStream, out: Output | None, connect: str | None, bp: rrb.Blueprint
) -> None:
    """Point ``stream`` at the file ``out`` (closed here once Rerun has opened it by its
    descriptor) and/or a viewer at ``connect``."""
    sinks: list[rr.FileSink | rr.GrpcSink] = []
    if out is not None:
        sinks.append(rr.FileSink(out.fd_path))
    if connect is not None:
        sinks.append(rr.GrpcSink(connect))
    try:
        stream.set_sinks(*sinks, default_blueprint=bp)
    finally:
        if out is not None:
            out.close()


#: chunks one .rrd file of a long recording holds at most: rerun's file sink keeps an index
#: entry of every chunk (its footer's manifest, a few hundred bytes each) until the file
#: closes, so the recording goes on in the next segment (at 1 kHz, one every two minutes or so:
#: about 3 MB of index at most; measured, bigger chunks instead cost a one-time 16-20 MB)
SEGMENT_CHUNKS = 4096


def segment_path(first: Path, n: int) -> Path:
    """Segment ``n`` of the recording whose first file is ``first``: ``recording.rrd``,
    ``recording-2.rrd``, ``recording-3.rrd``, ... (one recording id: Rerun shows them as one)."""
    return first if n == 1 else first.with_name(f"{first.stem}-{n}{first.suffix}")


def recording_segments(first: Path) -> list[Path]:
    """Every segment of the recording whose first file is ``first``, in order."""
    out = [first]
    while (path := segment_path(first, len(out) + 1)).exists():
        out.append(path)
    return out


@dataclass
class Segments:
    """A long recording's files: once the current one holds ``chunks`` chunks (default
    :data:`SEGMENT_CHUNKS`, read when needed; :meth:`sent` says how many so far), it is closed
    (its footer written, its index freed) and the next segment opened, made by ``make`` as
    the first one was, with the viewer at ``connect`` still attached; ``on_new_file`` then
    logs again what each file needs (the recorders' names and styles). Rerun's .rrd file
    sink keeps an index entry of every chunk until the file closes: a recording as long as
    the converter runs keeps its memory bounded this way."""

    stream: rr.RecordingStream
    first: Path
    make: Callable[[Path], Output]
    connect: str | None
    blueprint: rrb.Blueprint
    chunks: int | None = None
    #: the segments so far
    paths: list[Path] = field(default_factory=list)
    on_new_file: list[Callable[[], None]] = field(default_factory=list)
    #: chunks sent when the current file began
    _start: int = 0

    @classmethod
    def open(
        cls,
        first: Output,
        make: Callable[[Path], Output],
        *,
        connect: str | None = None,
        recording_id: str | None = None,
        n_modules: int = 1,
        groups: list[str] | None = None,
    ) -> "Segments":
        """The stream of :func:`open_stream`, to ``first`` and then its segments."""
        path, bp = first.path, blueprint(n_modules, groups)
        return cls(_stream(first, connect, recording_id, bp), path, make, connect, bp)

    def __post_init__(self) -> None:
        self.paths.append(self.first)

    def sent(self, chunks: int) -> None:
        """``chunks`` were sent to the stream so far: the next file once this one is full."""
        if chunks - self._start < (self.chunks or SEGMENT_CHUNKS):
            return
        path = segment_path(self.first, len(self.paths) + 1)
        _sinks(self.stream, self.make(path), self.connect, self.blueprint)
        self.paths.append(path)
        for log_again in self.on_new_file:
            log_again()
        self._start = chunks


def _temporal_chunks(path: Path) -> Iterator[Any]:
    """The non-static chunks of every segment of a recording, in order."""
    for segment in recording_segments(path):
        stream = rr.chunk.RrdReader(str(segment)).stream()
        yield from stream.filter(content="/**", is_static=False).to_chunks()


def read_recording(path: Path) -> dict[str, dict[int, Any]]:
    """entity path -> {k: value} for every non-static row of a recording, all its segments
    (the first value logged at each k; a one-value list as that value)."""
    out: dict[str, dict[int, Any]] = {}
    for chunk in _temporal_chunks(path):
        batch = chunk.to_record_batch()
        name = next(c for c in batch.schema.names if c.endswith((":scalars", ":text")))
        rows = out.setdefault(str(chunk.entity_path), {})
        ks = batch.column("k").to_pylist()
        for k, v in zip(ks, batch.column(name).to_pylist(), strict=True):
            rows.setdefault(int(k), v if not isinstance(v, list) or len(v) > 1 else v[0])
    return out


def recorded_followers(path: Path, n: int) -> np.ndarray:
    """x_i(k) of the ``n`` followers in a recording (its ``/x`` holds x_L last), as float64,
    one row per step recorded."""
    rows = read_recording(path)["/x"]
    return np.array([rows[k] for k in sorted(rows)], dtype=np.float64).reshape(len(rows), -1)[:, :n]


#: steps of the converter's currents logged at a time
CURRENT_CHUNK = 1 << 20


def log_currents(stream: rr.RecordingStream, systems: dict[str, ResolvedSystem]) -> None:
    """A three-phase converter's currents over the run, from each arm's plant: the arm
    currents ``/currents/i_arm/<arm>`` and each leg's phase current (upper minus lower arm)
    ``/currents/phase/leg<degrees>``. Nothing for a system without arms."""
    arms = {name: s for name, s in systems.items() if s.arm is not None}
    if not arms:
        return
    first = next(iter(arms.values()))
    total, Ts = first.steps + 1, first.config.system.Ts
    for start in range(0, total, CURRENT_CHUNK):  # a chunk at a time: memory O(1) in K
        k = np.arange(start, min(start + CURRENT_CHUNK, total))
        current = {name: s.plant.current(k) for name, s in arms.items()}
        for name, values in current.items():
            log_series(stream, f"/currents/i_arm/{name}", k, values, Ts)
        legs: dict[float, dict[str, np.ndarray]] = {}
        for name, s in arms.items():
            assert s.arm is not None
            legs.setdefault(s.arm.leg, {})[s.arm.side] = current[name]
        for leg, sides in sorted(legs.items()):
            if len(sides) == 2:
                log_series(stream, f"/currents/phase/leg{leg:g}", k,
                           sides["upper"] - sides["lower"], Ts)  # fmt: skip
