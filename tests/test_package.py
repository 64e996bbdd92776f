"""The root package: lazy, yet every public name reachable from it."""

import subprocess
import sys
from pathlib import Path

import pytest

import hexcal


def _loaded_after(statement: str) -> set[str]:
    """The hexcal modules a fresh interpreter has loaded after running ``statement``."""
    code = f"import sys; {statement}; print(' '.join(m for m in sys.modules if m.startswith('hexcal')))"
    return set(subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                              text=True).stdout.split())


def test_importing_a_leaf_module_loads_nothing_else():
    assert _loaded_after("import hexcal.rotation") == {"hexcal", "hexcal.rotation"}


def test_a_root_name_loads_its_module_on_first_use():
    loaded = _loaded_after("import hexcal; hexcal.Geometry")
    assert "hexcal.geometry" in loaded
    assert "hexcal.calibration" not in loaded


@pytest.mark.parametrize("name", hexcal.__all__)
def test_every_public_name_resolves_to_its_definition(name):
    value = getattr(hexcal, name)
    assert getattr(value, "__name__", name) == name or name.isupper()


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'calibrat'"):
        hexcal.calibrat  # noqa: B018


def test_a_command_line_calibration_without_trackers_never_imports_scipy(tmp_path):
    """scipy takes half a second to import, ten times the calibration itself: ``hexcal calibrate`` of the
    paper's example (no trackers, a near start) must not pay for it."""
    examples = Path(__file__).parent.parent / "examples"
    arguments = ["calibrate", str(examples / "freehex_start.toml"), str(examples / "freehex_paper.csv"),
                 "--free", "base,platform", "-o", str(tmp_path / "out.toml"), "--quiet"]
    code = (f"import sys; from hexcal.cli import main; code = main({arguments!r}); "
            "print(code, any(m == 'scipy' or m.startswith('scipy.') for m in sys.modules))")
    printed = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.split()
    assert printed == ["0", "False"] and (tmp_path / "out.toml").exists()
