"""The gateway's real-time step in C (:mod:`thmas_hil.apps.cloop`) against the Python gateway:
two gateways in real time, each on a socket pair, fed the same datagrams step after step (valid
steps, lost, repeated, stale and reordered STATEs, non-operational modules, boot-ups, EMCYs,
forged frames on the gateway's own IDs, corrupted frames; decisions at period boundaries), so
that losses and rejoins come too; every result equal: the frames sent byte for byte, the
trajectory bit for bit, the events and the counters. A step's datagrams are queued before it
begins, and both paths take the frames already received even once the period is over, so how
fast the host is changes nothing but the timing figures."""

import ctypes
import dataclasses
import functools
import math
import os
import random
import signal
import socket
import threading
import time
import warnings
from typing import Any
from unittest import mock

import can
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from tests.board_scripts import Boards, drained, filled
from thmas_hil import config
from thmas_hil.apps.clock import RealTime
from thmas_hil.apps.cloop import RECORDS, CLoop, Handed, Reader, _Record
from thmas_hil.apps.gateway import Gateway
from thmas_hil.cli.stopping import StopFlag
from thmas_hil.errors import HaltError
from thmas_hil.link.messages import StepTelemetry
from thmas_hil.protocol.frames import GATEWAY_SENDS, Heartbeat, NmtState, State
from thmas_hil.results.trajectory import Trajectory
from thmas_hil.system import resolve
from thmas_hil.transport.canbus import kernel_filters
from thmas_hil.transport.pairbus import PairBus, pack, pair

#: timing figures: how late a step began and how long it took is the host's
TIMING = ("overruns", "loop_us", "start_error_us", "late_steps")


