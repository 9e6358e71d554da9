"""Executes every notebook top to bottom (small settings, CPU) in a temp copy."""

import os
import pathlib
import shutil

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_notebooks_are_stripped():
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, (
                    f"{path.name}: outputs not stripped")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    work = tmp_path / "notebooks"
    work.mkdir()
    shutil.copy(path, work / path.name)
    # The kernel inherits this environment (conftest.py set MENAGERIE_ROOT, XLA_FLAGS,
    # JAX_PLATFORMS, the compile cache); make it import this checkout of shc/configs.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # The notebooks look for runs/ and policies/ at the checkout's root (the folder above
    # notebooks/ holding configs/g1.py); here none: notebook 02's demo path, notebook
    # 03's scripted references.
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "g1.py").write_text("# marks the checkout root\n")
    monkeypatch.delenv("SHC_RUNS", raising=False)
    monkeypatch.delenv("SHC_POLICIES", raising=False)
    monkeypatch.delenv("SHC_FIG_DIR", raising=False)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    nb = nbformat.read(work / path.name, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(work)}})
    client.execute()  # raises CellExecutionError on the first failing cell
    figs = list((work / "figures").glob("**/*.png"))
    assert figs, f"{path.name} saved no figure"
    text = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    if path.stem.startswith("02"):
        assert f"No runs under {tmp_path / 'runs'}" in text, text[-2000:]
    if path.stem.startswith("03"):
        assert f"no {tmp_path / 'policies'}/ folder" in text, text[-2000:]
