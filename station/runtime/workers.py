"""The worker processes the station starts: simulated drones, cflib radio workers and the
motion-capture bridge.

Which workers a fleet has, and their names, is ``station.topology``'s rule; here they are
started as ``python -m drones.simproc`` / ``drones.radio`` / ``drones.mocap`` child processes,
their output going to log files beside the recording, and always stopped by PID.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

from station.topology import WorkerSpec

logger = logging.getLogger(__name__)

STOP_TIMEOUT_S = 3.0
"""How long a worker may take to exit after SIGTERM before it is killed."""

WORKER_MODULES = {"sim": "drones.simproc", "radio": "drones.radio", "mocap": "drones.mocap"}
"""The module each kind of worker runs (``python -m``)."""


SIM_NICE = 5
"""The simulator processes run this much nicer than the station (``simproc --nice``): on the
cores they share, a tick's work comes first. The simulator stands in for the drones' own
hardware, and when it runs late its states' stamps say so (the latency counts from them).
Radio workers and the motion-capture bridge keep the station's priority: they talk to real
drones. At 1,000 drones on 2 cores the station's loop thread waited for a core (runnable,
not running) 2.8-4.5 ms at the 99th percentile of its ticks at nice 5, against 4.4-6.0 ms at
nice 0 (two alternated pairs of 60 s runs)."""


def worker_argv(spec: WorkerSpec, fleet_path: str, credentials: Path | None = None) -> list[str]:
    """The command line of a worker process (``credentials``: its own 0600 credentials file;
    a simulator also gets ``--nice SIM_NICE``)."""
    argv = [sys.executable, "-m", WORKER_MODULES[spec.kind], "--fleet", fleet_path,
            "--drones", ",".join(spec.drone_ids), "--worker", spec.name]  # fmt: skip
    if spec.kind == "sim":
        argv += ["--nice", str(SIM_NICE)]
    return argv if credentials is None else [*argv, "--credentials", str(credentials)]


class Children:
    """Worker processes started by the station; a context manager that always stops them."""

    def __init__(self, log_dir: Path, stem: str) -> None:
        self.log_dir, self.stem = log_dir, stem
        self.procs: dict[str, tuple[subprocess.Popen[bytes], WorkerSpec, Path, IO[bytes]]] = {}

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(
        self, spec: WorkerSpec, fleet_path: str, credentials: Path | None = None
    ) -> subprocess.Popen[bytes]:
        log_path = self.log_dir / f"{self.stem}-{spec.name}.log"
        log = open(log_path, "wb")  # noqa: SIM115 (closed in stop()); a file: a pipe could fill
        try:
            proc = subprocess.Popen(
                worker_argv(spec, fleet_path, credentials),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        except BaseException:
            log.close()
            raise
        self.procs[spec.name] = (proc, spec, log_path, log)
        return proc

    def exited(self) -> list[tuple[WorkerSpec, int, Path]]:
        """Workers that have exited: (spec, exit status, log file)."""
        out = []
        for proc, spec, path, _ in self.procs.values():
            code = proc.poll()
            if code is not None:
                out.append((spec, code, path))
        return out

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """SIGTERM every child by PID, wait, SIGKILL those still running. Idempotent."""
        for proc, _, _, _ in self.procs.values():
            if proc.poll() is None:
                proc.terminate()
        deadline = time.monotonic() + timeout_s
        for proc, spec, _, log in self.procs.values():
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                logger.warning("worker %s (pid %d) ignored SIGTERM: killed", spec.name, proc.pid)
                proc.kill()
                proc.wait()
            log.close()
        self.procs.clear()


def tail(path: Path, lines: int = 5) -> str:
    """The last lines of a worker's log, indented, for an error message."""
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join("    " + line for line in text[-lines:])
