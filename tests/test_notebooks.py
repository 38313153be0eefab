"""Executes the notebooks headless (nbclient) at scale 'tiny' so they cannot rot."""

import os
import time

import nbformat
import pytest
from nbclient import NotebookClient

HERE = os.path.dirname(os.path.abspath(__file__))
EXP = os.path.join(os.path.dirname(HERE), "experiments")


def _execute(name, tmp_path, timeout, monkeypatch):
  nb = nbformat.read(os.path.join(EXP, name), as_version=4)
  monkeypatch.setenv("MAMBAKD_NOTEBOOK_SCALE", "tiny")
  monkeypatch.setenv("MAMBAKD_NOTEBOOK_WORKDIR", str(tmp_path / "work"))
  client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                          resources={"metadata": {"path": EXP}})
  t0 = time.time()
  client.execute()
  return nb, time.time() - t0


def _outputs(nb):
  return "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))


def test_notebooks_are_valid_v4():
  for name in ("quickstart.ipynb", "distillation_explained.ipynb"):
    nb = nbformat.read(os.path.join(EXP, name), as_version=4)
    nbformat.validate(nb)
    assert nb.nbformat == 4
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")   # stored without outputs


def test_distillation_explained_executes(tmp_path, monkeypatch):
  nb, _ = _execute("distillation_explained.ipynb", tmp_path, 600, monkeypatch)
  text = _outputs(nb)
  assert "inside GT boxes" in text and "|I_common|" in text
  assert os.path.isfile(tmp_path / "work" / "box_aware_selection.png")


@pytest.mark.slow
def test_quickstart_executes(tmp_path, monkeypatch):
  """Trains a tiny teacher and distils a student: compile-bound, minutes on a 2-core CPU."""
  nb, seconds = _execute("quickstart.ipynb", tmp_path, 1200, monkeypatch)
  print(f"quickstart executed in {seconds:.0f} s")
  text = _outputs(nb)
  assert "teacher:" in text and "student:" in text and "mAP" in text
  assert os.path.isfile(tmp_path / "work" / "bev_student.png")
