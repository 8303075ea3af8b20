"""A one-line progress display on stderr for long runs."""

import sys
import time


class ProgressBar:
    """``[#####     ] k/K steps  rate steps/s  extra``, redrawn at most every 0.2 s."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self._last = 0.0

    def __call__(self, k: int, total: int, extra: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if k < total and now - self._last < 0.2:
            return
        self._last = now
        frac = k / total if total else 1.0
        bar = "#" * int(30 * frac)
        rate = k / max(now - self.t0, 1e-9)
        sys.stderr.write(f"\r[{bar:<30}] {k}/{total} steps  {rate:,.0f} steps/s  {extra}")
        if k >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()
