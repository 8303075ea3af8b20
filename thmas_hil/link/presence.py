"""What a gateway's liveliness token and its events say of its run, as every app that waits on
gateways tracks it (the supervisor, the recorder): there, gone since when, and whether its run
ended (its ``run_end`` event) or it is only cut off for a while (a link down, the router
restarting)."""

from dataclasses import dataclass

#: the event a gateway sends when its run has ended (after its modules' safe state)
RUN_END = "run_end"


@dataclass
class Presence:
    alive: bool = False
    #: it was alive at some point
    seen: bool = False
    #: its run ended; cleared when it comes alive again (a new run)
    ended: bool = False
    #: when its token went (monotonic s); None while it is there
    gone_since: float | None = None

    def token(self, alive: bool, now: float) -> None:
        """Its liveliness token was declared (``alive``) or went at ``now``."""
        self.alive = alive
        self.seen |= alive
        self.gone_since = None if alive else now
        if alive:
            self.ended = False

    def event(self, kind: str) -> None:
        self.ended |= kind == RUN_END

    def finished(self, now: float, gone_after: float) -> bool:
        """Seen, gone, and its run ended (or it has been gone longer than ``gone_after`` s
        without saying so)."""
        since = self.gone_since
        return (
            self.seen
            and not self.alive
            and (self.ended or (since is not None and now - since > gone_after))
        )
