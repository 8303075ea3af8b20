"""Supervisor commands and their checks: sigma(m), the reference, k_fb and start / stop / safe.

A command is applied at the next boundary k = mM with the core timing (sigma from mM, x_L seen
from mM + 1), or refused with a reason; either way it is acknowledged with the step.
"""

import math
from dataclasses import dataclass

from thmas_hil.algorithm.consensus import check_gain
from thmas_hil.algorithm.leader import Decision
from thmas_hil.algorithm.topology import Topology
from thmas_hil.errors import ThmasError
from thmas_hil.protocol.messages import Command

#: the DBC's range of X_L (REF frame)
REFERENCE_LIMIT = 1e6


class CommandError(ThmasError):
    """A command that is not applied, and why."""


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


def check(cmd: Command, lim: Limits) -> Decision:
    """The decision ``cmd`` amounts to, or :class:`CommandError` saying what is wrong."""
    if cmd.sigma is not None and not 1 <= cmd.sigma <= lim.n_alive:
        raise CommandError(f"sigma = {cmd.sigma} outside 1..N_alive = {lim.n_alive}")
    if cmd.x_leader is not None and cmd.v_c_sum_ref is not None:
        raise CommandError("give x_L or v_C_sum_ref, not both")
    if cmd.v_c_sum_ref is not None and not lim.mmc:
        raise CommandError("v_C_sum_ref is for an MMC system; give x_L")
    x_leader = cmd.x_leader
    if cmd.v_c_sum_ref is not None:
        x_leader = cmd.v_c_sum_ref / lim.n_modules
    if x_leader is not None and not (math.isfinite(x_leader) and abs(x_leader) <= REFERENCE_LIMIT):
        raise CommandError(
            f"reference x_L = {x_leader!r} is not a finite number within +-{REFERENCE_LIMIT:g}"
        )
    if cmd.k_fb is not None and not (math.isfinite(cmd.k_fb) and cmd.k_fb > 0):
        raise CommandError(f"k_fb = {cmd.k_fb!r} must be a finite number > 0")
    k_fb = cmd.k_fb if cmd.k_fb is not None else lim.k_fb
    sigma = cmd.sigma if cmd.sigma is not None else min(lim.sigma, lim.n_alive)
    gain = check_gain(k_fb, lim.w_max, lim.topology, [sigma])
    if not gain.holds:
        raise CommandError(gain.message())
    return Decision(sigma=cmd.sigma, x_leader=x_leader, k_fb=cmd.k_fb)


def profile_commands(decisions: dict[int, Decision]) -> dict[int, Command]:
    """The config's supervisor profile as commands, by period m (m = 0 is the initial one)."""
    return {
        m: Command(sigma=d.sigma, x_leader=d.x_leader, k_fb=d.k_fb, id=m)
        for m, d in decisions.items()
        if m > 0
    }
