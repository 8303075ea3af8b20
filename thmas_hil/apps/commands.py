"""Supervisor commands at the gateway: sigma(m), the reference, k_fb and start / stop / safe.

A command is queued until the boundary k = mM it is for, checked there with the core timing
(sigma from mM, x_L seen from mM + 1) and applied whole or refused whole with a reason; either
way it is acknowledged with the step (through the gateway's events).
"""

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

from thmas_hil.algorithm.consensus import check_gain
from thmas_hil.algorithm.leader import Decision, leader_reference
from thmas_hil.algorithm.topology import Topology
from thmas_hil.errors import CommandError
from thmas_hil.link.messages import Command, Level
from thmas_hil.protocol.frames import gain_refusal

#: the DBC's range of X_L (REF frame)
REFERENCE_LIMIT = 1e6


@dataclass(frozen=True)
class Limits:
    """What a command is checked against at the boundary it would take effect."""

    n_modules: int
    n_alive: int
    sigma: int
    k_fb: float
    w_max: float
    topology: Topology
    mmc: bool
    #: control.allow_unstable_gain: a gain past Theorem 1 is applied with a warning
    allow_unstable_gain: bool = False


@dataclass(frozen=True)
class Checked:
    """A command that passed: the decision it amounts to, and a warning to give (if any)."""

    decision: Decision
    warning: str | None = None


def check(cmd: Command, lim: Limits) -> Checked:
    """The decision ``cmd`` amounts to, or :class:`CommandError` saying what is wrong."""
    if cmd.sigma is not None and not 1 <= cmd.sigma <= lim.n_alive:
        raise CommandError(f"sigma = {cmd.sigma} outside 1..N_alive = {lim.n_alive}", cmd.id)
    if cmd.x_leader is not None and cmd.v_c_sum_ref is not None:
        raise CommandError("give x_L or v_C_sum_ref, not both", cmd.id)
    if cmd.v_c_sum_ref is not None and not lim.mmc:
        raise CommandError("v_C_sum_ref is for an MMC system; give x_L", cmd.id)
    x_leader = cmd.x_leader
    if cmd.v_c_sum_ref is not None:
        x_leader = leader_reference(cmd.v_c_sum_ref, lim.n_modules)
    if x_leader is not None and not (math.isfinite(x_leader) and abs(x_leader) <= REFERENCE_LIMIT):
        raise CommandError(
            f"reference x_L = {x_leader!r} is not a finite number within +-{REFERENCE_LIMIT:g}",
            cmd.id,
        )
    if cmd.k_fb is not None and not (math.isfinite(cmd.k_fb) and cmd.k_fb > 0):
        raise CommandError(f"k_fb = {cmd.k_fb!r} must be a finite number > 0", cmd.id)
    if cmd.k_fb is not None and (why := gain_refusal(cmd.k_fb)) is not None:
        raise CommandError(why, cmd.id)
    k_fb = cmd.k_fb if cmd.k_fb is not None else lim.k_fb
    sigma = cmd.sigma if cmd.sigma is not None else min(lim.sigma, lim.n_alive)
    gain = check_gain(k_fb, lim.w_max, lim.topology, [max(sigma, 1)])
    warning = None
    if not gain.holds:
        if not lim.allow_unstable_gain:
            raise CommandError(gain.message(), cmd.id)
        warning = f"WARNING: {gain.message()} (allowed by control.allow_unstable_gain)"
    return Checked(Decision(sigma=cmd.sigma, x_leader=x_leader, k_fb=cmd.k_fb), warning)


def profile_commands(decisions: dict[int, Decision]) -> dict[int, Command]:
    """The config's supervisor profile as commands, by period m (m = 0 is the initial one)."""
    return {
        m: Command(sigma=d.sigma, x_leader=d.x_leader, k_fb=d.k_fb, id=m, m=m)
        for m, d in decisions.items()
        if m > 0
    }


