"""Build and load ``cffirmware``, the Crazyflie firmware's own SWIG Python bindings.

The bindings give Python the firmware's C code: ``controllerPid``, ``powerDistribution``,
``powerDistributionCap`` and the setpoint / state / sensor / control structs
(``bindings/cffirmware.i`` of crazyflie-firmware). They are built from a firmware source tree
with ``make cf2_defconfig && make bindings_python`` (gcc, make and swig; swig is on PyPI) and
kept in ``<station cache dir>/firmware/``:

    station firmware build --source PATH    # a firmware checkout or its source tarball

Two ways to load them:

* :func:`load_cffirmware` imports the one shared module (``import cffirmware``).
* :func:`firmware_instances` gives n *independent* copies. The firmware keeps its controller
  state (PID integrators, the desired attitude, the previous setpoint mode) in C statics, so
  one loaded library is one Crazyflie. Each instance is a byte copy of the shared library
  loaded under its own package name: the dynamic loader gives each copy its own statics.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from types import ModuleType

from station.control.synthesis import cache_dir
from station.errors import StationError

BUILD_HINT = (
    "the firmware bindings are not built: run "
    "`station firmware build --source <firmware checkout or tarball>`"
)
"""The message of a missing build (also the skip reason of the ``firmware`` tests)."""

_shared: ModuleType | None = None
_loaded = 0  # copies loaded so far in this process (names their packages)


class FirmwareBuildError(StationError):
    """The bindings could not be built (message says which step and why)."""


def firmware_dir() -> Path:
    """Where the built bindings live: ``$STATION_FIRMWARE_DIR``, else ``firmware/`` in the
    station's cache directory."""
    env = os.environ.get("STATION_FIRMWARE_DIR")
    return Path(env) if env else cache_dir() / "firmware"


def _built_files(where: Path) -> tuple[Path, Path] | None:
    py = where / "cffirmware.py"
    libs = sorted(where.glob("_cffirmware*.so"))
    if not py.is_file() or not libs:
        return None
    return py, libs[0]


def load_cffirmware() -> ModuleType:
    """The shared ``cffirmware`` module from the cache, imported once.

    Raises
    ------
    StationError
        With :data:`BUILD_HINT` when the bindings are not built or do not import.
    """
    global _shared
    if _shared is not None:
        return _shared
    where = firmware_dir()
    if _built_files(where) is None:
        raise StationError(f"{BUILD_HINT} (looked in {where})")
    if str(where) not in sys.path:
        sys.path.insert(0, str(where))
    try:
        import cffirmware  # type: ignore[import-not-found]
    except ImportError as exc:
        raise StationError(f"{BUILD_HINT} (import from {where} failed: {exc})") from exc
    _shared = cffirmware
    return cffirmware


def firmware_instances(n: int) -> list[ModuleType]:
    """n new, independent loaded copies of the bindings (one per simulated Crazyflie).

    Every call loads fresh copies (about 3.5 MB each), never handing out one already in
    use: two drones sharing a copy would share their controller state. The copied files are
    deleted once loaded (the mapping stays valid).

    Raises
    ------
    StationError
        With :data:`BUILD_HINT` when the bindings are not built.
    """
    global _loaded
    files = _built_files(firmware_dir())
    if files is None:
        raise StationError(f"{BUILD_HINT} (looked in {firmware_dir()})")
    py, lib = files
    out = []
    for _ in range(n):
        pkg_name = f"_station_cffirmware_{_loaded}"
        _loaded += 1
        where = Path(tempfile.mkdtemp(prefix="cffirmware-"))
        try:
            shutil.copy2(py, where / "cffirmware.py")
            shutil.copy2(lib, where / lib.name)  # a copy, not a link: its own C statics
            pkg_spec = importlib.util.spec_from_loader(pkg_name, loader=None, is_package=True)
            assert pkg_spec is not None
            pkg = importlib.util.module_from_spec(pkg_spec)
            pkg.__path__ = [str(where)]
            sys.modules[pkg_name] = pkg
            try:
                out.append(importlib.import_module(f"{pkg_name}.cffirmware"))
            except ImportError as exc:
                raise StationError(f"{BUILD_HINT} (import of a copy failed: {exc})") from exc
        finally:
            shutil.rmtree(where, ignore_errors=True)
    return out


