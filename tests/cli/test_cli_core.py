"""The core CLI as a user runs it: real processes, JSON output checked."""

import json
import os
import subprocess
import sys

import pytest


def run(args, tmp_path):
    env = {**os.environ, "STATION_CACHE_DIR": str(tmp_path / "cache")}
    return subprocess.run(
        [sys.executable, "-m", "station.cli.main", *args],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip


def test_synth_json(tmp_path):
    r = run(["synth", "--horizon", "5", "--json"], tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["axes"]) == {"x", "y", "z"}
    assert out["axes"]["x"]["regions"] == 71 and out["axes"]["z"]["regions"] == 11
    assert all(a["bytes"] > 0 and a["seconds"] > 0 for a in out["axes"].values())


def test_verify_passes_and_caches(tmp_path):
    r = run(["verify", "--horizon", "5", "--samples", "300", "--json"], tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    out = json.loads(r.stdout)
    assert out["ok"] and all(a["max_abs_diff"] < 1e-6 for a in out["axes"].values())
    assert len(list((tmp_path / "cache").glob("law-*.npz"))) == 3


def test_paper_json_keys_and_exact_linearization(tmp_path):
    r = run(["paper", "--horizon", "5", "--json"], tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for k in ("horizon", "regions", "size_mb", "mean_step_ms", "rms_cm", "rms_axis_cm",
              "nonlinear_rms_cm", "impc", "max_abs_u_diff_vs_qp"):  # fmt: skip
        assert k in out
    # the nonlinear model with the inverse map is the linear one up to rounding
    assert out["nonlinear_rms_cm"] == pytest.approx(out["rms_cm"], abs=1e-9)
    assert out["max_abs_u_diff_vs_qp"] < 1e-6
    assert out["rms_cm"] == pytest.approx(sum(out["rms_axis_cm"].values()))
    # same problem, implicit and explicit differ only through Vc~ vs the box: close RMS
    assert out["impc"]["rms_cm"] == pytest.approx(out["rms_cm"], rel=0.05)


def test_bad_horizon_is_a_usage_error(tmp_path):
    r = run(["synth", "--horizon", "0"], tmp_path)
    assert r.returncode == 2 and "horizon" in r.stderr
