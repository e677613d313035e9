"""The notebooks run top to bottom (nbclient), at small sizes: a cell overriding the size
parameters is injected after the cell tagged ``parameters``."""

import os
import pathlib

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
# The sizes and the episode configuration of tests/test_evaluation.py (150 steps, chunks of 4):
# with the kernel in float64 mode like the test process, the persistent XLA cache serves the
# programs compiled there.
OVERRIDES = {
    "01_api_tour.ipynb": "SEED = 1",
    "02_monte_carlo.ipynb": 'TRIALS = 2\nOBJECTS = ["gear"]\nSTEPS = 150',
    # Tiny: 16 renders of 96x128 rendered in the kernel, 20 steps of 4 crops; the network (2.6 M
    # parameters) learns nothing at this size, the notebook only has to run.
    "03_train_your_part.ipynb": (
        "IMAGE = (96, 128)\nCOUNT = 16\nSTEPS = 20\nBATCH = 4\nCROP = (48, 64)\n"
        "CALIB_COUNT = 8\nEVAL_COUNT = 8\nWORKERS = 0"
    ),
}


def _kernel_env():
    # The persistent cache comes with the environment (conftest.py).
    return dict(os.environ, MPLBACKEND="Agg", JAX_ENABLE_X64="1")


def _run(name, tmp_path):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    idx = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    assert idx, f"{name} has no cell tagged 'parameters'"
    nb.cells.insert(idx[0] + 1, nbformat.v4.new_code_cell(OVERRIDES[name]))
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute(env=_kernel_env())
    return nb


@pytest.mark.parametrize("name", sorted(OVERRIDES))
def test_notebook_runs_top_to_bottom(name, tmp_path):
    nb = _run(name, tmp_path)
    errors = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.get("output_type") == "error"
    ]
    assert not errors


@pytest.mark.parametrize("name", sorted(OVERRIDES))
def test_notebook_is_committed_with_outputs_cleared(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    for c in nb.cells:
        if c.cell_type == "code":
            assert c.outputs == [] and c.execution_count is None
