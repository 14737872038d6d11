"""``station track`` as a user runs it: JSON keys, the table, usage errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from station.cli import main as cli

AXES = ("x", "y", "z")


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):  # type: ignore[no-untyped-def]
    monkeypatch.setenv("STATION_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _check_json(out: dict, n_drones: int) -> None:
    for k in ("rms_cm", "rms_axis_cm", "rms_after_transient_cm", "inside_U", "boxes",
              "fallback_steps", "clipped_steps", "vref_box", "regions", "law_keys",
              "mean_step_ms"):  # fmt: skip
        assert k in out, k
    assert len(out["rms_cm"]) == len(out["fallback_steps"]) == n_drones
    assert all(set(r) == set(AXES) for r in out["rms_axis_cm"])
    assert out["inside_U"] == 1.0
    assert set(out["boxes"]) == set(AXES)
    assert all(out["boxes"][a]["lo"] < 0.0 < out["boxes"][a]["hi"] for a in AXES)
    assert max(out["rms_after_transient_cm"]) < 1.0


def test_track_json_in_process(capsys, cache) -> None:  # type: ignore[no-untyped-def]
    rc = cli.main(["track", "--scenario", "square", "--horizon", "10", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    _check_json(out, 4)
    assert out["scenario"] == "square" and out["horizon"] == 10 and out["plant"] == "linear"
    assert out["offset_m"] == [0.3, 0.3, 0.2]
    assert len(list(cache.glob("law-*.npz"))) == 3


def test_track_table(capsys) -> None:  # type: ignore[no-untyped-def]
    rc = cli.main(["track", "--scenario", "square", "--horizon", "10",
                         "--offset", "0.1", "-0.2", "0.0", "--plant", "nonlinear"])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "Tracking scenario square" in text and "nonlinear plant" in text
    assert "tracking box (m/s^2)" in text and "(0.1, -0.2, 0) m" in text
    lines = text.splitlines()
    header = next(i for i, line in enumerate(lines) if line.split()[:2] == ["drone", "rms_cm"])
    assert len(lines) - header - 1 == 4  # one row per drone


def test_track_usage_errors(capsys) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(SystemExit) as exc:
        cli.main(["track", "--scenario", "spiral"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        cli.main(["track", "--scenario", "setpoint", "--horizon", "0"])
    assert exc.value.code == 2 and "horizon" in capsys.readouterr().err


def _run(module: str, args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True, text=True, env=dict(os.environ), timeout=300,
    )  # fmt: skip


def test_station_track_through_the_main_cli() -> None:
    r = _run("station.cli.main", ["track", "--scenario", "setpoint", "--horizon", "10", "--json"])
    assert r.returncode == 0, r.stderr
    _check_json(json.loads(r.stdout), 1)
