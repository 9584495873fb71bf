"""The ablation notebooks run headless at tiny size (STORM_JAX_NOTEBOOK_SIZE=tiny), without errors,
and produce their tables (markdown output and CSV files) and figures (image/png outputs).

Each runs in a fresh "python3" kernel of this interpreter: about a minute each on a 2-core CPU,
most of it compiling two MJX closed loops.
"""

import csv
import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"

# notebook -> (CSV tables it writes, header of its first column)
EXPECTED = {
    "sampling_ablation.ipynb": {"planar_sampling": "strategy", "panda_sampling": "variant"},
    "covariance_and_costs_ablation.ipynb": {"panda_ablation": "variant"},
    "controllers_comparison.ipynb": {"controllers": "controller"},
}
# rows of a tiny run's table where it is not 2 variants: 3 controllers on the MJX plant
TINY_ROWS = {"controllers": 3}


def _outputs(notebook):
    for cell in notebook.cells:
        yield from cell.get("outputs", [])


def test_notebooks_are_committed_without_outputs():
    for name in EXPECTED:
        notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
        nbformat.validate(notebook)
        assert not list(_outputs(notebook)), f"{name}: clear the outputs before committing"
        assert "STORM_JAX_NOTEBOOK_SIZE" in notebook.cells[1].source  # the parameter cell reads the size
        assert "xla_cpu_use_fusion_emitters" in notebook.cells[1].source


@pytest.mark.slow  # an end-to-end run: the slow tier (.ci/run's third step, pytest -m slow)
@pytest.mark.parametrize("name", list(EXPECTED))
def test_notebook_runs_at_tiny_size(name, tmp_path, monkeypatch):
    output = tmp_path / "tables"
    monkeypatch.setenv("STORM_JAX_NOTEBOOK_SIZE", "tiny")
    monkeypatch.setenv("STORM_JAX_NOTEBOOK_OUTPUT", str(output))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    notebook.cells.append(nbformat.v4.new_code_cell("import sys; print('KERNEL', sys.executable)"))
    client = nbclient.NotebookClient(notebook, kernel_name="python3", timeout=None,
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()  # raises CellExecutionError on the first failing cell

    outputs = list(_outputs(notebook))
    assert not [o for o in outputs if o.output_type == "error"]
    kernel_line = [o.text for o in outputs if o.output_type == "stream" and "KERNEL" in o.text]
    assert kernel_line and os.path.realpath(kernel_line[0].split()[-1]) == os.path.realpath(sys.executable)

    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 2, f"{name}: expected figures, got {len(images)} image outputs"
    markdown = "\n".join(o.data["text/markdown"] for o in outputs if "text/markdown" in o.get("data", {}))
    for table, first_column in EXPECTED[name].items():
        assert f"| {first_column} | " in markdown, f"{name}: no {table} table in the outputs"
        with open(output / f"{table}.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))
        expected_rows = TINY_ROWS.get(table, 2)
        assert len(rows) == expected_rows, f"{table}: tiny runs give {expected_rows} rows, got {len(rows)}"
        assert all(0.0 <= float(row["success_rate"]) <= 1.0 for row in rows)
    if name == "controllers_comparison.ipynb":
        with open(output / "controllers.csv", newline="") as handle:
            compared = list(csv.DictReader(handle))
        assert [(row["controller"], row["plant"]) for row in compared] == [
            ("MPC", "mjx"), ("resolved rate", "mjx"), ("OSC", "mjx")]
    if name == "sampling_ablation.ipynb":
        with open(output / "planar_sampling.csv", newline="") as handle:
            planar = list(csv.DictReader(handle))
        # even tiny, the planar episodes reach the goal without collisions
        assert all(float(row["success_rate"]) == 1.0 and int(row["collisions"]) == 0 for row in planar), planar
