"""Stop a long-running command cleanly on Ctrl-C or SIGTERM."""

import signal
import threading
from types import FrameType


class StopFlag:
    """Set by SIGINT / SIGTERM (or by hand); the loops of the apps poll it."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signal: int | None = None

    def install(self) -> "StopFlag":
        """Take SIGINT and SIGTERM (main thread only)."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signum
        self._event.set()

    def set(self) -> None:
        self._event.set()

    def __bool__(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)
