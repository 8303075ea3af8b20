"""The exception tree of thmas-hil: every error the package raises on purpose derives from
:class:`ThmasError`, so callers can catch one base class."""


class ThmasError(Exception):
    """Base class of every error raised by thmas-hil."""


class ConfigError(ThmasError):
    """A configuration file is missing, unreadable or does not match the schema.

    The message names the file, the key path and what was expected.
    """


class GainBoundError(ConfigError):
    """k_fb violates Theorem 1 (eq. 33): 0 < k_fb < 1 / (max_i d_i * w)."""


class SchedulerError(ThmasError):
    """A scheduler was asked for something it cannot do (e.g. sigma outside 1..N_available)."""


class ProtocolError(ThmasError):
    """A frame could not be encoded from the given values (out of the DBC's range, not finite)."""


class FrameError(ThmasError):
    """A received frame was rejected; ``rejected`` says why, with its ID and data."""

    def __init__(self, rejected: object) -> None:
        super().__init__(str(rejected))
        self.rejected = rejected
