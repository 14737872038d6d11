"""``station monitor`` in a pseudo-terminal against a simulated fleet flown by ``station up``.

The monitor reads the screen a user sees: the drones' modes while the fleet flies, then
"station: GONE" once the station is killed, and it keeps running until Ctrl-C.
"""

from __future__ import annotations

import os
import pty
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_integration import DRONES, REPO, Run

pytestmark = pytest.mark.integration

ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


@pytest.fixture(scope="module")
def law_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("law-cache-monitor")


@pytest.fixture
def run(tmp_path, law_cache):
    r = Run(tmp_path, law_cache)
    yield r
    r.cleanup()


class Screen:
    """A process on a pseudo-terminal; the text it draws, screen by screen."""

    def __init__(self, argv: list[str], env: dict[str, str]) -> None:
        master, slave = pty.openpty()
        self.proc = subprocess.Popen(argv, cwd=REPO, env=env, stdin=slave, stdout=slave,
                                     stderr=slave, close_fds=True)  # fmt: skip
        os.close(slave)
        self.master = master
        self.raw = ""
        self.cond = threading.Condition()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:  # EIO: the process closed the terminal
                data = b""
            with self.cond:
                if not data:
                    self.cond.notify_all()
                    return
                self.raw += data.decode(errors="replace")
                self.cond.notify_all()

    def screen(self) -> str:
        """The newest complete screen (the text after the last clear)."""
        with self.cond:
            parts = self.raw.split("\x1b[2J")
        last = parts[-2] if len(parts) > 2 else parts[-1]
        return ANSI.sub("", last).replace("\r", "")

    def wait(self, predicate, timeout_s: float, what: str) -> str:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                shown = self.screen()
                if predicate(shown):
                    return shown
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise AssertionError(f"no screen with {what} in {timeout_s} s; last:\n{shown}")
                self.cond.wait(left)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10.0)
        self.reader.join(5.0)
        os.close(self.master)


def test_monitor_shows_the_fleet_modes_and_survives_the_station(run):
    st = run.start()
    mon = Screen([sys.executable, "-m", "station.cli.main", "monitor", "--fleet",
                  str(run.fleet_path), "--every", "0.2",
                  "--credentials", str(run.creds / "monitor.credentials")], run.env)  # fmt: skip
    try:
        mon.wait(lambda s: "station monitor: fleet itest, 4 drones" in s, 30.0, "the header")

        def all_tracking(s: str) -> bool:
            return all(re.search(rf"^{d}\s+tracking\s+[\d.]+ cm", s, re.M) for d in DRONES)

        shown = mon.wait(all_tracking, 60.0, "every drone tracking with an error")
        assert re.search(r"station: up \| tick \d+ \| [\d.]+ Hz \| work [\d.]+ ms", shown), shown
        assert re.search(r"^cf1\s+tracking.*\bup\s+\d+ ms\s+sim-cf1 up", shown, re.M), shown
        st.proc.kill()  # the station dies without a word: its token vanishes
        st.wait(10.0)
        mon.wait(lambda s: "station: GONE" in s, 15.0, "the station gone")
        # and the monitor keeps running, redrawing (the drones' own processes may linger)
        n = mon.raw.count("\x1b[2J")
        mon.wait(lambda s: mon.raw.count("\x1b[2J") > n + 3, 10.0, "more screens")
        assert mon.proc.poll() is None
        mon.proc.send_signal(signal.SIGINT)
        assert mon.proc.wait(15.0) == 0
    finally:
        mon.close()
