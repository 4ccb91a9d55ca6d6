"""The notebooks run top to bottom (tiny parameters) and are committed without outputs."""

import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
TINY = "POPULATION = 8\nGENERATIONS = 2\nEPISODE_SECONDS = 2.0\n"
PARAMETERS = {
    "01_quickstart": TINY + "RENDER_SECONDS = 1.0",
    "02_damage_and_recovery": TINY + "RECOVERY_RUNS = 2\nJOINT = 'knee_front_left'",
    "03_paper_table2": "BUDGET = 'small'\nSMALL = dict(population=8, generations=2, episode_seconds=2.0, recovery_runs=2)",
}
WRITES = {"01_quickstart": "quickstart_gait.gif", "02_damage_and_recovery": "damage_frames.png"}


def test_every_notebook_is_tested_and_stripped():
  assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == sorted(PARAMETERS)
  for path in NOTEBOOKS.glob("*.ipynb"):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
      if cell.cell_type == "code":
        assert cell.outputs == [] and cell.execution_count is None, f"{path.name} has outputs"
    tagged = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1, f"{path.name} needs exactly one cell tagged 'parameters'"


@pytest.mark.parametrize("name", sorted(PARAMETERS))
def test_notebook_runs(name, tmp_path):
  nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
  i = next(k for k, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", []))
  nb.cells.insert(i + 1, nbformat.v4.new_code_cell(PARAMETERS[name]))
  NotebookClient(nb, timeout=900, kernel_name="python3",
                 resources={"metadata": {"path": str(tmp_path)}}).execute()  # raises on any cell error
  text = "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
  assert "Traceback" not in text
  if name in WRITES:
    assert (tmp_path / WRITES[name]).stat().st_size > 1000, text[-2000:]
  if name == "03_paper_table2":
    assert "budget: small" in text
    html = "".join(str(o.get("data", {})) for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "knee_rear_left" in html  # the table's last row was displayed
