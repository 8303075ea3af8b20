"""The gateway's receive path in C (``gateway.impl: c``, :mod:`thmas_hil.apps.fastpath`)
against the Python reference: two listeners fed the same datagrams (valid steps, lost,
repeated, reordered and stale STATEs, non-operational modules, boot-ups, EMCYs, forged frames on
the gateway's own IDs, corrupted CRCs, lengths and formats, values out of range, datagrams that
are no frame), step after step with losses and rejoins; every result equal: who answered, the
roster, the guard's counts and alive tracking, the counters, the events, the frames sent."""

import math
import random
import select
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.board_scripts import Boards, drained, filled, system
from thmas_hil import config, native
from thmas_hil.apps import fastpath
from thmas_hil.apps.broadcast import Broadcaster
from thmas_hil.apps.fastpath import FastPath
from thmas_hil.apps.listen import Listener
from thmas_hil.apps.roster import Roster
from thmas_hil.apps.sender import BusCounters, Sender
from thmas_hil.assembly import hil_rig
from thmas_hil.config import BusSpec
from thmas_hil.errors import ProtocolError, ThmasError
from thmas_hil.link.messages import Level
from thmas_hil.protocol.codec import Codec, Rejected, RejectReason
from thmas_hil.protocol.frames import (
    GATEWAY_SENDS,
    Frame,
    Gain,
    Heartbeat,
    NmtState,
    Reference,
    State,
    Sync,
)
from thmas_hil.protocol.rx import RxGuard
from thmas_hil.simulation.simulator import simulate
from thmas_hil.system import resolve
from thmas_hil.transport.canbus import kernel_filters
from thmas_hil.transport.pairbus import PairBus, pack, pair

#: the steps of a period (where the gateway reports each reason of rejection again)
M = 10


class DrainedBudget:
    """Lockstep's budget without a clock: a step's datagrams are all queued before it begins,
    and its time is up once the gateway's end of the pair has none left (nor the C path's
    queue of frames read but not taken), or its peer is gone (so how long a wait took on a
    busy host changes nothing)."""

    def __init__(self, bus: PairBus, fast: FastPath | None) -> None:
        self.bus = bus
        self.fast = fast

    @property
    def expired(self) -> bool:
        if self.fast is not None and self.fast.queued:
            return False
        return self.bus.peer_gone or not select.select([self.bus.sock], [], [], 0.0)[0]

    def next_wait(self, cap: float) -> float:
        return 0.0

    def waited(self, asked: float, elapsed: float) -> None:
        pass

    def grace(self, seconds: float) -> None:
        pass


