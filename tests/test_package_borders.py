"""DESIGN section 2's package borders, checked on the source (every import, also inside functions).

| package | may import |
| protocol | nothing of ours |
| firmware_sim | protocol |
| groundstation | protocol |
| hil | protocol, groundstation (offline runner only), firmware_sim (launch only, as a process) |
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("protocol", "firmware_sim", "groundstation", "hil")
ALLOWED: dict[str, set[str]] = {
    "protocol": {"protocol"},
    "firmware_sim": {"protocol", "firmware_sim"},
    "groundstation": {"protocol", "groundstation"},
    "hil": {"protocol", "hil"},
}
#: The offline runner and its evaluation tooling: the hil modules that may import the ground station.
HIL_OFFLINE_RUNNER = {"runner", "paper", "cmd_run", "cmd_paper", "evaluation"}


def _imports(path: Path) -> set[str]:
    """Top-level package names of our packages that ``path`` imports, anywhere in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found.update(n.split(".")[0] for n in names if n.split(".")[0] in OURS)
    return found


def _modules() -> list[tuple[str, Path]]:
    out = []
    for pkg in OURS:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if "generated" in path.parts:  # mavgen output imports only pymavlink
                continue
            out.append((pkg, path))
    return out


@pytest.mark.parametrize(
    ("pkg", "path"), _modules(), ids=lambda v: str(v.relative_to(ROOT)) if isinstance(v, Path) else v
)
def test_imports_stay_inside_the_borders(pkg: str, path: Path) -> None:
    allowed = set(ALLOWED[pkg])
    if pkg == "hil" and path.stem in HIL_OFFLINE_RUNNER:
        allowed.add("groundstation")
    crossing = _imports(path) - allowed
    assert not crossing, (
        f"{path.relative_to(ROOT)} imports {sorted(crossing)} (DESIGN section 2 allows {sorted(allowed)})"
    )


def test_the_border_check_sees_an_import_inside_a_function(tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text(
        "def f():\n    from groundstation.missions import load_mission\n    import hil.plant\n",
        encoding="utf-8",
    )
    assert _imports(src) == {"groundstation", "hil"}


def test_the_plant_and_launcher_processes_load_no_ground_station_code() -> None:
    # At run time too: importing the plant node, the plant command (and reading a mission's
    # scenario with it) and the launcher must not pull the ground station in transitively.
    code = (
        "import sys\n"
        "import hil.launcher, hil.plant_node, hil.vlink, hil.cmd_plant, hil.cmd_up\n"
        "from protocol.vehicle import load_vehicle\n"
        "hil.cmd_plant.scenario_from_mission('sine', load_vehicle(), 0)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('groundstation', 'firmware_sim')))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert done.stdout.strip() == "[]", done.stdout
