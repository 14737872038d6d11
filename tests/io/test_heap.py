"""settle_heap: the set-up's objects leave the collector's sight (in a child process: freezing
the test process would keep every test's objects)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

CHILD = """
import gc
from station.io.heap import settle_heap
setup = [[i] for i in range(300_000)]  # a large set-up: 300,000 tracked lists
frozen = settle_heap()
cycle = []; cycle.append(cycle); del cycle  # made later: still collected as usual
print(frozen, len(gc.get_objects(2)), gc.collect())
"""


def test_the_set_up_is_frozen_and_later_objects_still_collected():
    out = subprocess.run([sys.executable, "-c", CHILD], cwd=REPO, capture_output=True,
                         text=True, timeout=60, check=True).stdout.split()  # fmt: skip
    frozen, in_gen2, collected = (int(x) for x in out)
    assert frozen >= 300_000  # the set-up, in the permanent generation
    assert in_gen2 < 1_000  # what a full collection still scans: not the set-up
    assert collected >= 1  # the cycle made after the freeze
