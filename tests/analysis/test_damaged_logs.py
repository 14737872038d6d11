"""``station replay`` on damaged files: a clear answer and the sound part, never a traceback."""

from __future__ import annotations

import json
import random

from test_replay import write_log

from station.analysis import logs
from station.cli.main import main
from station.io import mcap_read


def test_bit_flips_give_a_summary_of_the_sound_part_or_a_clear_error(tmp_path, capsys, cache):
    path = tmp_path / "run.mcap"
    write_log(path, duration_s=2.0, chunk_size=4096)  # many small chunks: damage is local
    data = path.read_bytes()
    full = logs.load_log(path)
    n_full = sum(full.topic_counts.values())
    rng = random.Random(7)
    answers = {"summary": 0, "error": 0}
    for k in range(30):
        flipped = bytearray(data)
        at = rng.randrange(64, len(data) - 64)  # past the header, before the footer
        flipped[at] ^= 1 << rng.randrange(8)
        bad = tmp_path / f"flip{k}.mcap"
        bad.write_bytes(bytes(flipped))
        capsys.readouterr()
        status = main(["replay", str(bad), "--json"])  # raises nothing: any traceback fails
        out, err = capsys.readouterr()
        assert "Traceback" not in out + err
        if status == 0:
            s = json.loads(out)
            answers["summary"] += 1
            log = logs.load_log(bad)
            assert sum(log.topic_counts.values()) <= n_full
            assert s["truncated"] == log.truncated and s["end_reason"] == log.end_reason
        else:
            assert status == 1 and err.startswith("station: ")
            answers["error"] += 1
    assert answers["summary"] >= 20  # most flips leave most of the log readable


def test_a_bad_chunk_crc_is_found_and_the_rest_read(tmp_path, cache):
    path = tmp_path / "run.mcap"
    write_log(path, duration_s=2.0, chunk_size=4096)
    data = path.read_bytes()
    bad = tmp_path / "bad.mcap"
    # not every byte matters to the indexed reader (message indexes are not read): flip bytes
    # from the middle on until one lands in a chunk, which the chunk CRC check must catch
    for at in range(len(data) // 2, len(data) - 64, 97):
        flipped = bytearray(data)
        flipped[at] ^= 0xFF
        bad.write_bytes(bytes(flipped))
        try:
            list(mcap_read.iter_raw(bad))
        except mcap_read.DamagedLog as exc:
            assert "damaged" in str(exc)
            break
    else:
        raise AssertionError("no flipped byte was detected")
    log = logs.load_log(bad)
    assert log.truncated and log.end_reason.startswith("damaged (")
    assert 0 < sum(log.topic_counts.values()) < sum(logs.load_log(path).topic_counts.values())
