"""Livox-style evaluation: per-class AP and mAP by BEV centre-distance matching.

The paper evaluates its Livox-Legged set "following the nuScenes protocol" with centre-distance
matching at d = 2 m for all classes. So this is the nuScenes AP (greedy matching by descending
score, 101-point interpolated precision, `min_recall` / `min_precision` clipping) at a single
configurable threshold, on boxes in the LiDAR frame, with no range or point filters. Set
min_recall = min_precision = 0 for the plain area under the interpolated P/R curve.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from mambakd_jax.eval import nuscenes_metrics as nm

PAPER_CLASS_ORDER = ("Car", "Pedestrian", "Motorcyclist")


def _to_boxes(boxes: Sequence[np.ndarray], labels: Sequence[np.ndarray],
              scores: Optional[Sequence[np.ndarray]], num_classes: int, what: str) -> np.ndarray:
  """Per-sample lists -> one BOX_DTYPE array (sample = list index)."""
  if scores is not None and len(scores) != len(boxes):
    raise ValueError(f"{what}: {len(boxes)} box arrays but {len(scores)} score arrays")
  if len(labels) != len(boxes):
    raise ValueError(f"{what}: {len(boxes)} box arrays but {len(labels)} label arrays")
  parts = []
  for i, b in enumerate(boxes):
    b = np.asarray(b, np.float64)
    if b.size == 0:
      continue
    if b.ndim != 2 or b.shape[1] < 7:
      raise ValueError(f"{what}[{i}] must be (K, >=7) boxes (x, y, z, dx, dy, dz, yaw, ...), "
                       f"got {b.shape}")
    lab = np.asarray(labels[i], np.int64).reshape(-1)
    if len(lab) != len(b):
      raise ValueError(f"{what}[{i}]: {len(b)} boxes but {len(lab)} labels")
    if lab.min() < 0 or lab.max() >= num_classes:
      raise ValueError(f"{what}[{i}]: labels must be in [0, {num_classes})")
    sc = None
    if scores is not None:
      sc = np.asarray(scores[i], np.float64).reshape(-1)
      if len(sc) != len(b) or not np.isfinite(sc).all():
        raise ValueError(f"{what}[{i}]: need {len(b)} finite scores")
    if not np.isfinite(b[:, :7]).all():
      raise ValueError(f"{what}[{i}]: boxes must be finite")
    parts.append(nm.make_boxes(np.full(len(b), i), b[:, :3], np.abs(b[:, [4, 3, 5]]) + 1e-6, lab,
                               yaw=b[:, 6], score=sc))
  return np.concatenate(parts) if parts else np.zeros(0, nm.BOX_DTYPE)


def from_padded(boxes: np.ndarray, labels: np.ndarray, mask: np.ndarray,
                scores: Optional[np.ndarray] = None) -> Tuple[List[np.ndarray], ...]:
  """(B, K, D) padded boxes, (B, K) labels / mask / scores -> per-sample lists (masked rows)."""
  boxes, labels, mask = np.asarray(boxes), np.asarray(labels), np.asarray(mask, bool)
  out_b = [boxes[i][mask[i]] for i in range(len(boxes))]
  out_l = [labels[i][mask[i]] for i in range(len(boxes))]
  if scores is None:
    return out_b, out_l
  scores = np.asarray(scores)
  return out_b, out_l, [scores[i][mask[i]] for i in range(len(boxes))]


def evaluate_livox(gt_boxes: Sequence[np.ndarray], gt_labels: Sequence[np.ndarray],
                   pred_boxes: Sequence[np.ndarray], pred_scores: Sequence[np.ndarray],
                   pred_labels: Sequence[np.ndarray], class_names: Sequence[str],
                   dist_th: float = 2.0, min_recall: float = 0.1,
                   min_precision: float = 0.1) -> Dict[str, Any]:
  """Per-class AP (fraction in [0, 1]) and mAP over `class_names`.

  Each argument is a list with one entry per sample (GT and predictions aligned by index).
  Returns {"ap": {class: AP}, "mAP": float, "num_gt": {class: n}, "num_pred": {class: n},
  "dist_th": dist_th, "operating_points": {class: best-F1 score threshold and its precision / recall
  (`nuscenes_metrics.f1_operating_point`)}}. A class without GT gets AP 0 and still counts in mAP
  (as in nuScenes).
  """
  if len(gt_boxes) != len(pred_boxes):
    raise ValueError(f"{len(gt_boxes)} GT samples but {len(pred_boxes)} prediction samples")
  if not dist_th > 0:
    raise ValueError(f"dist_th must be > 0, got {dist_th}")
  if not (0 <= min_precision < 1 and 0 <= min_recall <= 1):
    raise ValueError("min_precision must be in [0, 1) and min_recall in [0, 1]")
  k = len(class_names)
  gt = _to_boxes(gt_boxes, gt_labels, None, k, "gt_boxes")
  pred = _to_boxes(pred_boxes, pred_labels, pred_scores, k, "pred_boxes")
  ap, ops = {}, {}
  for c, name in enumerate(class_names):
    md, ops[name] = nm.accumulate_with_operating_point(gt, pred, c, dist_th)
    ap[name] = nm.calc_ap(md, min_recall, min_precision)
  return {"ap": ap, "mAP": float(np.mean(list(ap.values()))), "operating_points": ops,
          "num_gt": {n: int((gt["label"] == c).sum()) for c, n in enumerate(class_names)},
          "num_pred": {n: int((pred["label"] == c).sum()) for c, n in enumerate(class_names)},
          "dist_th": dist_th}


def evaluate_livox_records(gt_records: Sequence[Mapping[str, Any]],
                           predictions: Sequence[Mapping[str, np.ndarray]],
                           class_names: Sequence[str], **kwargs: Any) -> Dict[str, Any]:
  """`evaluate_livox` on info records (`gt_boxes` (N, >=7), `gt_names`, as data/custom.py builds)
  and per-sample predictions {"boxes", "scores", "labels"} in the same order. GT whose name is not
  in class_names is ignored."""
  if len(gt_records) != len(predictions):
    raise ValueError(f"{len(gt_records)} GT records but {len(predictions)} predictions")
  index = {n: i for i, n in enumerate(class_names)}
  gb, gl = [], []
  for r in gt_records:
    keep = np.asarray([n in index for n in r["gt_names"]], bool).reshape(-1)
    boxes = np.asarray(r["gt_boxes"], np.float64).reshape(len(keep), -1)
    gb.append(boxes[keep])
    gl.append(np.asarray([index[n] for n, k in zip(r["gt_names"], keep) if k], np.int64))
  return evaluate_livox(gb, gl, [p["boxes"] for p in predictions],
                        [p["scores"] for p in predictions], [p["labels"] for p in predictions],
                        class_names, **kwargs)


def livox_table(rows: Mapping[str, Mapping[str, Any]],
                class_order: Sequence[str] = PAPER_CLASS_ORDER, bold_best: bool = True) -> str:
  """Markdown table like the paper's Livox table.

  rows: method -> {"ap": {class: AP in [0, 1]}, "mAP": float, optional "latency_ms": float}.
  Columns: Method | Latency (ms) | <class> (%) ... | mAP (%). Best value per column in bold
  (lowest latency, highest AP).
  """
  if not rows:
    raise ValueError("livox_table needs at least one row")
  cols = ["Latency (ms)"] + [f"{c} (%)" for c in class_order] + ["mAP (%)"]
  values = {}
  for m, r in rows.items():
    missing = [c for c in class_order if c not in r["ap"]]
    if missing:
      raise ValueError(f"row {m!r} lacks AP of {missing}")
    lat = r.get("latency_ms")
    values[m] = [None if lat is None else float(lat)] + [100 * float(r["ap"][c])
                                                         for c in class_order] + [100 * r["mAP"]]
  best = []
  for j in range(len(cols)):
    col = [v[j] for v in values.values() if v[j] is not None]
    best.append(None if not col else (min(col) if j == 0 else max(col)))
  lines = ["| Method | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
  for m, v in values.items():
    cells = []
    for j, x in enumerate(v):
      if x is None:
        cells.append("-")
        continue
      s = f"{x:.0f}" if j == 0 else f"{x:.2f}"
      cells.append(f"**{s}**" if bold_best and len(values) > 1 and x == best[j] else s)
    lines.append(f"| {m} | " + " | ".join(cells) + " |")
  return "\n".join(lines)
