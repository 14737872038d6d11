"""Several shards' logs as one run: merged, summarized as one; logs of different runs refused.

The logs are real MCAP files written with the station's Recorder: per shard its metadata,
its drones' modes and states, its ticks and the fleet-wide start command it received.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from station import messages as m
from station.analysis.logs import load_log
from station.analysis.runs import check_one_run, fleet_starts, merge_runs, summarize_run
from station.cli.main import main
from station.errors import ConfigError
from station.io import recorder as rec

BASE_NS = 1_700_000_000_000_000_000
TICK_NS = 100_000_000
FLEET_TEXT = "name: f\n"
START = m.Command(seq=1, stamp_ns=BASE_NS, sender="0a", command="start")


def write_shard(path: Path, shard: str | None, drones: tuple[str, ...], *, run: str = "",
                start: m.Command | None = START, ticks: int = 5, offset_ns: int = 0,
                fleet_text: str = FLEET_TEXT) -> Path:  # fmt: skip
    meta = rec.run_metadata(fleet_text, {"x": "k"})
    if shard is not None:
        meta["shard"] = {"name": shard, "drones": ",".join(drones), "run": run}
    with rec.Recorder(path, meta) as r:
        if start is not None:
            r.write("/station/command", m.encode(start), BASE_NS + 1, "Command", start.stamp_ns)
        for k in range(ticks):
            t = BASE_NS + offset_ns + (k + 1) * TICK_NS
            for i, d in enumerate(drones):
                state = m.State(seq=k + 1, stamp_ns=t, drone=d, pos_m=(float(i), 0.0, 0.1 * k),
                                vel_mps=(0.0, 0.0, 0.0), yaw_rad=0.0)  # fmt: skip
                r.write(f"/{d}/state", m.encode(state), t, "State", t)
                if k == 0:
                    r.write(f"/{d}/mode", rec.mode_record(t, "takeoff", "start"), t, "Mode")
            r.write("/station/tick", rec.tick_record(t, k + 1, 1.0 + k, False, 0, len(drones)),
                    t, "Tick")  # fmt: skip
    return path


def test_two_shards_merge_into_one_run_with_every_drone_and_each_shards_ticks(tmp_path):
    a = load_log(write_shard(tmp_path / "a.mcap", "a", ("cf1", "cf2"), ticks=5))
    b = load_log(write_shard(tmp_path / "b.mcap", "b", ("cf3",), ticks=3, offset_ns=10**6))
    run = merge_runs([a, b])
    assert list(run.drones) == ["cf1", "cf2", "cf3"]
    assert run.topic_counts["/station/tick"] == 8
    assert run.topic_counts["/station/command"] == 2
    assert [r[0] for r in run.raw] == sorted(r[0] for r in run.raw)  # merged by log time
    assert len(run.raw) == len(a.raw) + len(b.raw)
    s = summarize_run([a, b])
    assert s["drones"] == ["cf1", "cf2", "cf3"]
    assert s["ticks"]["count"] == 8 and s["ticks"]["missed_seq"] == 0  # not 5 + 3 interleaved
    assert s["ticks"]["compute_ms"]["max"] == 5.0  # shard a's last tick: 1.0 + 4
    assert [(x["name"], x["drones"], x["ticks"]["count"]) for x in s["shards"]] == [
        ("a", ["cf1", "cf2"], 5), ("b", ["cf3"], 3)]  # fmt: skip
    assert s["start_ns"] == min(a.first_log_ns, b.first_log_ns)
    assert fleet_starts(a) == {("0a", 1, BASE_NS)}


def test_hand_started_shards_are_one_run_by_their_common_start_command(tmp_path):
    other = m.Command(seq=1, stamp_ns=BASE_NS + 5, sender="0b", command="start")
    a = load_log(write_shard(tmp_path / "a.mcap", "a", ("cf1",)))
    b = load_log(write_shard(tmp_path / "b.mcap", "b", ("cf2",), start=other))
    with pytest.raises(ConfigError, match=r"a.mcap, .*b.mcap: no fleet-wide start command in "
                                          r"common: not one run"):  # fmt: skip
        check_one_run([a, b])
    b2 = load_log(write_shard(tmp_path / "b2.mcap", "b", ("cf2",)))
    check_one_run([a, b2])  # the same start (sender, seq, stamp): one run


@pytest.mark.parametrize(
    ("second", "message"),
    [
        (dict(shard="a", drones=("cf2",)), r"are both shard 'a': two copies of one shard"),
        (dict(shard="b", drones=("cf2",), fleet_text="name: g\n"),
         r"record different fleet files: not one run"),
        (dict(shard=None, drones=("cf2",)), r"b.mcap: not the log of a shard"),
        (dict(shard="b", drones=("cf2",), run="f-2"), r"different runs \(f-1 and f-2\)"),
    ],
)  # fmt: skip
def test_logs_of_different_runs_are_refused_naming_them(tmp_path, second, message):
    a = load_log(write_shard(tmp_path / "a.mcap", "a", ("cf1",), run="f-1"))
    b = load_log(write_shard(tmp_path / "b.mcap", **second))
    with pytest.raises(ConfigError, match=message):
        merge_runs([a, b])


def test_station_replay_takes_several_logs_and_refuses_other_runs(tmp_path, capsys):
    a = write_shard(tmp_path / "a.mcap", "a", ("cf1", "cf2"), run="f-1")
    b = write_shard(tmp_path / "b.mcap", "b", ("cf3",), run="f-1")
    c = write_shard(tmp_path / "c.mcap", "c", ("cf4",), run="f-9")
    assert main(["replay", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "3 drone(s) cf1 cf2 cf3" in out
    assert "shard     a: " in out and "shard     b: " in out
    assert main(["replay", str(a), str(c)]) == 2
    assert "different runs (f-1 and f-9)" in capsys.readouterr().err
