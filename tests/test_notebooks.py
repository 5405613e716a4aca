"""Execute the notebooks end to end with tiny budgets (``SB3_BATCHIRL_NOTEBOOK_FAST=1``), as a reader would."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
if importlib.util.find_spec("ipykernel") is None:
    pytest.skip("ipykernel is not installed: pip install 'sb3_batchirl[notebooks]'", allow_module_level=True)

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"


def _execute(name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> object:
    # The kernel inherits this environment: tiny budgets, and this checkout first on its path.
    monkeypatch.setenv("SB3_BATCHIRL_NOTEBOOK_FAST", "1")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(
        notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    return notebook


def _outputs(notebook: object) -> tuple[str, int]:
    text, images = [], 0
    for cell in notebook.cells:  # type: ignore[attr-defined]
        for output in cell.get("outputs", []):
            text.append(output.get("text", ""))
            images += "image/png" in output.get("data", {})
    return "".join(text), images


@pytest.mark.parametrize("name", ["quickstart.ipynb", "clinical.ipynb"])
def test_notebooks_are_stored_without_outputs(name: str) -> None:
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(notebook)
    for cell in notebook.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, "strip outputs before committing"


@pytest.mark.slow
def test_quickstart_notebook_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    text, images = _outputs(_execute("quickstart.ipynb", tmp_path, monkeypatch))
    assert "IRL iteration 1" in text and "PPO on R_w" in text and "PPO on true reward" in text
    assert images == 1, "the learned-reward plot"


@pytest.mark.slow
def test_clinical_notebook_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    if importlib.util.find_spec("icu_sepsis") is None:  # found, not imported: it imports the legacy gym
        pytest.skip("icu-sepsis is not installed: pip install --no-deps icu-sepsis")
    text, images = _outputs(_execute("clinical.ipynb", tmp_path, monkeypatch))
    assert "survival within 20 blocks: clinicians" in text and "BatchIRL         survival" in text
    assert images == 1, "reward against platelets, mean BP and heart rate"
