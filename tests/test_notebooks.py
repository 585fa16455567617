"""Every notebook runs top to bottom (a fresh kernel each, as a user would) and draws."""

import glob
import os

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK_DIR = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "notebooks"
)
NOTEBOOKS = sorted(glob.glob(os.path.join(NOTEBOOK_DIR, "*.ipynb")))


def test_there_are_five_notebooks():
    names = [os.path.basename(p) for p in NOTEBOOKS]
    assert names == ["01_reproduce_paeme2011.ipynb", "02_fit_a_patient.ipynb",
                     "03_cohort_and_sensitivity.ipynb", "04_explore.ipynb",
                     "05_atria_and_valves.ipynb"]  # fmt: skip


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_committed_without_outputs(path):
    book = nbformat.read(path, as_version=4)
    nbformat.validate(book)
    for cell in book.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, cell.source[:60]


# the default suite runs the explorer (04, ~20 s); the others (01 ~45 s, 02 ~130 s, 03
# ~250 s, 05 ~60 s) run in the slow suite, their computations and figures tested
# in-process (test_cli's reproduce, test_fit, test_cohort, test_sensitivity,
# test_figures_family)
HEAVY = ("01_reproduce_paeme2011.ipynb", "02_fit_a_patient.ipynb",
         "03_cohort_and_sensitivity.ipynb", "05_atria_and_valves.ipynb")  # fmt: skip
EXECUTED = [pytest.param(p, marks=pytest.mark.slow) if os.path.basename(p) in HEAVY else p
            for p in NOTEBOOKS]  # fmt: skip


@pytest.mark.parametrize("path", EXECUTED, ids=os.path.basename)
def test_notebook_executes_and_draws(path):
    book = nbformat.read(path, as_version=4)
    client = NotebookClient(book, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": NOTEBOOK_DIR}})  # fmt: skip
    client.execute()  # raises CellExecutionError, with the cell and traceback, on any error
    images = [o for c in book.cells if c.cell_type == "code" for o in c.outputs
              if "image/png" in o.get("data", {})]  # fmt: skip
    assert images, f"{os.path.basename(path)} drew no figure"
