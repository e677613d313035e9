"""The notebooks are committed with their outputs, from one run top to bottom at their default
sizes (a user opening one on GitHub sees its figures and tables), and they run top to bottom
(nbclient) at small sizes: a cell overriding the size parameters is injected after the cell
tagged ``parameters``. The run executes a copy in memory; the committed file is never rewritten.

To refresh the stored outputs after editing a notebook, run it at its defaults with the kernel's
own (inline) matplotlib backend, e.g. ``jupyter nbconvert --to notebook --execute --inplace
notebooks/NAME.ipynb`` with ``MPLBACKEND`` unset, from a scratch folder (the notebooks write
their files into the working folder)."""

import os
import pathlib
import re

import pytest

pytestmark = pytest.mark.slow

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
MAX_BYTES = 1_500_000  # a stored notebook, outputs included
# A cell that draws a figure (and so must show it as a PNG).
FIGURE = re.compile(r"\bplt\.(subplots|figure|show)\(")
# The machine's own folders: a stored output names paths relative to the working folder only.
MACHINE_PATH = re.compile(r"/tmp/|/var/folders/|/home/|/root/|/Users/|\b[A-Za-z]:\\")


def _outputs_text(cell):
    """The text of a code cell's outputs (streams, tracebacks, text/plain; no images)."""
    parts = []
    for o in cell.get("outputs", []):
        if o.get("output_type") == "stream":
            parts.append(o.get("text", ""))
        elif o.get("output_type") == "error":
            parts.extend(o.get("traceback", []))
        else:
            parts.append(str(o.get("data", {}).get("text/plain", "")))
    return "".join(parts)


def _check_outputs(nb, name):
    """No error, a PNG for every figure, no progress bars, no machine paths, counts 1..n."""
    code = [c for c in nb.cells if c.cell_type == "code"]
    counts = [c.execution_count for c in code]
    assert counts == list(range(1, len(code) + 1)), f"{name}: not run top to bottom: {counts}"
    for k, c in enumerate(code):
        where = f"{name}, code cell {k + 1}"
        outputs = c.get("outputs", [])
        errors = [o for o in outputs if o.get("output_type") == "error"]
        assert not errors, f"{where}: {errors[0].get('ename')}: {errors[0].get('evalue')}"
        if FIGURE.search(c.source):
            assert any("image/png" in o.get("data", {}) for o in outputs), f"{where}: no figure"
        text = _outputs_text(c)
        assert "\r" not in text, f"{where}: a progress bar in the outputs"
        found = MACHINE_PATH.search(text)
        assert found is None, f"{where}: a path of this machine in the outputs: {found.group()}"


def _kernel_env():
    # The persistent cache comes with the environment (conftest.py). The kernel's own matplotlib
    # backend (inline), as for the committed outputs: each figure comes back as a PNG.
    env = dict(os.environ, JAX_ENABLE_X64="1")
    env.pop("MPLBACKEND", None)
    return env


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
    before = (NOTEBOOKS / name).read_bytes()
    nb = _run(name, tmp_path)
    _check_outputs(nb, name)
    assert (NOTEBOOKS / name).read_bytes() == before  # the committed file is left as it is


@pytest.mark.parametrize("name", sorted(OVERRIDES))
def test_notebook_is_committed_with_outputs(name):
    path = NOTEBOOKS / name
    assert path.stat().st_size < MAX_BYTES, f"{name}: {path.stat().st_size} bytes stored"
    nb = nbformat.read(path, as_version=4)
    _check_outputs(nb, name)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert any(c.get("outputs") for c in code), f"{name}: committed without outputs"
    for k, c in enumerate(code):
        streams = [o for o in c.get("outputs", []) if o.get("output_type") == "stream"]
        assert all(o.get("name") == "stdout" for o in streams), (
            f"{name}, code cell {k + 1}: stderr (warnings, progress) in the stored outputs"
        )
        assert "execution" not in c.metadata, f"{name}, code cell {k + 1}: timing metadata stored"