def _config(
    n: int, fd: bool, impl: str, seed: int, steps: int, stop: bool = False, ts: float = 2e-3
) -> config.Config:
    rng = np.random.default_rng(seed)
    m = 4
    profile: list[dict[str, Any]] = [{"m": 0, "sigma": int(rng.integers(1, n + 1)), "x_L": 1.0}]
    for period in range(1, steps // m + 1):
        if rng.random() < 0.6:
            profile.append({"m": period, "sigma": int(rng.integers(1, n + 1)),
                            "x_L": float(rng.uniform(-50, 50)),
                            "k_fb": float(rng.uniform(0.01, 0.2))})  # fmt: skip
    return config.parse({
        "system": {"name": "cloop", "N": n, "Ts": ts, "M": m, "steps": steps},
        "plant": {"kind": "integrator", "w": 0.5},
        "control": {"k_fb": 0.1, "quantised": True,
                    "scheduler": str(rng.choice(["paper", "rotating", "sorted"])),
                    "allow_unstable_gain": True},
        "initial": {"x": [0.0] * n},
        "supervisor": {"profile": profile},
        "can": {"fd": fd},
        "gateway": {"mode": "realtime", "impl": impl, "lost_after": 3, "rejoin_after": 2,
                    "on_foreign_frame": "stop" if stop else "count",
                    "realtime": {"priority": None, "lock_memory": False, "gc_in_slack": False}},
    })  # fmt: skip


class Side:
    """One gateway in real time on one end of a socket pair; the other end feeds it."""

    def __init__(self, cfg: config.Config) -> None:
        system = resolve(cfg)
        mine, self.feed = pair()
        self.bus = PairBus(mine, "gw", can_filters=kernel_filters(system.codec.gateway_ids()))
        # (the period is only how long a silent module is waited for here: the check that the
        # host's loop fits in it would make the test depend on how fast the host is)
        with mock.patch("thmas_hil.apps.clock.loop_floor", return_value=0.0):
            self.gw = Gateway(system, self.bus)
        self.gw.start()
        self.gw.clock.enter()

    def step(self, datagrams: list[bytes]) -> str | None:
        """The step, its datagrams queued first; why it halted the run, if it did."""
        for d in datagrams:
            self.feed.send(d)
        try:
            self.gw.step()
        except HaltError as e:  # (as Gateway.run has it: the run ends, the final states read)
            self.gw.halted = str(e)
            return self.gw.halted
        return None

    def finish(self) -> Trajectory | str:
        """The run's trajectory, read with one more SYNC; why it halted instead, if it did (a
        forged frame among the final answers)."""
        try:
            return self.gw.finish()
        except HaltError as e:
            return str(e)
        finally:
            self.gw.clock.leave()

    def sent(self) -> list[bytes]:
        return drained(self.feed)

    def seen(self) -> dict[str, Any]:
        g = self.gw
        return {
            "x": [None if math.isnan(v) else v for v in g.roster.x],
            "alive": g.liveness.alive,
            "answers": g.answers,
            "counts": dict(g.guard.counts),
            "tracking": g.guard.tracking(State),
            "counters": {k: v for k, v in g.counters.as_dict().items() if k not in TIMING},
            "events": [(e.k, e.kind, e.text) for e in g.events if e.kind != "realtime"],
        }

    def close(self) -> None:
        self.bus.shutdown()
        self.feed.close()


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.sampled_from([1, 3, 12, 41]),
    fd=st.booleans(),
    steps=st.integers(1, 14),
    stop=st.booleans(),
)
# (a module back in the step that came back to Python: the telemetry's alive, and the decision
# taken ahead on it, is C's)
@example(seed=542, n=3, fd=False, steps=9, stop=False)
def test_the_c_step_runs_the_python_gateway_s_step(
    seed: int, n: int, fd: bool, steps: int, stop: bool
) -> None:
    py = Side(_config(n, fd, "python", seed, steps, stop))
    c = Side(_config(n, fd, "c", seed, steps, stop))
    assert py.gw.loop is None and isinstance(c.gw.loop, CLoop)
    boards = Boards(c.gw.codec, n, random.Random(seed))
    try:
        for k in range(steps):
            datagrams = boards.step(k, py.gw.liveness.alive)
            halted = py.step(datagrams)
            assert c.step(datagrams) == halted, f"k = {k}"
            assert c.sent() == py.sent(), f"k = {k}"
            assert c.seen() == py.seen(), f"k = {k}"
            if halted:  # (gateway.on_foreign_frame: stop, on a forged frame)
                break
        a, b = c.finish(), py.finish()
        assert c.sent() == py.sent()
        if isinstance(a, str) or isinstance(b, str):
            assert a == b
            return
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.active, b.active)
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.sigma, b.sigma)
    finally:
        py.close()
        c.close()


def test_a_clean_step_is_c_s_alone() -> None:
    """With every module answering in order, and its heartbeat saying operational among its
    answers (CiA 301's, each heartbeat time), each step goes through C with nothing handed
    back (the liveness in C's hands too)."""
    n = 12
    side = Side(_config(n, False, "c", 1, 8))
    boards = Boards(side.gw.codec, n, random.Random(1))
    beats = [pack(side.gw.codec.encode(Heartbeat(m, NmtState.OPERATIONAL)))
             for m in range(1, n + 1)]  # fmt: skip
    try:
        for k in range(8):
            side.step(beats + [pack(boards.state(m, k)) for m in range(1, n + 1)])
        assert side.gw.liveness.alive == list(range(1, n + 1))
        assert side.gw.guard.version == 0  # no STATE was the Python path's, nor any first one
        assert side.gw.answers == 8 * n
        assert side.gw.guard.accepted == 2 * 8 * n and side.gw.counters.rx_frames == 2 * 8 * n
        loop = side.gw.loop
        # (boundaries too; at k = 0 each first heartbeat came back: the module's NMT state is
        # learnt)
        assert loop is not None and (loop.began, loop.whole) == (8, 7)
        assert loop.ended["a frame or error for Python"] == 1
        assert {loop.ended[f"frame 0x{0x700 + m:03X} handed back"] for m in range(1, n + 1)} == {1}
    finally:
        side.finish()
        side.close()


