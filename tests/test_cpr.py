"""CPR equation and ranking, checked against a direct evaluation of the paper's formula."""

from __future__ import annotations

import pytest

from mambakd_jax.eval import cpr as cp

# The paper's compression table (latency ms, nuScenes mAP).
TEACHER = {"name": "teacher", "latency_ms": 199, "mAP": 60.68, "params_m": 23.52,
           "activations_m": 339.2}
STUDENTS = [{"name": f"student-{k}", "latency_ms": l, "mAP": m} for k, l, m in [
    ("a", 158, 56.70), ("b", 147, 54.76), ("c", 105, 53.73), ("d", 108, 58.54),
    ("e", 77, 54.50), ("f", 51, 50.73), ("g", 97, 57.48), ("h", 71, 54.56)]]


def test_formula():
  assert cp.cpr(108, 199, 58.54, 60.68) == pytest.approx(
      0.5 * (1 - 108 / 199) + 0.5 * (58.54 / 60.68) ** 3)
  assert cp.cpr(199, 199, 60.68, 60.68) == pytest.approx(0.5)
  assert cp.cpr(1e-9, 1, 0, 1) == pytest.approx(0.5)
  for bad in [(0, 1, 1, 1), (1, -1, 1, 1), (1, 1, -0.1, 1), (1, 1, 1, 0), (float("nan"), 1, 1, 1)]:
    with pytest.raises(ValueError):
      cp.cpr(*bad)


def test_ranking_selects_the_papers_students():
  ranked = cp.rank_students(TEACHER, STUDENTS)
  assert [r["rank"] for r in ranked] == list(range(1, 9))
  cprs = [r["cpr"] for r in ranked]
  assert cprs == sorted(cprs, reverse=True)
  for r in ranked:
    assert r["cpr"] == pytest.approx(
        0.5 * (1 - r["latency_ms"] / 199) + 0.5 * (r["mAP"] / 60.68) ** 3)
  assert {r["name"] for r in ranked[:3]} == {"student-d", "student-g", "student-h"}


def test_report():
  text = cp.cpr_report(TEACHER, STUDENTS, device="NVIDIA H100")
  lines = text.splitlines()
  assert lines[0].startswith("| Rank | Detector |")
  assert lines[2] == "| - | teacher | 23.52 | 339.2 | 199.0 | 60.68 | - |"
  assert lines[3].startswith("| 1 | student-h |") and "**0.685**" in lines[3]
  assert "**" not in lines[6]
  assert text.endswith("Latency measured on: NVIDIA H100")
  with pytest.raises(ValueError, match="lacks"):
    cp.cpr_report(TEACHER, [{"name": "x", "mAP": 1.0}])
