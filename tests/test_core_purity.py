"""The house keeps its floors: pure cores import no I/O library, and no package imports one above it.

fleet                                   (top: one run in-process, a fleet of processes, studies)
vehicle_agent   plant   recordings      (the controller, the simulated boat, the record)
vessel_models                           (what a hull type is)
bridge                                  (wire formats, transports, strict config loading)
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IO_LIBRARIES = ("zenoh", "pymavlink", "mcap", "rerun", "matplotlib")
PROJECT = ("fleet", "vehicle_agent", "plant", "recordings", "vessel_models", "bridge")

# what each package may import of the project (besides itself)
ALLOWED = {
    "bridge": set(),
    "vessel_models": {"bridge"},
    "vehicle_agent": {"vessel_models", "bridge"},
    "plant": {"vessel_models", "bridge"},
    "recordings": {"bridge"},
    "fleet": {"vehicle_agent", "plant", "recordings", "vessel_models", "bridge"},
}

# the pure cores: importing them pulls in no I/O library and no other package of the project
# than the ones named (the vessel model for both, nothing for the model itself)
PURE = {
    "vehicle_agent.core, vehicle_agent.core.allocation, vehicle_agent.core.controller": {"vessel_models"},
    "plant.dynamics, plant.hull": {"vessel_models"},
    "vessel_models.model": set(),
}


@pytest.mark.process
@pytest.mark.parametrize("modules", list(PURE))
def test_cores_import_nothing_with_io(modules):
    own = {m.strip().split(".")[0] for m in modules.split(",")}
    forbidden = set(IO_LIBRARIES) | (set(PROJECT) - own - PURE[modules])
    code = (
        "import sys\n"
        f"import {modules}\n"
        f"bad = [m for m in sys.modules if m.split('.')[0] in {sorted(forbidden)!r}]\n"
        "print(','.join(sorted(bad)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == ""


def _project_imports(path: Path) -> set[str]:
    """Top-level project packages a file imports, wherever in the file (function bodies too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found.update(n.split(".")[0] for n in names if n.split(".")[0] in PROJECT)
    return found


def test_no_package_imports_one_above_it():
    wrong = []
    for package, allowed in ALLOWED.items():
        files = sorted((ROOT / package).rglob("*.py"))
        assert files, f"no package {package}"
        for path in files:
            for imported in _project_imports(path) - allowed - {package}:
                wrong.append(f"{path.relative_to(ROOT)} imports {imported}")
    assert wrong == []


@pytest.mark.process
def test_the_hull_process_does_not_import_the_launcher():
    code = (
        "import sys, plant.sitl\n"
        "print(','.join(sorted({m.split('.')[0] for m in sys.modules} & {'fleet', 'vehicle_agent'})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == ""