def test_the_hand_off_is_read_in_the_record_s_own_layout() -> None:
    """numpy reads the ring as C writes it: each field at the Structure's offset, one record
    per Structure's size, and no warning on the way (ctypes' PEP 3118 format of a padded
    Structure made numpy guess its layout, and say so, at every C gateway's start)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        side = Side(_config(4, False, "c", 1, 2))
    try:
        loop = side.gw.loop
        assert loop is not None
        dtype = loop.records.dtype
        assert dtype.itemsize == ctypes.sizeof(_Record)
        for name, *_ in _Record._fields_:
            assert dtype.fields[name][1] == getattr(_Record, name).offset, name
        loop._ring.records[3].k, loop._ring.records[3].x[2] = 77, 1.5
        assert (loop.records["k"][3], loop.records["x"][3][2]) == (77, 1.5)
    finally:
        side.finish()
        side.close()


@pytest.mark.parametrize("impl", ["python", "c"])
def test_the_pace_begins_with_the_first_step_in_either_gateway(impl: str) -> None:
    """However long after the gateway was made its run begins, step 0 is on time: the pace
    begins with it (Pacer.wait, pace in C), it is no overrun (before it no step did not
    fit), and step 1 is due a period after it."""
    n = 3
    side = Side(_config(n, False, impl, 1, 4))
    boards = Boards(side.gw.codec, n, random.Random(1))
    try:
        clock = side.gw.clock
        assert isinstance(clock, RealTime)
        time.sleep(0.05)  # (25 periods)
        before = time.perf_counter()
        side.step([pack(boards.state(m, 0)) for m in range(1, n + 1)])
        assert side.gw.loop is None or side.gw.loop.whole == 1  # (in C, with impl c)
        assert clock.overruns == 0 and clock.pacer.k == 1
        assert before <= clock.pacer.t0 <= time.perf_counter()
    finally:
        side.finish()
        side.close()


def test_the_c_step_waits_for_the_answers_as_the_python_step_does() -> None:
    """Until a fifth of the period is left before the next step (RealTime.budget): a module
    that does not answer holds the step that long, no longer (the C step waited to the next
    step's start)."""
    n = 3
    side = Side(_config(n, False, "c", 1, 4))
    boards = Boards(side.gw.codec, n, random.Random(1))
    try:
        side.step([pack(boards.state(m, 0)) for m in range(1, n + 1)])
        side.step([pack(boards.state(m, 1)) for m in (1, 3)])  # (module 2 silent: waited for)
        loop, clock = side.gw.loop, side.gw.clock
        assert loop is not None and isinstance(clock, RealTime) and loop.whole == 2
        c = loop._c
        assert c.k == 2 and c.guard == clock.guard == 0.2 * clock.pacer.period
        assert c.deadline == max(c.t0 + c.k * c.period - c.guard, c.began)
    finally:
        side.finish()
        side.close()


@pytest.mark.parametrize("impl", ["python", "c"])
def test_the_c_step_is_only_real_time_s(impl: str) -> None:
    data = _config(2, False, impl, 0, 4).model_dump()
    data["gateway"]["mode"] = "lockstep"
    side = Side(config.parse(data))
    try:
        assert side.gw.loop is None
    finally:
        side.finish()
        side.close()


def test_a_frame_the_socket_refuses_goes_the_python_sender_s_way() -> None:
    """When the bus stops taking frames (nobody reads the other end), C's send gives the frame
    to the Python path's sender, which retries and fails it with its report, as the Python
    gateway does: the same frames got out, and the same ones failed."""
    n = 3
    sides = []
    for impl in ("python", "c"):
        data = _config(n, False, impl, 2, 40).model_dump()
        data["gateway"]["send_attempts"] = 1
        side = Side(config.parse(data))
        side.bus.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        side.bus.sock.setblocking(False)  # (refusing a frame, as SocketCAN's ENOBUFS does)
        sides.append(side)
    py, c = sides
    boards = Boards(c.gw.codec, n, random.Random(2))
    try:
        for k in range(40):
            datagrams = [pack(boards.state(m, k)) for m in range(1, n + 1)]
            py.step(datagrams)
            c.step(datagrams)
            assert c.seen() == py.seen(), f"k = {k}"
        assert py.gw.counters.tx_failed > 0
        assert c.sent() == py.sent()
    finally:
        for side in sides:
            side.finish()
            side.close()


def test_a_flood_of_well_formed_states_is_accounted_for() -> None:
    """More STATEs of a step than there are modules, each one's alive counter one on, before
    the other modules' answers: C hands what it took to Python before its table of them is
    full, and every STATE taken is counted once. (The step ends when every module answered,
    behind the flood; its period is long, so the host's speed does not decide how much of the
    flood is read before it is over. The Python path takes the same, far more slowly: C's.)"""
    n = 12
    side = Side(_config(n, False, "c", 4, 3, ts=1.0))
    boards = Boards(side.gw.codec, n, random.Random(4))
    try:
        side.step([pack(boards.state(m, 0)) for m in range(1, n + 1)])
        fed = filled(side.feed, [pack(boards.state(1, 1)) for _ in range(400)])
        assert fed > 2 * 128
        side.feed.setblocking(True)
        # (the others' answers, behind the flood: sent as the step reads it)
        answers = [pack(boards.state(m, 1)) for m in range(2, n + 1)]
        feeder = threading.Thread(target=lambda: [side.feed.send(d) for d in answers])
        feeder.start()
        side.step([])
        feeder.join()
        g = side.gw
        assert g.answers == g.guard.accepted == 2 * n + fed - 1
        assert g.liveness.alive == list(range(1, n + 1))
        assert g.loop is not None and g.loop.began == 2
    finally:
        side.finish()
        side.close()


@pytest.mark.parametrize(
    ("seed", "halt_at", "stale"),
    [(5, None, False), (6, None, False), (7, 13, False), (8, None, True)],
)
def test_a_run_in_stretches_equals_the_python_gateway_s_run(
    seed: int, halt_at: int | None, stale: bool
) -> None:
    """A whole run (Gateway.run): the C loop's stretches, up to each period boundary, their
    steps handed off to the reader's thread, against the Python gateway's run, both fed the
    same answers of every module for every step ahead (each step ends at its last answer, so
    none reads another's): the same frames byte for byte, the same trajectory, counters and
    events, and every step's telemetry, in order and equal but for its timing figures. With
    ``halt_at``, a frame on the gateway's own ID in that step's answers halts the run there
    (``on_foreign_frame: stop``), in the middle of a stretch: the steps before it are all
    delivered. With ``stale``, answers of the step before come first in most steps: those whose
    rejection is reported (the first, those at a boundary) come back to Python, the others are
    rejected in C."""
    n, steps = 5, 30
    sides, seen = [], []
    for impl in ("python", "c"):
        system = resolve(_config(n, False, impl, seed, steps, stop=halt_at is not None))
        forged = pack(can.Message(arbitration_id=min(system.codec.ids(*GATEWAY_SENDS)),
                                  data=bytes(8), is_extended_id=False))  # fmt: skip
        mine, feed = pair()
        bus = PairBus(mine, "gw", can_filters=kernel_filters(system.codec.gateway_ids()))
        with mock.patch("thmas_hil.apps.clock.loop_floor", return_value=0.0):
            gw = Gateway(system, bus)
        telemetry: list[dict[str, Any]] = []
        gw.hooks.append(functools.partial(_keep, telemetry))
        boards = Boards(gw.codec, n, random.Random(seed))
        for k in range(steps):
            if k == halt_at:
                feed.send(forged)
            if stale and k % 3 != 2:
                feed.send(pack(boards.state(1 + k % n, k - 1, jump=0)))
            for m in range(1, n + 1):
                feed.send(pack(boards.state(m, k)))
        traj = gw.run(steps)
        assert (gw.halted is not None) == (halt_at is not None) and gw.k == (halt_at or steps)
        sides.append((gw, bus, feed))
        seen.append((traj, telemetry))
    try:
        (py, _, py_feed), (c, _, c_feed) = sides
        assert c.loop is not None and py.loop is None
        # (back to Python for step 0, and with stale answers for the first and each boundary's)
        assert c.loop.whole >= (halt_at or steps) - 1 - stale * (1 + steps // c.M)
        assert c.fast is not None and (c.fast._g.stale_total > 0) == stale
        (a, ta), (b, tb) = seen[1], seen[0]
        # (and the final states, read by finish)
        assert len(ta) == len(tb) == (halt_at or steps) + 1
        assert ta == tb
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.active, b.active)
        np.testing.assert_array_equal(a.sigma, b.sigma)
        drop = {*TIMING, "handoff_dropped"}
        assert {k: v for k, v in c.counters.as_dict().items() if k not in drop} == {
            k: v for k, v in py.counters.as_dict().items() if k not in drop
        }
        assert c.counters.handoff_dropped == 0
        # (in the order of their steps: the reader's thread says the decisions it takes ahead
        # while the loop's goes on)
        assert sorted(
            [(e.k, e.kind, e.text) for e in c.events if e.kind != "realtime"], key=lambda e: e[0]
        ) == [(e.k, e.kind, e.text) for e in py.events if e.kind != "realtime"]
        assert drained(c_feed) == drained(py_feed)
    finally:
        for _, bus, feed in sides:
            bus.shutdown()
            feed.close()


def _keep(out: list[dict[str, Any]], t: StepTelemetry) -> None:
    out.append(_comparable(t))


def _comparable(t: StepTelemetry) -> dict[str, Any]:
    d = dataclasses.asdict(t)
    d["x"] = [None if math.isnan(v) else v for v in t.x]
    d["n_prev"] = t.n_prev.tolist()
    d.pop("wall")
    d["counters"] = {k: v for k, v in t.counters.items() if k not in TIMING}
    return d


def _stepped_then_queued(
    py: Side, c: Side, answers: list[list[bytes]], stepped: int, queued: int
) -> CLoop:
    """The Python gateway steps through every step's ``answers``; the C one through the first
    ``stepped`` (a stretch each), and the answers of the steps up to ``queued`` are queued for
    it, for a stretch of those steps; its loop."""
    for datagrams in answers:
        py.step(datagrams)
    for datagrams in answers[:stepped]:
        c.step(datagrams)
    for datagrams in answers[stepped:queued]:
        for d in datagrams:
            c.feed.send(d)
    assert c.gw.loop is not None
    return c.gw.loop


def test_a_stretch_runs_past_a_boundary_decided_ahead() -> None:
    """In real time a boundary b is decided once step b - ahead is delivered, and offered to
    the C loop: a stretch then goes on past b with it, and stops before the next boundary not
    decided yet. Its steps equal the Python gateway's, which applies the same decision at b:
    the frames byte for byte, the states and events (fails when C pauses at every boundary,
    or applies an offered decision at the wrong step or not at all)."""
    n, steps = 4, 12
    sides = [Side(_config(n, False, impl, 11, steps)) for impl in ("python", "c")]
    py, c = sides
    assert c.gw.ahead == py.gw.ahead == 3 and c.gw.M == 4
    boards = Boards(c.gw.codec, n, random.Random(11))
    answers = [[pack(boards.state(m, k)) for m in range(1, n + 1)] for k in range(steps)]
    try:
        # (the delivery of step 1 decides boundary 4: offered to C)
        loop = _stepped_then_queued(py, c, answers, 2, 8)
        handed: list[Any] = []
        c.gw._steps(steps, handed.append)  # (one stretch: from k = 2 past 4, up to 8)
        # (steps 0 and 1 whole in C, each module's first STATE too; then one stretch)
        assert c.gw.k == 8 and loop.whole == 2 + 6 and loop.stretches == 3
        # why each stretch ended: k = 0 and 1 when their one step was done, then boundary 8
        assert loop.ended == {"paused": 2, "boundary": 1}
        for steps_handed in handed:
            c.gw._deliver(steps_handed)  # (which decides boundary 8)
        for k in range(8, steps):
            c.step(answers[k])
        assert c.sent() == py.sent()
        assert c.seen() == py.seen()
    finally:
        for side in sides:
            side.finish()
            side.close()


@pytest.mark.parametrize("silent", [(2,), (1, 2, 3, 4)])
def test_a_module_lost_and_back_in_a_stretch_is_c_s(silent: tuple[int, ...]) -> None:
    """Modules that went silent are lost (three steps), and once they answer again (two) they
    are back, in the middle of a stretch: C takes both as the Python gateway does (their
    events, nobody to schedule while all are lost, the leader scheduling over the modules
    alive from the next step on, the alive tracking of those back starting again: module 2's
    first STATE then, its counter on by 12, is taken), and the stretch goes on, nothing handed
    back, to the next period boundary, where the roster says them (fails when C comes back for
    them, forgets no counter, keeps the leader's followers as they were, or goes on past the
    boundary with the changes unsaid)."""
    n = 4
    sides = [Side(_config(n, False, impl, 5, 12)) for impl in ("python", "c")]
    py, c = sides
    boards = Boards(c.gw.codec, n, random.Random(5))
    heard = [m for m in range(1, n + 1) if m not in silent]
    answers = [[pack(boards.state(m, k)) for m in heard] for k in range(5)]
    for k in range(5, 8):  # (the silent ones first: the live ones' answers end the step)
        back = [pack(boards.state(m, k, jump=12 if (k, m) == (7, 2) else 1)) for m in silent]
        answers.append(back + [pack(boards.state(m, k)) for m in heard])
    try:
        # (the silent ones waited for, then lost after step 2)
        loop = _stepped_then_queued(py, c, answers, 5, 8)
        loop.offer(8, None)  # (as if decided ahead: C would go on past it but for the change)
        handed: list[Any] = []
        c.gw._steps(12, handed.append)  # (one stretch: from k = 5 to boundary 8)
        for steps_handed in handed:
            c.gw._deliver(steps_handed)
        assert c.gw.k == 8 and loop.whole == 5 + 3
        assert loop.ended == {"paused": 4, "boundary": 2}  # (k = 3 ends at boundary 4)
        changes = [(e.k, e.kind) for e in py.gw.events if e.kind.startswith(("module_", "no_"))]
        nobody = [(3, "no_module_alive")] if len(silent) == n else []
        assert changes == [(2, "module_lost")] * len(silent) + nobody + [
            (6, "module_rejoined")
        ] * len(silent)
        assert c.sent() == py.sent()
        seen, expected = c.seen(), py.seen()  # (the events in the order of their steps: the
        # decisions taken ahead are said as the steps are delivered, the changes after them)
        assert sorted(seen.pop("events"), key=lambda e: e[0]) == expected.pop("events")
        assert seen == expected
        assert c.gw.liveness.alive == [1, 2, 3, 4] and c.gw.leader.available == (0, 1, 2, 3)
        assert not c.gw.guard.counts
    finally:
        for side in sides:
            side.finish()
            side.close()


@pytest.mark.parametrize("how", ["stop", "signal"])
def test_a_run_in_c_comes_back_for_a_stop_or_a_signal(how: str) -> None:
    """A run in C with nothing to come back for (the modules silent, lost at once: each step
    ends at its deadline, in C; one period M, so no boundary to stop at). A stop, or a signal
    whose handler sets it (SIGINT, as the CLI's StopFlag), reaches the loop through the
    reader, which calls it back (CPython runs the handler on the main thread, the loop's,
    only once it is back in Python: the signal's byte on the wake-up pipe says it came).
    Both come once 50 steps are delivered (the reader follows a stretch as it goes); the run
    ends there instead of after its 100,000 steps (100 s), every step delivered."""
    cfg = _config(2, False, "c", 3, 100_000, ts=1e-3)
    # (one period: no boundary after k = 0 that the loop could come back at)
    data = cfg.model_dump()
    data["system"]["M"] = 100_000
    data["supervisor"]["profile"] = data["supervisor"]["profile"][:1]
    data["gateway"]["keep_trajectory"] = False
    system = resolve(config.parse(data))
    mine, feed = pair()
    bus = PairBus(mine, "gw", can_filters=kernel_filters(system.codec.gateway_ids()))
    with mock.patch("thmas_hil.apps.clock.loop_floor", return_value=0.0):
        gw = Gateway(system, bus)
    stop = StopFlag()
    seen: list[int] = []

    def hook(t: StepTelemetry) -> None:
        seen.append(t.k)
        if len(seen) == 50:
            stop.set() if how == "stop" else os.kill(os.getpid(), signal.SIGINT)

    gw.hooks.append(hook)
    old = signal.getsignal(signal.SIGINT)
    stop.install()
    drain = threading.Thread(target=_read_all, args=(feed,), daemon=True)
    try:
        drain.start()
        gw.run(100_000, stop=lambda: bool(stop))
    finally:
        signal.signal(signal.SIGINT, old)
        bus.shutdown()
        feed.close()
    assert stop.signal == (signal.SIGINT if how == "signal" else None)
    assert 50 <= gw.k < 100_000 and gw.halted is None
    assert seen == list(range(gw.k + 1))  # (and the final states, read by finish)
    assert gw.loop is not None and gw.loop.whole > 40


def _read_all(sock: socket.socket) -> None:
    """Read what the gateway sends until the socket is closed (so that no send waits)."""
    try:
        while sock.recv(100):
            pass
    except OSError:
        pass


class _RingOfTwoStretches:
    """A stand-in for CLoop as the hand-off's reader sees it: stretch 1's ten steps, then
    the first five of stretch 2, already handed off before the reader looks."""

    N, M = 4, 10

    def __init__(self) -> None:
        self.records = np.zeros(RECORDS, dtype=np.dtype(_Record))
        self.records["k"][:15] = np.arange(15)
        self.records["stretch"][:15] = [1] * 10 + [2] * 5
        self.head = 15
        self.released = 0

    def release(self, n: int) -> None:
        self.released += n

    def call_back(self) -> None:
        raise AssertionError("the reader failed")


def test_the_reader_delivers_a_stretch_s_steps_alone() -> None:
    """The loop's thread ends a stretch and begins the next before its reader has read the
    first: the reader delivers the ten steps of the stretch it follows, none of the next
    one's, and stops at its end (without the records' stretch it delivered all fifteen, and
    then, told the end at 10, read 2**32 - 5 records)."""
    ring = _RingOfTwoStretches()
    delivered: list[int] = []
    reader = Reader(lambda steps: delivered.extend(t.k for t, *_ in steps))
    counters = dict.fromkeys(
        ("rx_frames", "tx_frames", "stale_states", "rejected", "late_steps", "overruns",
         "loop_us", "start_error_us"), 0,
    )  # fmt: skip
    reader.follow(Handed(ring, 0, 0, counters, 1e-3, stretch=1))  # type: ignore[arg-type]
    reader.ended(10)
    reader.close()
    reader.check()
    assert delivered == list(range(10)) and ring.released == 10
