"""Figures: the run plot and the regions plot are written as valid PNG files."""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import pytest

from station.analysis import logs as replay
from station.analysis import plots
from station.cli.main import main

sys.path.insert(0, str(Path(__file__).parent))
from test_replay import write_log  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the IHDR chunk; fails unless the file is a PNG with its IEND."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, "not a PNG"
    assert data[12:16] == b"IHDR"
    assert data[-8:-4] == b"IEND", "PNG without its end chunk"
    return struct.unpack(">II", data[16:24])


def test_run_plot_is_a_png(cache, tmp_path):
    log_path = tmp_path / "run.mcap"
    write_log(log_path, 1.5)
    out = tmp_path / "run.png"
    assert plots.plot_run(replay.load_log(log_path), out) == str(out)
    w, h = png_size(out)
    assert w > 500 and h > 800


def test_replay_cli_plot(cache, tmp_path, capsys):
    log_path = tmp_path / "run.mcap"
    write_log(log_path, 1.0)
    out = tmp_path / "cli.png"
    assert main(["replay", str(log_path), "--plot", str(out)]) == 0
    assert f"plot      {out}" in capsys.readouterr().out
    png_size(out)


def test_regions_plot(cache, tmp_path, capsys):
    out = tmp_path / "regions.png"
    assert main(["regions", "--horizon", "5", "--plot", str(out), "--json"]) == 0
    import json

    res = json.loads(capsys.readouterr().out)
    # the paper's problems at Np = 5 (tests/test_cli_core.py: 71 and 11 regions)
    assert res["axes"]["x"]["regions"] == 71 and res["axes"]["z"]["regions"] == 11
    w, h = png_size(out)
    assert w > 3 * h / 2  # three panels side by side


def test_regions_plot_without_a_feasible_outline(cache, tmp_path):
    from station.control import AxisProblem, cached_law

    law, _ = cached_law(AxisProblem.paper("z", 5))
    out = plots.plot_regions([law], tmp_path / "z.png", labels=["z"])
    png_size(Path(out))


def test_bad_horizon(capsys):
    with pytest.raises(SystemExit):
        main(["regions", "--horizon", "0"])
