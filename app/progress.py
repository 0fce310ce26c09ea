"""A dependency-free progress bar on stderr: count, rate and ETA."""

from __future__ import annotations

import sys
import time


class Progress:
    """``Progress("render", total)``; call it with the number done; ``close()`` ends the line."""

    def __init__(self, label: str, total: int, enabled: bool = True) -> None:
        self.label, self.total, self.enabled = label, max(total, 1), enabled
        self.start = time.perf_counter()
        self._last = 0.0
        self._open = False

    def __call__(self, done: int, total: int | None = None) -> None:
        if not self.enabled:
            return
        if total:
            self.total = total
        now = time.perf_counter()
        if done < self.total and now - self._last < 0.1:
            return
        self._last = now
        elapsed = now - self.start
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else 0.0
        width = 24
        filled = int(width * done / self.total)
        bar = "#" * filled + "." * (width - filled)
        sys.stderr.write(f"\r{self.label} [{bar}] {done}/{self.total} {rate:6.1f}/s ETA {eta:4.0f}s")
        self._open = done < self.total
        if not self._open:
            sys.stderr.write("\n")
        sys.stderr.flush()

    def close(self) -> None:
        """End the line where the work stopped short of its total (frames left out, an error)."""
        if self.enabled and self._open:
            sys.stderr.write("\n")
            sys.stderr.flush()
            self._open = False
