"""notebooks/quickstart.ipynb: committed with its figures only, and executes top to bottom with this interpreter."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOK = ROOT / "notebooks" / "quickstart.ipynb"
CELL_TIMEOUT_S = 120
NOTEBOOK_BUDGET_S = 180  # the notebook takes under a minute on 2 shared cores; this only catches gross slow-downs
FIGURE_CELLS = 2  # the weights figure and the learning curve: committed as PNG, so that a code host shows them
MAX_FIGURE_BYTES = 150_000  # each, base64 included


def private_python3_kernel(directory: Path) -> Path:
    """A ``python3`` kernelspec that runs ``sys.executable`` (the venv under test), whatever is installed elsewhere."""
    spec_dir = directory / "kernels" / "python3"
    spec_dir.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (test)",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    return directory


def test_notebook_is_committed_with_its_figures_only():
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(notebook)
    figures = 0
    for index, cell in enumerate(notebook.cells):
        if cell.cell_type != "code":
            continue
        assert cell.execution_count is None, f"cell {index} has an execution count: clear it"
        for output in cell.outputs:  # a figure, nothing else: no text, no paths of the machine that ran it
            assert output.output_type == "display_data", f"cell {index} keeps a {output.output_type} output"
            assert set(output.data) == {"image/png", "text/plain"}, f"cell {index} keeps {sorted(output.data)}"
            assert len(output.data["image/png"]) < MAX_FIGURE_BYTES, f"cell {index}'s figure is too large"
            figures += 1
    assert figures == FIGURE_CELLS
    assert notebook.metadata.kernelspec.name == "python3"
    # it runs from an installed package: no path of the checkout is put on sys.path
    code = "\n".join(cell.source for cell in notebook.cells if cell.cell_type == "code")
    assert "sys.path" not in code and "from torchrl_srpo.recipes import ppo_srpo" in code


@pytest.mark.slow
def test_quickstart_executes(tmp_path, monkeypatch):
    # JUPYTER_PATH comes first in the kernelspec search path: the kernel is this interpreter.
    monkeypatch.setenv("JUPYTER_PATH", str(private_python3_kernel(tmp_path / "jupyter")))
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    notebook.cells.insert(0, nbformat.v4.new_code_cell("import sys; print(sys.executable)"))  # in memory only
    client = NotebookClient(
        notebook,
        kernel_name="python3",
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(NOTEBOOK.parent)}},
    )
    start = time.perf_counter()
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on any error
    elapsed = time.perf_counter() - start

    assert notebook.cells[0].outputs[0]["text"].strip() == sys.executable
    code_cells = [cell for cell in notebook.cells if cell.cell_type == "code"]
    images = [out for cell in code_cells for out in cell.outputs if "image/png" in out.get("data", {})]
    assert len(images) >= 2, "expected the weights figure and the learning curve"
    text = "".join(out.get("text", "") for cell in code_cells for out in cell.outputs)
    assert "weights sum to one per trajectory: True" in text
    assert "total shaping per trajectory = lambda g_i: True" in text
    assert "PPO+SRPO on acc: 32,000 frames" in text  # the recipe's ACC default
    assert "fraction of the oracle's return" in text
    if elapsed > NOTEBOOK_BUDGET_S:
        pytest.fail(f"the notebook took {elapsed:.0f} s (budget {NOTEBOOK_BUDGET_S} s)")
