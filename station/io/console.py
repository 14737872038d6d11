"""The terminal seam: event lines, and on a terminal a live one-line status."""

from __future__ import annotations

import sys
from typing import IO, Protocol


class _Problem(Protocol):
    @property
    def axis(self) -> str: ...
    @property
    def horizon(self) -> int: ...


class Console:
    """Event lines, and on a terminal a live one-line status (rewritten in place)."""

    def __init__(self, out: IO[str] | None = None, live: bool | None = None) -> None:
        self.out = out if out is not None else sys.stdout
        self.live = bool(self.out.isatty()) if live is None else live
        self._status_shown = False

    def line(self, text: str) -> None:
        if self._status_shown:
            self.out.write("\r\x1b[K")
            self._status_shown = False
        self.out.write(text + "\n")
        self.out.flush()

    def status(self, text: str) -> None:
        if not self.live:
            return
        self.out.write("\r" + text + "\x1b[K")
        self.out.flush()
        self._status_shown = True

    def synthesizing(self, problem: _Problem) -> None:
        """Told before a law missing from the cache is synthesized (an ``on_synthesize``)."""
        self.line(f"synthesizing the explicit law of axis {problem.axis} "
                  f"(Np = {problem.horizon}); cached for the next runs")  # fmt: skip

    def close(self) -> None:
        if self._status_shown:
            self.out.write("\n")
            self.out.flush()
            self._status_shown = False
