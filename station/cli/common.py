"""What every command group of the CLI shares: a progress bar and plain tables."""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence


class Progress:
    """A one-line progress bar on stderr, shown only on a terminal and after 0.5 s."""

    def __init__(self, total: int, label: str) -> None:
        self.total, self.label, self.done = total, label, 0
        self.t0 = time.monotonic()
        self.tty = sys.stderr.isatty()

    def step(self, what: str) -> None:
        self.done += 1
        if self.tty and time.monotonic() - self.t0 > 0.5:
            filled = int(30 * self.done / self.total)
            bar = "#" * filled + "." * (30 - filled)
            sys.stderr.write(f"\r{self.label} [{bar}] {self.done}/{self.total} {what}")
            sys.stderr.flush()

    def close(self) -> None:
        if self.tty and time.monotonic() - self.t0 > 0.5:
            sys.stderr.write("\n")


def print_table(rows: Sequence[dict], columns: Sequence[str]) -> None:
    """A plain aligned table on stdout."""
    cells = [[str(c) for c in columns]] + [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    for row in cells:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)))


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
