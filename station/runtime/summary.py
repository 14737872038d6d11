"""What a run did: the closing summary of ``station up``."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class RunSummary:
    """What a run did; ``text()`` is the closing summary ``station up`` prints."""

    fleet: str
    drone_ids: tuple[str, ...]
    duration_s: float
    ticks: int
    overruns: int
    max_tick_ms: float
    mean_tick_ms: float
    rms_err_m: list[float]
    inside_share: list[float]
    final_modes: list[str]
    faults: list[str]
    dropped: dict[str, int]
    log_path: str | None
    interrupted: bool = False
    notes: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    """Failures of the station itself (a tick, the recording): the run is not ok."""
    hover_thrust: list[float] = field(default_factory=list)
    """Per drone, the hover thrust the estimate found, as a multiple of what its thrust model
    (hover_pwm) gives: 1.1 for a drone 10 % heavier; NaN when never estimated (empty: off)."""

    @property
    def ok(self) -> bool:
        return (
            not self.interrupted
            and not self.errors
            and all(m == "landed" for m in self.final_modes)
            and not any(self.faults)
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "fleet": self.fleet, "duration_s": self.duration_s, "ticks": self.ticks,
            "overruns": self.overruns, "max_tick_ms": self.max_tick_ms,
            "mean_tick_ms": self.mean_tick_ms,
            "drones": {
                d: {"rms_err_cm": None if not np.isfinite(e) else 100.0 * e,
                    "inside_U": None if not np.isfinite(s) else s, "mode": m, "fault": f,
                    "hover_thrust": None if not np.isfinite(h) else h}
                for d, e, s, m, f, h in zip(self.drone_ids, self.rms_err_m, self.inside_share,
                                            self.final_modes, self.faults, self._hover(),
                                            strict=True)
            },
            "dropped": self.dropped, "log": self.log_path, "ok": self.ok,
            "notes": self.notes, "errors": self.errors,
        }  # fmt: skip

    def _hover(self) -> list[float]:
        return self.hover_thrust or [float("nan")] * len(self.drone_ids)

    def text(self) -> str:
        n = len(self.drone_ids)
        lines = [f"station up: fleet {self.fleet}, {n} drone{'s' if n != 1 else ''}, "
                 f"{self.duration_s:.1f} s, {self.ticks} ticks"]  # fmt: skip
        width = max(5, *(len(d) for d in self.drone_ids))
        hover = self._hover()
        col = f" {'hover':>6}" if self.hover_thrust else ""
        lines.append(f"  {'drone':<{width}}  {'mode':<8} {'rms error':>10} {'inside U':>9}{col}"
                     "  fault")  # fmt: skip
        shown = list(range(n)) if n <= 20 else list(range(10))
        for i in shown:
            e, s, h = self.rms_err_m[i], self.inside_share[i], hover[i]
            es = f"{100 * e:7.2f} cm" if np.isfinite(e) else "         -"
            ss = f"{100 * s:8.1f}%" if np.isfinite(s) else "        -"
            hs = (f" x{h:5.3f}" if np.isfinite(h) else f" {'-':>6}") if self.hover_thrust else ""
            lines.append(f"  {self.drone_ids[i]:<{width}}  {self.final_modes[i]:<8} {es:>10} "
                         f"{ss:>9}{hs}  {self.faults[i] or '-'}")  # fmt: skip
        if n > len(shown):
            lines.append(f"  ... {n - len(shown)} more drones")
        if n > 1:
            errs = np.array(self.rms_err_m)
            shares = np.array(self.inside_share)
            fe, fs = errs[np.isfinite(errs)], shares[np.isfinite(shares)]
            lines.append(
                "  fleet: worst rms error "
                + (f"{100 * fe.max():.2f} cm" if fe.size else "-")
                + ", setpoints inside U "
                + (f"{100 * fs.min():.1f}% (worst drone)" if fs.size else "-")
            )
        counts = Counter(self.final_modes)
        lines.append("  final modes: " + ", ".join(f"{m} {c}" for m, c in sorted(counts.items())))
        lines.append(f"  overruns {self.overruns} of {self.ticks} ticks (tick work mean "
                     f"{self.mean_tick_ms:.2f} ms, max {self.max_tick_ms:.2f} ms)")  # fmt: skip
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items()) if v)
        lines.append(f"  malformed or foreign messages dropped: {dropped or 'none'}")
        for note in self.notes:
            lines.append(f"  {note}")
        for error in self.errors:
            lines.append(f"  ERROR: {error}")
        lines.append(f"  log {self.log_path or '(not recorded)'}")
        return "\n".join(lines)
