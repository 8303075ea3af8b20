"""Progress on a terminal: one status line on stderr, redrawn in place, that other lines print
above (``say``)."""

import sys
import time


class StatusLine:
    """One line on stderr, redrawn at most every ``every`` s (only when ``enabled``: on a
    terminal); :meth:`say` prints a line of its own above it."""

    def __init__(self, enabled: bool, every: float = 0.2) -> None:
        self.enabled = enabled
        self.every = every
        self._last = 0.0
        self._text = ""

    def due(self) -> bool:
        """Whether a redraw would show now (callers skip building the text otherwise)."""
        return self.enabled and time.perf_counter() - self._last >= self.every

    def show(self, text: str, force: bool = False) -> None:
        if not (force and self.enabled) and not self.due():
            return
        self._last = time.perf_counter()
        self._text = text
        sys.stderr.write(f"\r\033[K{text}")
        sys.stderr.flush()

    def say(self, text: str) -> None:
        """``text`` on a line of its own (stderr), the status line redrawn below it."""
        if self.enabled and self._text:
            sys.stderr.write("\r\033[K")
        print(text, file=sys.stderr, flush=True)
        if self.enabled and self._text:
            sys.stderr.write(self._text)
            sys.stderr.flush()

    def end(self) -> None:
        """Leave the last status on its line."""
        if self.enabled and self._text:
            sys.stderr.write("\n")
            sys.stderr.flush()
            self._text = ""


class ProgressBar(StatusLine):
    """``[#####     ] k/K steps  rate steps/s  extra``."""

    def __init__(self, enabled: bool) -> None:
        super().__init__(enabled)
        self.t0 = time.perf_counter()

    def __call__(self, k: int, total: int, extra: str = "") -> None:
        if not (self.due() or (self.enabled and k >= total)):
            return
        frac = k / total if total else 1.0
        rate = k / max(time.perf_counter() - self.t0, 1e-9)
        self.show(
            f"[{'#' * int(30 * frac):<30}] {k}/{total} steps  {rate:,.0f} steps/s  {extra}",
            force=k >= total,
        )
        if k >= total:
            self.end()
