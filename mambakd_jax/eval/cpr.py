"""Cost-performance ratio (the paper's eq.) and a ranking report like its compression table.

    CPR = 0.5 * (1 - latency_s / latency_t) + 0.5 * (mAP_s / mAP_t) ** 3

Higher is better. Note: the paper's own table values are 0.01-0.05 above what this equation gives
for its listed latencies and mAPs (e.g. student-d: 0.678 vs the printed 0.72); the top three
(d, g, h) are the same either way. We implement the equation as printed.
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Mapping, Optional, Sequence


def _check(v: float, what: str, positive: bool = True) -> float:
  v = float(v)
  if not math.isfinite(v) or (v <= 0 if positive else v < 0):
    raise ValueError(f"{what} must be a finite {'positive' if positive else 'non-negative'} "
                     f"number, got {v}")
  return v


def cpr(latency_s: float, latency_t: float, map_s: float, map_t: float) -> float:
  """CPR of a student against its teacher (latencies in any common unit, mAPs in any scale)."""
  ls = _check(latency_s, "student latency")
  lt = _check(latency_t, "teacher latency")
  ms = _check(map_s, "student mAP", positive=False)
  mt = _check(map_t, "teacher mAP")
  return 0.5 * (1.0 - ls / lt) + 0.5 * (ms / mt) ** 3


def rank_students(teacher: Mapping[str, Any], students: Sequence[Mapping[str, Any]]
                  ) -> List[Dict[str, Any]]:
  """Adds "cpr" and "rank" (1 = best) to copies of the student rows, sorted by CPR descending.

  Rows: {"name", "latency_ms", "mAP", optional "params_m", "activations_m", "widths", ...}.
  Ties keep the input order.
  """
  for r in [teacher, *students]:
    for k in ("name", "latency_ms", "mAP"):
      if k not in r:
        raise ValueError(f"row {r.get('name', r)!r} lacks {k!r}")
  rows = [dict(s, cpr=cpr(s["latency_ms"], teacher["latency_ms"], s["mAP"], teacher["mAP"]))
          for s in students]
  order = sorted(range(len(rows)), key=lambda i: (-rows[i]["cpr"], i))
  out = []
  for rank, i in enumerate(order, 1):
    rows[i]["rank"] = rank
    out.append(rows[i])
  return out


def _fmt(v: Optional[float], spec: str) -> str:
  return "-" if v is None else format(float(v), spec)


def cpr_report(teacher: Mapping[str, Any], students: Sequence[Mapping[str, Any]],
               top_k: int = 3, device: str = "") -> str:
  """Markdown table: teacher first, then students by CPR; the top_k CPRs in bold."""
  ranked = rank_students(teacher, students)
  head = ("| Rank | Detector | Params (M) | Activations (M) | Latency (ms) | mAP | CPR |\n"
          "|---|---|---|---|---|---|---|")
  lines = [head, f"| - | {teacher['name']} | {_fmt(teacher.get('params_m'), '.2f')} | "
                 f"{_fmt(teacher.get('activations_m'), '.1f')} | "
                 f"{_fmt(teacher['latency_ms'], '.1f')} | {_fmt(teacher['mAP'], '.2f')} | - |"]
  for r in ranked:
    c = f"{r['cpr']:.3f}"
    if r["rank"] <= top_k:
      c = f"**{c}**"
    lines.append(f"| {r['rank']} | {r['name']} | {_fmt(r.get('params_m'), '.2f')} | "
                 f"{_fmt(r.get('activations_m'), '.1f')} | {_fmt(r['latency_ms'], '.1f')} | "
                 f"{_fmt(r['mAP'], '.2f')} | {c} |")
  if device:
    lines.append(f"\nLatency measured on: {device}")
  return "\n".join(lines)
