"""Figures of a run and of explicit laws, as PNG files (matplotlib, no display needed).

    plot_run(load_log("run.mcap"), "run.png")   # positions vs references, inputs vs limits
    plot_regions(laws, "regions.png")           # the critical regions of each axis

Drawn with matplotlib's object API on an Agg canvas (``matplotlib.figure.Figure``): no pyplot
state and no backend switch, so it is safe to call from any thread or a test.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from station.analysis.logs import RunLog
from station.analysis.summary import limits_of, separation_series

Array = npt.NDArray[np.float64]

AXES = ("x", "y", "z")


def _colour(i: int) -> Any:
    import matplotlib

    return matplotlib.colormaps["tab10"](i % 10)


def _save(fig: Figure, path: str | os.PathLike[str], dpi: int) -> str:
    out = os.fspath(path)
    FigureCanvasAgg(fig)
    fig.savefig(out, dpi=dpi, format="png")
    return out


def plot_run(
    log: RunLog,
    path: str | os.PathLike[str],
    drones: Sequence[str] | None = None,
    dpi: int = 120,
    separation: bool = True,
) -> str:
    """Positions against references per axis, and thrust, roll, pitch against their limits.

    Stacked panels sharing the time axis (s from the first message): x, y, z (m), one
    colour per drone, the measured position solid and the reference dashed; then thrust
    (m/s^2) with 0 and Tmax, roll and pitch (deg) with +-eps_max, as dashed black lines;
    with ``separation`` (and two drones or more), the normalized distance of the
    ``SEPARATION_PAIRS`` closest pairs, with the ellipsoid (1) as a red line.

    Returns the path written.
    """
    names = list(drones) if drones is not None else list(log.drones)
    lim = limits_of(log)
    t0 = log.first_log_ns
    series = separation_series(log) if separation else None
    panels = 6 + (series is not None)
    fig = Figure(figsize=(9.0, 11.0 + 1.8 * (panels - 6)), layout="constrained")
    axs = fig.subplots(panels, 1, sharex=True)
    if series is not None:
        _separation_panel(axs[6], series, t0)
    eps_deg = np.degrees(lim.eps_max_rad)
    for i, name in enumerate(names):
        d = log.drones[name]
        c = _colour(i)
        ts = (d.state_t_ns - t0) * 1e-9
        tr = (d.ref_t_ns - t0) * 1e-9
        tu = (d.sp_t_ns - t0) * 1e-9
        for k in range(3):
            axs[k].plot(ts, d.state_pos_m[:, k], color=c, lw=1.2, label=name)
            axs[k].plot(tr, d.ref_pos_m[:, k], color=c, lw=1.0, ls="--")
        axs[3].step(tu, d.sp_u[:, 0], where="post", color=c, lw=1.0, label=name)
        axs[4].step(tu, np.degrees(d.sp_u[:, 1]), where="post", color=c, lw=1.0)
        axs[5].step(tu, np.degrees(d.sp_u[:, 2]), where="post", color=c, lw=1.0)
    for k, a in enumerate(AXES):
        axs[k].set_ylabel(f"{a} (m)")
    axs[3].set_ylabel("thrust (m/s$^2$)")
    axs[4].set_ylabel("roll (deg)")
    axs[5].set_ylabel("pitch (deg)")
    for y in (0.0, lim.tmax_mps2):
        axs[3].axhline(y, color="k", ls="--", lw=0.8)
    for ax in axs[4:6]:
        for y in (-eps_deg, eps_deg):
            ax.axhline(y, color="k", ls="--", lw=0.8)
    for ax in axs:
        ax.grid(True, lw=0.4, alpha=0.6)
    axs[-1].set_xlabel("time (s)")
    end = "  (log cut short: ends at the last complete record)" if log.truncated else ""
    title = f"{os.path.basename(log.path)}{end}"
    if names:
        from matplotlib.lines import Line2D

        h, lab = axs[0].get_legend_handles_labels()
        h += [Line2D([], [], color="0.3", lw=1.2), Line2D([], [], color="0.3", lw=1.0, ls="--")]
        lab += ["measured", "reference"]
        # above the panels (constrained layout makes room): never over the data
        fig.legend(h, lab, loc="outside upper center", ncols=min(len(lab), 8),
                   fontsize="small", title=title, title_fontsize="medium")  # fmt: skip
    else:
        fig.suptitle(title, fontsize="medium")
    return _save(fig, path, dpi)


SEPARATION_PAIRS = 5
"""Pairs drawn in the separation panel: the closest ones."""


def _separation_panel(ax: Any, series: Any, t0: int) -> None:
    with np.errstate(invalid="ignore"):
        mins = np.array([np.nanmin(d) if np.any(np.isfinite(d)) else np.inf for d in series.d])
    t = (series.t_ns - t0) * 1e-9
    drawn = 0
    for p in np.argsort(mins)[:SEPARATION_PAIRS]:
        if not np.isfinite(mins[p]):
            continue
        a, b = series.names[series.pairs.i[p]], series.names[series.pairs.j[p]]
        ax.plot(t, series.d[p], color=_colour(drawn), lw=1.0, label=f"{a}-{b}")
        drawn += 1
    ax.axhline(1.0, color="r", ls="--", lw=0.8)
    ax.set_ylabel("separation (ellipsoids)")
    ax.set_yscale("log")
    if drawn:
        ax.legend(loc="upper right", fontsize="x-small", ncols=drawn)


def plot_regions(
    laws: Sequence[Any],
    path: str | os.PathLike[str],
    feasible: Sequence[Array | None] | None = None,
    labels: Sequence[str] = AXES,
    dpi: int = 120,
) -> str:
    """The critical regions of each law, one panel per law, with the feasible set outlined.

    Parameters
    ----------
    laws : ``ExplicitLaw`` objects (e.g. the x, y, z laws).
    feasible : per law, (k, 2) vertices of its feasible set (e.g. ``AxisProblem.feasible_set``,
        computed independently of the regions); None: the convex hull of the regions.
    labels : panel titles.

    Each region ``ExplicitLaw.region_polygon(i)`` is filled with its own colour (a cyclic
    colour map, neighbours rarely alike); region edges thin, the feasible set thick black.
    Axes: position (m) and velocity (m/s) of the law's state (the tracking error for
    tracking laws). Returns the path written.
    """
    import matplotlib
    from scipy.spatial import ConvexHull

    n = len(laws)
    fig = Figure(figsize=(4.6 * n, 4.4), layout="constrained")
    axs = np.atleast_1d(fig.subplots(1, n))
    cmap = matplotlib.colormaps["tab20"]
    for j, (ax, law) in enumerate(zip(axs, laws, strict=True)):
        # a golden-ratio walk over the colour map keeps neighbouring indices apart
        for i in range(law.n_regions):
            poly = law.region_polygon(i)
            colour = cmap((i * 0.618034) % 1.0)
            ax.add_patch(Polygon(poly, closed=True, fc=colour, ec="0.25", lw=0.3))
        outline = feasible[j] if feasible is not None else None
        if outline is None:
            hull = ConvexHull(law.verts)
            outline = law.verts[hull.vertices]
        ring = np.vstack([outline, outline[:1]])
        ax.plot(ring[:, 0], ring[:, 1], color="k", lw=1.6, label="feasible set")
        lo, hi = law.verts.min(axis=0), law.verts.max(axis=0)
        pad = 0.05 * (hi - lo)
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
        label = labels[j] if j < len(labels) else str(j)
        ax.set_title(f"axis {label}: {law.n_regions} regions", fontsize="medium")
        ax.set_xlabel("position (m)")
        ax.set_ylabel("velocity (m/s)")
        ax.grid(True, lw=0.4, alpha=0.5)
    axs[0].legend(loc="upper right", fontsize="small")
    return _save(fig, path, dpi)
