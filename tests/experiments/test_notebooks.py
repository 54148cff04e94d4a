"""The notebooks run top to bottom with small settings, and match their generator."""

from pathlib import Path

import nbformat
import pytest

NB_DIR = Path(__file__).resolve().parents[2] / "notebooks"
NAMES = ("01_mission_step_by_step.ipynb", "02_monte_carlo.ipynb", "03_alpha_sweep.ipynb")


def test_notebooks_are_those_of_the_generator_without_outputs():
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_notebooks", NB_DIR / "make_notebooks.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert tuple(gen.NOTEBOOKS) == NAMES
    for name, build in gen.NOTEBOOKS.items():
        stored = nbformat.read(NB_DIR / name, as_version=4)
        want = build()
        assert [c.source for c in stored.cells] == [c.source for c in want.cells], name
        for cell in stored.cells:
            if cell.cell_type == "code":
                assert cell.outputs == [] and cell.execution_count is None, name


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs_with_small_settings(name, tmp_path, monkeypatch):
    from nbclient import NotebookClient

    monkeypatch.setenv("JAXSLAM_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NB_DIR / name, as_version=4)
    client = NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors
    # each notebook ends with checks of its own result, which print this when they hold
    last = [c for c in nb.cells if c.cell_type == "code"][-1]
    text = "".join(o.get("text", "") for o in last.outputs if o.output_type == "stream")
    assert "CHECK OK" in text, text