class CommandSource(Protocol):
    """Where the higher layer's commands come from (YAML profile, Zenoh supervisor)."""

    def take(self, m: int) -> list[Command]:
        """Commands that arrived since the last boundary, oldest first."""

    def silent_for(self) -> float | None:
        """How long (s) whoever sends the commands (the supervisor) has been gone; ``None``
        while it is there, before it ever was, or for a source that cannot go away."""


class ProfileSource:
    """The config's ``supervisor.profile``, one command per listed period."""

    def __init__(self, decisions: dict[int, Decision]) -> None:
        self._by_m = profile_commands(decisions)

    def take(self, m: int) -> list[Command]:
        cmd = self._by_m.get(m)
        return [cmd] if cmd is not None else []

    def silent_for(self) -> float | None:
        return None  # the config is always there


Emit = Callable[..., None]

#: a command may be queued for at most this many periods ahead
HORIZON = 100_000
#: commands waiting for a later boundary, at most; more are refused
MAX_PENDING = 1024


class CommandDesk:
    """Queues the source's commands until their boundary and checks them there, in order.

    :meth:`boundary` returns the merged decision of the commands applied and the actions
    (start / stop / safe) for the gateway to carry out; every command gets one
    ``command_applied`` or ``command_refused`` event (its ack).
    """

    def __init__(self, source: CommandSource) -> None:
        self.source = source
        self._queued: list[Command] = []

    def boundary(
        self, k: int, m: int, lim: Limits, emit: Emit
    ) -> tuple[Decision | None, list[Command]]:
        """The commands for boundary k = mM (those of the source's that are due, and those
        queued for m), checked against ``lim``; each acknowledged through ``emit``."""
        due: list[Command] = []

        def refuse(cmd: Command, why: str) -> None:
            emit(Level.WARNING, "command_refused", why, id=cmd.id, source=cmd.source)

        for cmd in self.source.take(m):
            if cmd.m is None or cmd.m == m:
                due.append(cmd)
            elif cmd.m < m:
                refuse(cmd, f"command {cmd.id} is for period m = {cmd.m}, already past")
            elif cmd.m > m + HORIZON:
                refuse(cmd, f"command {cmd.id} is for m = {cmd.m}, beyond m + {HORIZON} periods")
            elif len(self._queued) >= MAX_PENDING:
                refuse(cmd, f"command {cmd.id}: {MAX_PENDING} commands already wait")
            else:
                self._queued.append(cmd)
        later = [c for c in self._queued if c.m is not None and c.m > m]
        due = [c for c in self._queued if c.m is not None and c.m <= m] + due
        self._queued = later
        if not due:
            return None, []
        sigma, k_fb = lim.sigma, lim.k_fb
        decision: Decision | None = None
        actions: list[Command] = []
        for cmd in due:
            if cmd.action is not None:
                if (cmd.sigma, cmd.x_leader, cmd.v_c_sum_ref, cmd.k_fb) != (None,) * 4:
                    refuse(
                        cmd,
                        f"command {cmd.id}: an action ({cmd.action.value}) carries no sigma, "
                        "x_L, v_C_sum_ref or k_fb; send them as a command of their own",
                    )
                    continue
                actions.append(cmd)
                continue
            try:
                ok = check(cmd, replace(lim, sigma=sigma, k_fb=k_fb))
            except CommandError as e:
                refuse(cmd, str(e))
                continue
            d = ok.decision
            decision = d if decision is None else decision.then(d)
            sigma = d.sigma if d.sigma is not None else sigma
            k_fb = d.k_fb if d.k_fb is not None else k_fb
            if ok.warning is not None:
                emit(Level.WARNING, "unstable_gain", ok.warning, id=cmd.id)
            emit(
                Level.INFO,
                "command_applied",
                f"command {cmd.id} from {cmd.source} applied at k = {k}",
                id=cmd.id,
                k=k,
                source=cmd.source,
            )
        return decision, actions
