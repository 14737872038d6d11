"""The client's pure parts: CSV trajectories, their splines, and the wire round trip of a
follow request into the Reference the station plans with."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline

from station.client import _wire, read_csv_trajectory, spline_of_points
from station.errors import ConfigError
from station.messages import Request, decode, encode
from station.mission.requests import RequestRefused
from station.runtime.interactive import spline_reference
from trajectories import Reference, Segment, circle


def test_a_csv_spline_passes_through_its_points_and_rests_at_both_ends(tmp_path):
    t = np.linspace(0.0, 6.0, 61)
    pts = np.column_stack([t, 0.3 * np.sin(t) ** 2, 0.1 * t, np.full_like(t, 0.8)])
    path = tmp_path / "path.csv"
    path.write_text("t,x,y,z\n" + "".join(",".join(f"{v:.9f}" for v in r) + "\n" for r in pts))
    (rows,) = read_csv_trajectory(path).values()
    ref = spline_of_points(rows)
    s = ref.evaluate(t)
    np.testing.assert_allclose(s.pos_m[0], pts[:, 1:], atol=1e-8)  # interpolation, 1e-9 CSV
    for k in (0, -1):
        np.testing.assert_allclose(s.vel_mps[0, k], 0.0, atol=1e-9)
        np.testing.assert_allclose(s.acc_mps2[0, k], 0.0, atol=1e-9)


def test_a_csv_with_a_drone_column_gives_one_path_per_drone(tmp_path):
    path = tmp_path / "two.csv"
    path.write_text("drone,t,x,y,z\ncf1,0,0,0,1\ncf1,1,1,0,1\ncf2,0,0,1,1\ncf2,1,0,2,1\n")
    got = read_csv_trajectory(path)
    assert sorted(got) == ["cf1", "cf2"]
    np.testing.assert_array_equal(got["cf2"][:, 2], [1.0, 2.0])


@pytest.mark.parametrize(
    ("text", "match"),
    [("t,x,y\n0,0,0\n", "header needs t, x, y, z"), ("t,x,y,z\n0,0,a,0\n", r":2: t, x, y, z")],
)
def test_a_bad_csv_names_the_file_and_line(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        read_csv_trajectory(path)


def test_times_must_increase():
    with pytest.raises(ConfigError, match="t must increase"):
        spline_of_points(np.array([[0.0, 0, 0, 1], [1.0, 1, 0, 1], [1.0, 2, 0, 1]]))


def test_a_follow_request_round_trips_to_the_same_reference():
    # three drones on one circle, sampled into splines sharing their knots (as from a CSV)
    circ = circle((0.0, 0.0), 0.4, 1.0, 6.0, n_drones=3, spin_s=1.5)
    t = np.linspace(0.0, circ.duration_s, 200)
    s = circ.evaluate(t)
    parts = [spline_of_points(np.column_stack([t, s.pos_m[d]])) for d in range(3)]
    spl = parts[0].segments[0].spline
    c = np.concatenate([p.segments[0].spline.c for p in parts], axis=1)
    ref = Reference((Segment("csv", BSpline(spl.t, c, 5, extrapolate=False)),))
    ids = ["cf1", "cf2", "cf3"]
    req = Request(seq=1, stamp_ns=1, request="follow", drones=tuple(ids),
                  trajectory=_wire(ref, ids))  # fmt: skip
    back = spline_reference(decode(Request, encode(req)), ids)
    tt = np.linspace(0.0, ref.duration_s, 97)
    a, b = ref.evaluate(tt), back.evaluate(tt)
    # JSON keeps every float exactly (shortest repr): the same coefficients, the same curve
    np.testing.assert_array_equal(a.pos_m, b.pos_m)
    np.testing.assert_array_equal(a.acc_mps2, b.acc_mps2)
    assert back.drone_ids == tuple(ids)


def test_splines_on_different_knots_are_refused():
    a = spline_of_points(np.array([[0.0, 0, 0, 1], [1.0, 1, 0, 1], [2.0, 2, 0, 1]]))
    b = spline_of_points(np.array([[0.0, 0, 1, 1], [1.5, 1, 1, 1], [2.0, 2, 1, 1]]))
    wa, wb = _wire(a, ["cf1"])[0], _wire(b, ["cf2"])[0]
    req = Request(seq=1, stamp_ns=1, request="follow", drones=("cf1", "cf2"), trajectory=(wa, wb))
    with pytest.raises(RequestRefused, match="drone cf2: every spline needs the same knots"):
        spline_reference(req, ["cf1", "cf2"])
