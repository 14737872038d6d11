"""Write figure8.csv: a figure-eight (lemniscate of Gerono) as t, x, y, z offsets.

    python examples/make_figure8.py            # rewrites examples/figure8.csv

x = a sin(phi), y = a/2 sin(2 phi), z = 0, with phi = 2 pi s(t / T) and s the quintic
smoothstep: the path starts and ends at rest at (0, 0, 0), so each drone can fly it as an
offset from where it hovers (``Fleet.follow(csv, relative=True)``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def figure8(a_m: float = 0.25, period_s: float = 12.0, dt_s: float = 0.1) -> np.ndarray:
    """(k, 4) rows of t (s), x, y, z (m)."""
    t = np.arange(0.0, period_s + dt_s / 2, dt_s)
    u = t / period_s
    phi = 2.0 * np.pi * u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
    return np.column_stack([t, a_m * np.sin(phi), 0.5 * a_m * np.sin(2 * phi), 0.0 * t])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=HERE / "figure8.csv")
    args = p.parse_args()
    rows = figure8()
    with open(args.out, "w") as f:
        f.write("t,x,y,z\n")
        for r in rows:
            f.write(",".join(f"{v:.4f}" for v in r) + "\n")
    print(f"wrote {args.out} ({len(rows)} rows)")


if __name__ == "__main__":
    main()
