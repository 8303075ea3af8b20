"""The exception tree of thmas-hil: every error the package raises on purpose derives from
:class:`ThmasError`, so callers can catch one base class; each carries what it is about as
typed attributes beside its one-line message.

::

    ThmasError
    +-- ConfigError (source, key)
    |   +-- GainBoundError (bound)
    +-- SchedulerError
    +-- ProtocolError
    +-- FrameError (rejected)
    +-- BusError (bus)
    +-- ZenohError
    +-- WireError
    +-- CommandError (reason, command_id)
"""

from typing import Any


class ThmasError(Exception):
    """Base class of every error raised by thmas-hil."""


class ConfigError(ThmasError):
    """A configuration file is missing, unreadable or does not match the schema.

    ``source`` is the file (or ``<config>``), ``key`` the key path (``a.b[2].c``) when known;
    the message names both and what was expected.
    """

    def __init__(self, message: str, *, source: str | None = None, key: str | None = None):
        super().__init__(message)
        self.source = source
        self.key = key


class GainBoundError(ConfigError):
    """k_fb violates Theorem 1 (eq. 33): 0 < k_fb < 1 / (max_i d_i * w); ``bound`` is that
    upper limit."""

    def __init__(
        self, message: str, *, bound: float, source: str | None = None, key: str | None = None
    ):
        super().__init__(message, source=source, key=key)
        self.bound = bound


class SchedulerError(ThmasError):
    """A scheduler was asked for something it cannot do (e.g. sigma outside 1..N_available)."""


class ProtocolError(ThmasError):
    """A frame could not be encoded from the given values (out of the DBC's range, not finite)."""


class FrameError(ThmasError):
    """A received frame was rejected; ``rejected`` (a :class:`~thmas_hil.protocol.codec.
    Rejected`) says why, with its ID and data."""

    def __init__(self, rejected: Any) -> None:
        super().__init__(str(rejected))
        self.rejected = rejected


class BusError(ThmasError):
    """A bus could not be opened (bad name, missing driver, no such channel); ``bus`` names
    it as given."""

    def __init__(self, message: str, *, bus: str = "") -> None:
        super().__init__(message)
        self.bus = bus


class ZenohError(ThmasError):
    """A Zenoh session could not be configured or opened."""


class WireError(ThmasError):
    """A payload that is not a valid message of the expected kind and schema;
    ``command_id`` is the id of a refused command when it could be read (it gets an ack)."""

    def __init__(self, message: str, command_id: int | None = None) -> None:
        super().__init__(message)
        self.command_id = command_id


class StoppedError(ThmasError):
    """Stopped (Ctrl-C, SIGTERM) while starting, before step 0: nothing ran."""


class HaltError(ThmasError):
    """A run cannot go on: something it waits for failed (the recorder of a lockstep run)."""


class CommandError(ThmasError):
    """A supervisor command that is not applied: ``reason`` says why, ``command_id`` is its id
    when it could be read."""

    def __init__(self, reason: str, command_id: int | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.command_id = command_id