@dataclass
class Side:
    """One gateway's receive path on one end of a socket pair; the other end feeds it."""

    codec: Codec
    n: int
    fast: bool
    events: list[tuple[Level, str, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        mine, self.feed = pair()
        self.bus = PairBus(mine, "gw", can_filters=kernel_filters(self.codec.gateway_ids()))
        self.counters = BusCounters()
        fast = FastPath.on(self.bus, self.codec, self.fast)
        sender = Sender(self.bus, self.codec, 1, self.counters, self.emit,
                        fast.send if fast is not None else None)  # fmt: skip
        topology = resolve(system(self.n, True, "bidirectional-ring", False, [0.0] * self.n))
        self.out = out = Broadcaster(sender, self.n, M, topology.topology, True)
        self.roster = Roster(self.n, M, 3, 2, out, self.emit)
        self.k = 0
        self.guard = RxGuard(self.codec, on_reject=self.rejected)
        own = frozenset(self.codec.ids(*GATEWAY_SENDS))
        self.listener = Listener(
            self.bus, self.guard, own, self.roster, out, self.counters, self.emit,
            rejoin_grace=0.002, stop_on_foreign=False, fast=fast,
            stale_unreported=self.stale_unreported,
        )  # fmt: skip
        assert (self.listener.fast is not None) == self.fast

    def emit(self, level: Level, kind: str, text: str, **data: object) -> None:
        self.events.append((level, kind, text))

    def rejected(self, r: Rejected) -> None:
        """As the gateway reports rejections: the first of each reason, then those at a
        period boundary, and the stale ones counted (Gateway._on_reject)."""
        self.counters.stale_states += r.reason == RejectReason.STALE_STEP
        if self.guard.counts[r.reason] == 1 or self.k % M == 0:
            self.emit(Level.WARNING, "rej", str(r))

    def stale_unreported(self, k: int) -> bool:
        """Gateway.stale_unreported, for :meth:`rejected`."""
        return self.guard.counts[RejectReason.STALE_STEP] > 0 and k % M != 0

    def step(self, k: int, datagrams: list[bytes]) -> set[int]:
        self.k = k
        for d in datagrams:
            self.feed.send(d)
        budget = DrainedBudget(self.bus, self.listener.fast)
        answered = self.listener.collect(k, budget, keepalive=1e9)
        lost, back = self.roster.liveness.update(answered)
        self.roster.report(lost, back)
        for i in back:
            self.guard.forget(State, i)
        return answered

    def sent(self) -> list[bytes]:
        return drained(self.feed)

    def seen(self) -> dict[str, Any]:
        g, r = self.guard, self.roster
        return {
            "x": [None if math.isnan(v) else v for v in r.x],
            "n_prev": r.n_prev.tolist(),
            "answers": r.answers,
            "nmt": dict(r.nmt),
            "faults": dict(r.faults),
            "alive": sorted(r.liveness.alive),
            "counts": dict(g.counts),
            "recent": list(g.recent),
            "accepted": g.accepted,
            "alive_gaps": g.alive_gaps,
            "tracking": g.tracking(State),
            "counters": self.counters.as_dict() | {"malformed": self.bus.malformed},
            "events": list(self.events),
        }

    def close(self) -> None:
        self.bus.shutdown()
        self.feed.close()


@settings(max_examples=40)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.sampled_from([1, 3, 12, 41]),
    fd=st.booleans(),
    steps=st.integers(1, 12),
)
def test_the_c_receive_path_takes_what_the_python_path_takes(
    seed: int, n: int, fd: bool, steps: int
) -> None:
    codec = Codec(n, 0, fd=fd)
    py, c = Side(codec, n, fast=False), Side(codec, n, fast=True)
    boards = Boards(codec, n, random.Random(seed))
    try:
        for k in range(steps):
            datagrams = boards.step(k, sorted(py.roster.liveness.alive))
            assert c.step(k, datagrams) == py.step(k, datagrams), f"k = {k}"
            assert c.seen() == py.seen(), f"k = {k}"
            assert c.sent() == py.sent(), f"k = {k}"
    finally:
        py.close()
        c.close()


def test_the_c_path_takes_the_common_case_itself() -> None:
    """A clean step goes through C alone (none handed back, the first STATE of each module
    too: its alive tracking's first), and the gateway's view is the Python path's."""
    n = 12
    codec = Codec(n, 0)
    py, c = Side(codec, n, fast=False), Side(codec, n, fast=True)
    boards = Boards(codec, n, random.Random(1))
    back = handed_back(c)
    try:
        for k in range(3):
            frames = [pack(boards.state(m, k)) for m in range(1, n + 1)]
            assert c.step(k, frames) == py.step(k, frames) == set(range(1, n + 1))
        assert c.seen() == py.seen()
        assert c.guard.accepted == 3 * n and c.guard.alive_gaps == py.guard.alive_gaps == 0
        assert back == [] and c.guard.version == 0 < py.guard.version
    finally:
        py.close()
        c.close()


def handed_back(side: Side) -> list[int]:
    """The IDs of the frames that ``side``'s Python path takes (those its C hands back), in
    order, as they come."""
    ids: list[int] = []
    take = side.listener.take

    def counted(msg: can.Message, k: int) -> int | None:
        ids.append(msg.arbitration_id)
        return take(msg, k)

    side.listener.take = counted  # type: ignore[method-assign]
    return ids


def test_heartbeats_that_change_nothing_are_taken_in_c() -> None:
    """CiA 301 heartbeats come from every module each heartbeat time: one saying operational
    from a module the roster has operational is taken in C (counted, as the Python path
    counts it), every other one comes back to the Python path, which takes it as it does."""
    n = 4
    codec = Codec(n, 0)
    py, c = Side(codec, n, fast=False), Side(codec, n, fast=True)
    boards = Boards(codec, n, random.Random(2))
    in_python = handed_back(c)

    def beat(m: int, state: NmtState) -> bytes:
        return pack(codec.encode(Heartbeat(module=m, state=state)))

    operational = [beat(m, NmtState.OPERATIONAL) for m in range(1, n + 1)]
    steps = [
        operational,  # (the first of each: the roster's NMT state is new)
        operational,
        [*operational[:1], beat(2, NmtState.PRE_OPERATIONAL), *operational[2:]],
        operational,  # (module 2 operational again: a change)
        operational,
    ]
    try:
        for k, beats in enumerate(steps):
            frames = [pack(boards.state(m, k)) for m in range(1, n + 1)]
            in_python.clear()
            assert c.step(k, beats + frames) == py.step(k, beats + frames) == set(range(1, 5))
            assert c.seen() == py.seen(), f"k = {k}"
            assert c.sent() == py.sent(), f"k = {k}"  # (k = 2: NMT START to module 2)
            first = [0x701, 0x702, 0x703, 0x704]  # (the STATEs after them: taken in C)
            assert in_python == {0: first, 2: [0x702], 3: [0x702]}.get(k, []), f"k = {k}"
        assert c.guard.accepted == 5 * n + 5 * n
        assert c.counters.rx_frames == 10 * n
    finally:
        py.close()
        c.close()


def test_a_state_whose_alive_counter_skips_a_few_is_taken_in_c() -> None:
    """A module whose frames were lost on the way (or whose answer of the step before came
    late, rejected as stale) skips alive counts: the guard takes a gap of up to half the
    counter's range and counts it, so C takes it too; a longer one comes back."""
    n = 4
    codec = Codec(n, 0)
    py, c = Side(codec, n, fast=False), Side(codec, n, fast=True)
    boards = Boards(codec, n, random.Random(4))
    in_python = handed_back(c)
    try:
        for k, jump in enumerate([1, 1, 3, 8, 9, 1]):
            frames = [pack(boards.state(m, k, jump=jump)) for m in range(1, n + 1)]
            in_python.clear()
            assert c.step(k, frames) == py.step(k, frames), f"k = {k}"
            assert c.seen() == py.seen(), f"k = {k}"
            # (k = 4: a gap of 9 is stale, and the next resyncs)
            assert len(in_python) == (n if k in (4, 5) else 0), f"k = {k}"
        assert c.guard.alive_gaps == (2 + 7) * n
    finally:
        py.close()
        c.close()


def test_stale_states_whose_rejection_says_nothing_are_rejected_in_c() -> None:
    """An answer that comes after its step's time (a STATE of the step before) is rejected as
    stale. The first of the run, and every one at a period boundary, is reported: those come
    back to the Python path; the others are rejected in C, counted and kept in the guard's
    history as the Python path keeps them."""
    n = 4
    codec = Codec(n, 0)
    py, c = Side(codec, n, fast=False), Side(codec, n, fast=True)
    boards = Boards(codec, n, random.Random(3))
    in_python = handed_back(c)
    try:
        for k in range(2 * M + 1):
            late = [pack(boards.state(m, k - 1, jump=0)) for m in range(1, n + 1)] if k else []
            frames = late + [pack(boards.state(m, k)) for m in range(1, n + 1)]
            in_python.clear()
            assert c.step(k, frames) == py.step(k, frames) == set(range(1, n + 1))
            assert c.seen() == py.seen(), f"k = {k}"
            stale_in_python = {0: 0, 1: 1, M: n, 2 * M: n}.get(k, 0)
            assert len(in_python) == stale_in_python, f"k = {k}"
        assert c.guard.counts[RejectReason.STALE_STEP] == 2 * M * n
        assert c.counters.stale_states == 2 * M * n
        assert c.listener.fast is not None and c.listener.fast._g.stale_total == 2 * M * n - 9
        assert len(c.events) == 1 + 2 * n  # (the first, and those at the boundaries k = M, 2M)
    finally:
        py.close()
        c.close()


def test_a_closed_pair_goes_back_to_the_python_path() -> None:
    codec = Codec(2, 0)
    side = Side(codec, 2, fast=True)
    side.feed.close()
    budget = DrainedBudget(side.bus, side.listener.fast)
    assert side.listener.collect(0, budget, keepalive=1e9) == set()
    fast = side.listener.fast
    assert fast is not None and fast.closed and side.bus.peer_gone
    side.bus.shutdown()


def test_a_flood_of_well_formed_states_from_one_module_is_taken_as_python_takes_it() -> None:
    """More STATEs of the step than there are modules, each one's alive counter one on (a
    module, or a node sending as it, repeating itself), while another module has not answered:
    the C take stops at its table of answers and is called again (it once wrote past it), and
    takes what the Python path takes."""
    n = 12
    codec = Codec(n, 0)
    py, c = Side(codec, n, fast=False), Side(codec, n, fast=True)
    boards = Boards(codec, n, random.Random(3))
    try:
        first = [pack(boards.state(m, 0)) for m in range(1, n + 1)]
        assert c.step(0, first) == py.step(0, first) == set(range(1, n + 1))
        flood = [pack(boards.state(1, 1)) for _ in range(3 * fastpath.MODULES // 2)]
        for side in (py, c):  # (more than the pair holds at once would block: sent as it takes)
            queued = filled(side.feed, flood)
            assert queued > fastpath.MODULES
        assert c.step(1, []) == py.step(1, []) == {1}
        assert c.seen() == py.seen()
        assert c.roster.answers == n + queued
    finally:
        py.close()
        c.close()


@pytest.mark.parametrize("size", [1, 15, 17, 71, 73])
def test_a_datagram_that_is_no_frame_is_counted_and_dropped(size: int) -> None:
    codec = Codec(2, 0)
    py, c = Side(codec, 2, fast=False), Side(codec, 2, fast=True)
    try:
        for side in (py, c):
            side.feed.send(bytes(size))
        assert c.step(0, []) == py.step(0, []) == set()
        assert c.seen() == py.seen()
        assert c.bus.malformed == 1
    finally:
        py.close()
        c.close()


def test_a_datagram_that_is_no_frame_is_counted_when_the_take_reaches_it() -> None:
    """Behind the step's last answer, a datagram that is no frame is not read by the Python
    path in that step: C, which reads the socket ahead into its queue, counts it when its take
    reaches it too (it counted it on reading, a step early)."""
    codec = Codec(1, 0)
    py, c = Side(codec, 1, fast=False), Side(codec, 1, fast=True)
    boards = Boards(codec, 1, random.Random(4))
    try:
        for k in range(2):
            datagrams = [pack(boards.state(1, k)), bytes(17)]
            assert c.step(k, datagrams) == py.step(k, datagrams) == {1}
            assert c.seen() == py.seen(), f"k = {k}"
            assert c.bus.malformed == k  # (step 1 read step 0's)
    finally:
        py.close()
        c.close()


@pytest.mark.parametrize(
    ("example", "fd", "impl", "firmware"),
    [("mmc", False, "c", "python"), ("pumps", True, "c", "python"),
     ("pumps", False, "python", "python"), ("mmc", False, "c", "c"), ("pumps", True, "c", "c"),
     ("mmc", False, "python", "c")],
)  # fmt: skip
def test_hil_with_the_c_receive_path_equals_the_simulation(
    example: str, fd: bool, impl: str, firmware: str, request: pytest.FixtureRequest
) -> None:
    """Lockstep, the boards in a process of their own (the socket pair; C boards there are
    their own program): the trajectory is the simulation's bit for bit, with the receive path
    in C and with the Python reference."""
    data = request.getfixturevalue(f"{example}_data")
    data["gateway"] = {"impl": impl}
    data["modules"] = {"impl": firmware}
    data["can"] = {"fd": fd}
    cfg = config.parse(data)
    system_ = resolve(cfg, 600)
    sim = simulate(system_, heard="float32")
    with hil_rig(system_, BusSpec("virtual", f"fast-{example}"), boards="process") as rig:
        assert (rig.gateway.listener.fast is not None) == (impl == "c")
        assert rig.boards_pid is not None
        program = Path(f"/proc/{rig.boards_pid}/cmdline").read_bytes()
        assert (b"thmas_board_socketcan" in program) == (firmware == "c")
        got = rig.gateway.run(600)
    np.testing.assert_array_equal(got.x.astype(np.float32), sim.x.astype(np.float32))
    np.testing.assert_array_equal(got.active, sim.active)
    np.testing.assert_array_equal(got.switches(), sim.switches())
    assert rig.gateway.guard.rejected == 0
    assert "module_lost" not in [e.kind for e in rig.gateway.events]


_sent = st.one_of(
    st.builds(Sync, segment=st.integers(0, 4), k=st.integers(0, 4096),
              active_mask=st.integers(0, 2**41)),
    st.builds(Reference, x_l=st.floats(width=64), m=st.integers(0, 256),
              sigma=st.integers(0, 600), alive=st.integers(0, 16)),
    st.builds(Gain, k_fb=st.floats(width=64), n_followers=st.integers(0, 600),
              topology=st.integers(0, 3), quantised=st.booleans(), alive=st.integers(0, 16)),
)  # fmt: skip


@settings(max_examples=300)
@given(frame=_sent, fd=st.booleans(), offset=st.sampled_from([0, 7]))
def test_the_c_senders_put_on_the_wire_what_the_codec_encodes(
    frame: Sync | Reference | Gain, fd: bool, offset: int
) -> None:
    """SYNC, REF and GAIN, valid or with a value outside the DBC (NaN, infinities, one past
    the range), sent by the C path and by the Python path: the same datagram, or the same
    refusal (the Python path's ProtocolError: C sends nothing of a frame the DBC refuses)."""
    py, c = (
        Side(Codec(12, offset, fd=fd), 12, fast=False),
        Side(Codec(12, offset, fd=fd), 12, fast=True),
    )
    encoded: list[Frame] = []
    python_encode = c.codec.encode

    def encode(frame: Frame) -> can.Message:
        encoded.append(frame)
        return python_encode(frame)

    c.codec.encode = encode  # type: ignore[method-assign]
    try:
        outcomes: list[bool | str] = []
        for side in (py, c):
            try:
                outcomes.append(side.out.sender.send(frame))
            except ProtocolError as e:
                outcomes.append(str(e))
        assert outcomes[0] == outcomes[1]
        assert c.sent() == py.sent()
        assert not encoded if outcomes[0] is True else encoded == [frame]  # C took it itself
        assert c.counters.as_dict() == py.counters.as_dict()
    finally:
        py.close()
        c.close()


def test_without_a_c_compiler_the_gateway_says_so_and_runs_the_python_path(
    pumps_data: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_compiler() -> None:
        raise ThmasError("cannot build libthmas_gateway-0.so: gcc: No such file or directory")

    monkeypatch.setattr(fastpath, "library", no_compiler)
    cfg = config.parse(pumps_data)
    with hil_rig(resolve(cfg, 30), BusSpec("virtual", "no-cc"), boards="process") as rig:
        assert rig.gateway.fast is None and rig.gateway.listener.fast is None
        (said,) = [w for w in rig.gateway.warnings if w.startswith("gateway.impl: c")]
        assert "gcc" in said and said.endswith("the Python path takes every frame")
        traj = rig.gateway.run(30)
    assert traj.steps == 30 and rig.gateway.answers > 0
    assert [e.text for e in rig.gateway.events if e.kind == "gateway_impl"] == [said]


def test_a_c_part_that_does_not_compile_says_the_compilers_error_in_its_first_line(
    tmp_path: Path,
) -> None:
    """What the gateway's one-line warning keeps (the message's first line) is the
    compiler's error, not only that the build failed."""
    src = tmp_path / "broken.c"
    src.write_text("int f(void) { return undeclared; }\n")
    with pytest.raises(ThmasError) as e:
        native.build(tmp_path / "libbroken.so", native.CFLAGS, [src], [])
    first = str(e.value).splitlines()[0]
    assert first.startswith("building libbroken-") and "failed: " in first
    assert "error" in first and "undeclared" in first
    assert not list(tmp_path.glob("libbroken*.so"))  # nothing half-built left in place
