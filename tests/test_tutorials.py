"""Every tutorial notebook runs top to bottom in a fresh ``python3`` kernel without an error.

The kernel is this interpreter (jupyter_client starts ``python`` kernelspecs with
``sys.executable``), so the notebooks see the same installed packages as the tests. Budgets
come from ``MICROTRAFFIC_TUTORIAL_BUDGET`` (1: the small CI budget); outputs go to a temporary
``MICROTRAFFIC_TUTORIAL_OUT``. Each notebook ends with a cell asserting its result.
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
import subprocess
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = ROOT / "tutorials"
NOTEBOOKS = sorted(TUTORIALS.glob("*.ipynb"))
HEAVY = "microtraffic-heavy-vehicles"
CELL_TIMEOUT = 300  # seconds per cell
NEEDS_HEAVY = {"04_cars_and_trucks.ipynb"}


def _installed(dist: str) -> bool:
    try:
        md.distribution(dist)
    except md.PackageNotFoundError:
        return False
    return True


def _pip(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", "-q", *args],
                   check=True)


@pytest.fixture
def heavy_vehicles():
    """The plugin package notebook 04 needs; installed for the test if it is missing."""
    added = not _installed(HEAVY)
    if added:
        _pip("install", "--no-deps", "--no-build-isolation", "--no-index", "-e",
             str(ROOT / "plugins" / HEAVY))
        importlib.invalidate_caches()
    yield
    if added:
        _pip("uninstall", "-y", HEAVY)
        importlib.invalidate_caches()


def test_the_tutorial_set_is_complete_and_well_formed():
    names = [p.name for p in NOTEBOOKS]
    assert names == ["01_a3c_from_parts.ipynb", "02_roundabout_parameter_sharing.ipynb",
                     "03_driving_styles.ipynb", "04_cars_and_trucks.ipynb",
                     "05_write_your_own_plugin.ipynb", "06_bring_your_own_algorithm.ipynb"]
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        assert nb.nbformat == 4
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code and "assert " in code[-1].source, f"{path.name}: last cell asserts nothing"
        assert all(not c.get("outputs") for c in code), f"{path.name}: stored outputs"
        assert "__main__" not in "".join(c.source for c in code), path.name
        assert "lambda" not in "".join(c.source for c in code), path.name  # factories pickle


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch, request):
    if path.name in NEEDS_HEAVY:
        request.getfixturevalue("heavy_vehicles")
    monkeypatch.setenv("MICROTRAFFIC_TUTORIAL_BUDGET", "1")
    monkeypatch.setenv("MICROTRAFFIC_TUTORIAL_OUT", str(tmp_path))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=CELL_TIMEOUT, kernel_name="python3",
        resources={"metadata": {"path": str(TUTORIALS)}},
    )
    try:
        client.execute()
    except nbclient.exceptions.CellExecutionError as err:
        pytest.fail(f"{path.name} failed:\n{err}", pytrace=False)
