"""The measurement model (hexcal.model) is a layer below the solvers: it imports none of its users."""

import ast
import importlib.util
import pathlib
import subprocess
import sys

import pytest

#: The packages and modules built on the model; hexcal.model must import none of them, even lazily.
USERS = ("calibration", "analysis", "design", "simulation", "validate", "crossval", "reproduce", "report", "cli")

MODEL = pathlib.Path(importlib.util.find_spec("hexcal.model").origin).parent


def _imported(path: pathlib.Path) -> set[str]:
    """Every hexcal module ``path`` imports, at the top or inside a function, as an absolute name."""
    package = ["hexcal", "model"]
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)
    return {n for n in names if n.split(".")[0] == "hexcal"}


def _users(names) -> set[str]:
    return {n for n in names if len(n.split(".")) > 1 and n.split(".")[1] in USERS}


def test_the_scan_sees_relative_and_lazy_imports(tmp_path):
    module = tmp_path / "probe.py"
    module.write_text("from ..calibration import ml\n\ndef f():\n    from ..simulation import simulate\n"
                      "    import hexcal.design\n")
    assert _users(_imported(module)) == {"hexcal.calibration", "hexcal.calibration.ml", "hexcal.simulation",
                                         "hexcal.simulation.simulate", "hexcal.design"}


@pytest.mark.parametrize("path", sorted(MODEL.glob("*.py")), ids=lambda p: p.name)
def test_no_model_module_imports_a_user(path):
    assert _users(_imported(path)) == set()


def test_importing_the_model_loads_no_user():
    modules = " ".join(f"hexcal.model.{p.stem}" for p in sorted(MODEL.glob("*.py")) if p.stem != "__init__")
    code = f"import sys, {modules.replace(' ', ', ')}; print(' '.join(sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.split()
    assert "hexcal.model.evaluation" in loaded
    assert _users(loaded) == set()


def test_analysis_design_and_simulation_load_no_solver():
    """They use the model, not the calibration package."""
    code = "import sys, hexcal.analysis, hexcal.design, hexcal.simulation; print(' '.join(sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.split()
    assert "hexcal.model.information" in loaded
    assert not [m for m in loaded if m.startswith("hexcal.calibration")]
