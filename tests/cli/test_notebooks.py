"""The notebooks run top to bottom (tiny parameters) and are committed without outputs."""

import json
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[2] / "notebooks"
TINY = "POPULATION = 8\nGENERATIONS = 2\nEPISODE_SECONDS = 2.0\n"
PARAMETERS = {
    "01_quickstart": TINY + "RENDER_SECONDS = 1.0",
    "02_damage_and_recovery": TINY + "RECOVERY_RUNS = 2\nJOINT = 'knee_front_left'",
    "03_paper_table2": "BUDGET = 'small'\nSMALL = dict(population=8, generations=2, episode_seconds=2.0, recovery_runs=2)",
}
FOLDER_NOTEBOOK = "04_results_folder"  # opens a folder the command line made: the session's pipeline run
WRITES = {"01_quickstart": "quickstart_gait.gif", "02_damage_and_recovery": "damage_frames.png"}


def test_every_notebook_is_tested_and_stripped():
  assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == sorted([*PARAMETERS, FOLDER_NOTEBOOK])
  for path in NOTEBOOKS.glob("*.ipynb"):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
      if cell.cell_type == "code":
        assert cell.outputs == [] and cell.execution_count is None, f"{path.name} has outputs"
    tagged = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1, f"{path.name} needs exactly one cell tagged 'parameters'"


def execute(name: str, parameters: str, folder) -> tuple:
  """Runs notebook ``name`` with ``parameters`` after its parameters cell, in ``folder``;
  returns the notebook and its printed text."""
  nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
  i = next(k for k, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", []))
  nb.cells.insert(i + 1, nbformat.v4.new_code_cell(parameters))
  NotebookClient(nb, timeout=900, kernel_name="python3",
                 resources={"metadata": {"path": str(folder)}}).execute()  # raises on any cell error
  return nb, "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)


@pytest.mark.slow
def test_the_results_folder_notebook_opens_a_folder_made_by_the_command_line(pipeline_run, tmp_path):
  _, text = execute(FOLDER_NOTEBOOK, f"FOLDER = {str(pipeline_run)!r}\nDAMAGE = 'lost:5'", tmp_path)
  row = next(r for r in json.loads((pipeline_run / "summary.json").read_text())["table2"] if r["damage"] == "lost:5")
  assert "Traceback" not in text and "pipeline: population 8 x 4 generations" in text
  assert f"the runs: {row['run_distances_x']}" in text


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(PARAMETERS))
def test_notebook_runs(name, tmp_path):
  nb, text = execute(name, PARAMETERS[name], tmp_path)
  assert "Traceback" not in text
  if name in WRITES:  # into the temp folder it names, not the folder it runs in (the repository's notebooks/)
    written = pathlib.Path(next(line.split(" ", 1)[1] for line in text.splitlines() if line.startswith("wrote ")))
    assert written.name == WRITES[name] and written.stat().st_size > 1000, text[-2000:]
    assert not any(tmp_path.iterdir())
  if name == "03_paper_table2":
    assert "budget: small" in text
    html = "".join(str(o.get("data", {})) for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "knee_rear_left" in html  # the table's last row was displayed