# --- build ------------------------------------------------------------------------------------


def _firmware_root(tree: Path) -> Path:
    """The directory holding the firmware's Makefile and bindings/ (tree or one level down)."""
    for cand in (tree, *sorted(p for p in tree.iterdir() if p.is_dir())):
        if (cand / "Makefile").is_file() and (cand / "bindings" / "cffirmware.i").is_file():
            return cand
    raise FirmwareBuildError(
        f"{tree}: no crazyflie-firmware source here (expected Makefile and bindings/cffirmware.i)"
    )


def _run(cmd: list[str], cwd: Path, env: dict[str, str], what: str) -> None:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-20:])
        raise FirmwareBuildError(f"{what} failed (exit {proc.returncode}):\n{tail}")


def build_bindings(source: str | os.PathLike[str], *, dest: Path | None = None) -> dict[str, str]:
    """Build the bindings from a firmware checkout or source tarball into ``dest``.

    The source is copied (a checkout, without ``.git`` and ``build``) or extracted (a
    tarball) into a temporary directory, so the build never writes into it.

    Parameters
    ----------
    source : a crazyflie-firmware directory or a ``.tar``/``.tar.xz``/``.tar.gz`` of one.
    dest : where to put ``cffirmware.py`` and ``_cffirmware*.so`` (default
        :func:`firmware_dir`).

    Returns
    -------
    The build record also written to ``dest/BUILD.json`` (source, python, seconds, files).
    """
    src = Path(source).expanduser().resolve()
    dest = firmware_dir() if dest is None else dest
    if not src.exists():
        raise FirmwareBuildError(f"{src}: no such file or directory")
    bindir = Path(sys.executable).parent
    env = dict(os.environ)
    env["PATH"] = f"{bindir}{os.pathsep}{env.get('PATH', '')}"
    for tool in ("make", "gcc", "swig"):
        if shutil.which(tool, path=env["PATH"]) is None:
            hint = " (`pip install swig` into this environment)" if tool == "swig" else ""
            raise FirmwareBuildError(f"{tool} not found on PATH{hint}")
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="cf-firmware-build-") as tmp:
        work = Path(tmp)
        if src.is_dir():
            tree = work / "crazyflie-firmware"
            shutil.copytree(
                _firmware_root(src), tree, symlinks=True, ignore=shutil.ignore_patterns(".git")
            )
            shutil.rmtree(tree / "build", ignore_errors=True)
        elif tarfile.is_tarfile(src):
            with tarfile.open(src) as tar:
                tar.extractall(work, filter="data")
            tree = work
        else:
            raise FirmwareBuildError(f"{src}: neither a directory nor a tar archive")
        root = _firmware_root(tree)
        _run(["make", "cf2_defconfig"], root, env, "make cf2_defconfig")
        _run(
            ["make", "bindings_python", f"PYTHON={sys.executable}"],
            root,
            env,
            "make bindings_python",
        )
        files = _built_files(root / "build")
        if files is None:
            raise FirmwareBuildError(f"make bindings_python left no cffirmware in {root}/build")
        dest.mkdir(parents=True, exist_ok=True)
        for old in dest.glob("_cffirmware*.so"):
            old.unlink()
        for f in files:
            shutil.copy2(f, dest / f.name)
    check = subprocess.run(
        [sys.executable, "-c", "import cffirmware; cffirmware.controllerPidInit()"],
        env={**env, "PYTHONPATH": str(dest)},
        capture_output=True,
        text=True,
        check=False,
    )
    if check.returncode != 0:
        raise FirmwareBuildError(f"the built module does not import: {check.stderr.strip()}")
    record = {
        "source": str(src),
        "python": sys.version.split()[0],
        "seconds": f"{time.monotonic() - t0:.1f}",
        "dest": str(dest),
        "files": ", ".join(sorted(p.name for p in dest.iterdir() if p.name != "BUILD.json")),
    }
    (dest / "BUILD.json").write_text(json.dumps(record, indent=2) + "\n")
    return record
