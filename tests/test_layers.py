"""The layering of the code, enforced: imports only go down, no cycles, light fleet files.

Every ``import`` and ``from ... import`` statement of the project's modules is read from the
source (module level and inside functions alike), so an upward import cannot hide behind a
function-level import; ``importlib`` is not used by the project at all (also checked).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("station", "drones", "trajectories")

BASE = {"station", "station.errors", "station.messages", "station.config", "station.topology",
        "station.identity", "station.textfiles", "station.netconfig"}  # fmt: skip

#: layer -> the layers its modules may import (besides the standard library and dependencies)
ALLOWED: dict[str, set[str]] = {
    "base": {"base"},
    "trajectories": {"base", "trajectories"},
    "control": {"base", "trajectories", "control"},
    "mission": {"base", "trajectories", "control", "mission"},
    "io": {"base", "io"},
    "runtime": {"base", "trajectories", "control", "mission", "io", "runtime"},
    "analysis": {"base", "trajectories", "control", "mission", "io", "analysis"},
    "drones": {"base", "control", "io", "drones"},
    "client": {"base", "trajectories", "io", "client"},
    "cli": {
        "base",
        "trajectories",
        "control",
        "mission",
        "io",
        "runtime",
        "analysis",
        "drones",
        "cli",
    },  # fmt: skip
}

#: third-party packages the pure layers must never import (the world goes through io/)
IMPURE = {"zenoh", "cflib", "mcap", "threading", "subprocess", "socket", "multiprocessing"}
PURE_LAYERS = {"trajectories", "control", "mission"}

#: importlib only where it loads something that is not a project module
IMPORTLIB_ALLOWED = {
    "drones.firmware_bindings": "loads the built firmware extension from the cache, one copy "
    "per simulated drone (the firmware's controller state is global in C)",
}


def layer_of(module: str) -> str:
    if module in BASE:
        return "base"
    top, _, rest = module.partition(".")
    if top in ("drones", "trajectories"):
        return top
    return rest.split(".", 1)[0]


def project_modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (REPO / pkg).rglob("*.py"):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = project_modules()


def imports_of(module: str, path: Path) -> set[str]:
    """Every module named by an import statement of ``path`` (resolved to project modules)."""
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names.add(base)
            for a in node.names:  # ``from station.io import recorder``: the submodule
                if f"{base}.{a.name}" in MODULES:
                    names.add(f"{base}.{a.name}")
    return names


GRAPH = {m: imports_of(m, p) for m, p in MODULES.items()}


def test_every_module_has_a_layer() -> None:
    unknown = {m for m in MODULES if layer_of(m) not in ALLOWED}
    assert not unknown, f"modules outside every layer: {sorted(unknown)}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_only_go_down(module: str) -> None:
    layer = layer_of(module)
    bad = []
    for target in GRAPH[module]:
        top = target.split(".")[0]
        if top in PACKAGES:
            if target in MODULES and layer_of(target) not in ALLOWED[layer]:
                bad.append(f"{target} ({layer_of(target)})")
        elif layer in PURE_LAYERS and top in IMPURE:
            bad.append(f"{target} (I/O in the pure {layer} layer)")
        if top == "importlib" and module not in IMPORTLIB_ALLOWED:
            bad.append("importlib (imports are plain statements)")
    assert not bad, f"{module} ({layer}) imports {', '.join(sorted(bad))}"


def test_no_import_cycle() -> None:
    internal = {m: {t for t in ts if t in MODULES and t != m} for m, ts in GRAPH.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for t in sorted(internal[m]):
            if state.get(t) == 1:
                return [*stack[stack.index(t) :], t]
            if t not in state and (cycle := visit(t)) is not None:
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(internal):
        if m not in state and (cycle := visit(m)) is not None:
            pytest.fail("import cycle: " + " -> ".join(cycle))


def _loaded_after(code: str) -> list[str]:
    r = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys\nprint(' '.join(sorted(sys.modules)))"],
        capture_output=True, text=True, cwd=REPO, timeout=120, check=True,
    )  # fmt: skip
    return r.stdout.split()


def test_loading_a_fleet_file_imports_neither_zenoh_nor_cflib() -> None:
    loaded = _loaded_after(
        "from station.config import load_fleet\nload_fleet('configs/fleet.yaml')\n"
        "load_fleet('configs/crazyflie.yaml')"
    )
    heavy = [m for m in loaded if m.split(".")[0] in ("zenoh", "cflib", "mcap", "drones")]
    assert heavy == []


def test_a_drone_worker_does_not_load_the_synthesis_stack() -> None:
    """The simulator, radio and motion-capture workers use the flatness map, not the laws'
    synthesis: ``station.control`` loads its names on first use, so a worker process does not
    import scipy's optimizers (with them a simulator process took ~1.1 s to import, ~0.45 s
    without, on this machine)."""
    loaded = _loaded_after("import drones.simproc, drones.radio, drones.mocap")
    assert "station.control.flat" in loaded
    heavy = [m for m in loaded if m in ("station.control.synthesis", "station.control.mpc",
                                        "scipy.optimize", "scipy.spatial", "daqp")]  # fmt: skip
    assert heavy == []


def test_offline_analysis_never_loads_the_runtime() -> None:
    loaded = _loaded_after(
        "import station.analysis.logs, station.analysis.summary, station.analysis.check\n"
        "import station.analysis.plots, station.analysis.paper"
    )
    assert [m for m in loaded if m.startswith("station.runtime")] == []
