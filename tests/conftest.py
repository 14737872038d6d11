"""Shared pytest set-up.

- Tests never touch the user's law cache: the whole session (and every process it starts,
  which inherits the environment) caches laws in a temporary directory, removed at the end;
  a test that needs an empty cache sets ``STATION_CACHE_DIR`` itself. The firmware bindings
  stay where ``station firmware build`` put them (``STATION_FIRMWARE_DIR``).
- Tests marked ``hardware`` run only with ``--hardware``.
- ``cache``: a law cache of the test module's own (its laws are synthesized once per module,
  whatever other modules left in the session's cache).
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

_SESSION_CACHE: str | None = None


def pytest_configure(config: pytest.Config) -> None:
    global _SESSION_CACHE
    from drones.firmware_bindings import firmware_dir

    # the firmware bindings are built once (``station firmware build``), not per session
    os.environ.setdefault("STATION_FIRMWARE_DIR", str(firmware_dir()))
    _SESSION_CACHE = tempfile.mkdtemp(prefix="station-test-cache-")
    os.environ["STATION_CACHE_DIR"] = _SESSION_CACHE


def pytest_unconfigure(config: pytest.Config) -> None:
    if _SESSION_CACHE is not None:
        shutil.rmtree(_SESSION_CACHE, ignore_errors=True)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """``STATION_CACHE_DIR`` set to a new directory for the module (yields its path)."""
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("law-cache")
        mp.setenv("STATION_CACHE_DIR", str(path))
        yield path


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--hardware",
        action="store_true",
        default=False,
        help="run tests that need a real Crazyradio and Crazyflie",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs a Crazyradio: run with --hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
