"""Pictures (matplotlib, Agg canvas, no global backend change): BEV detections, CPR trade-off,
per-class AP bars and the validation-mAP curve over epochs.

Boxes are (x, y, z, dx, dy, dz, yaw, ...) in the LiDAR frame. Every function writes a PNG and
returns its path.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence, Tuple

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from mambakd_jax.eval import cpr as cpr_lib

GT_COLOR = "#e41a1c"     # red
PRED_COLOR = "#1f4fff"   # blue
CURVE_COLORS = ("#00b8d4", "#8e5cf7", "#ff9800", "#43a047", "#e91e63", "#607d8b")


def _save(fig: Figure, path: str, dpi: int = 110) -> str:
  from mambakd_jax import fileio
  FigureCanvasAgg(fig)
  with fileio.atomic_path(path) as tmp:
    fig.savefig(tmp, dpi=dpi)
  return path


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
  """(N, >=7) boxes -> (N, 4, 2) BEV corners (front-left, front-right, rear-right, rear-left)."""
  boxes = np.asarray(boxes, np.float64).reshape(-1, np.shape(boxes)[-1] if np.size(boxes) else 7)
  x, y, dx, dy, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6]
  sx = np.array([0.5, 0.5, -0.5, -0.5])
  sy = np.array([0.5, -0.5, -0.5, 0.5])
  lx, ly = dx[:, None] * sx, dy[:, None] * sy
  c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
  return np.stack([x[:, None] + c * lx - s * ly, y[:, None] + s * lx + c * ly], -1)


def _draw_boxes(ax, boxes: np.ndarray, color: str, lw: float, label: str,
                texts: Optional[Sequence[str]] = None) -> None:
  if boxes is None or len(boxes) == 0:
    ax.plot([], [], color=color, lw=lw, label=label)
    return
  corners = box_corners_bev(boxes)
  for i, c in enumerate(corners):
    loop = np.r_[c, c[:1]]
    ax.plot(loop[:, 0], loop[:, 1], color=color, lw=lw, label=label if i == 0 else None)
    front = c[:2].mean(0)
    centre = c.mean(0)
    ax.plot([centre[0], front[0]], [centre[1], front[1]], color=color, lw=lw)
    if texts is not None:
      ax.text(c[0, 0], c[0, 1], texts[i], color=color, fontsize=6)


def bev_plot(points: np.ndarray, gt_boxes: Optional[np.ndarray], pred_boxes: Optional[np.ndarray],
             path: str, pred_scores: Optional[np.ndarray] = None, score_thresh: float = 0.0,
             pred_labels: Optional[np.ndarray] = None, class_names: Optional[Sequence[str]] = None,
             extent: Optional[Tuple[float, float, float, float]] = None, title: str = "",
             max_points: int = 60_000, seed: int = 0) -> str:
  """Bird's-eye view: points (grey, shaded by height), GT boxes red, predictions blue.

  points (N, >=3); boxes (M, >=7); predictions below `score_thresh` are hidden. extent is
  (xmin, xmax, ymin, ymax), default: the points' range.
  """
  points = np.asarray(points, np.float64)
  if points.ndim != 2 or points.shape[1] < 2:
    raise ValueError(f"points must be (N, >=2), got {points.shape}")
  if len(points) > max_points:
    points = points[np.random.default_rng(seed).choice(len(points), max_points, replace=False)]
  pred = None if pred_boxes is None else np.asarray(pred_boxes, np.float64)
  texts = None
  if pred is not None and len(pred):
    keep = np.ones(len(pred), bool)
    if pred_scores is not None:
      pred_scores = np.asarray(pred_scores, np.float64)
      keep = pred_scores >= score_thresh
    if pred_labels is not None and class_names is not None:
      lab = np.asarray(pred_labels)
      texts = [f"{class_names[l]}" + (f" {pred_scores[i]:.2f}" if pred_scores is not None else "")
               for i, l in enumerate(lab)]
      texts = [t for t, k in zip(texts, keep) if k]
    pred = pred[keep]
  fig = Figure(figsize=(7, 7))
  ax = fig.add_subplot(111)
  if len(points):
    z = points[:, 2] if points.shape[1] > 2 else np.zeros(len(points))
    lo, hi = np.percentile(z, [2, 98])
    shade = 0.3 + 0.55 * np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1)  # grey level by height
    ax.scatter(points[:, 0], points[:, 1], s=0.6, c=shade, cmap="Greys", vmin=0.0, vmax=1.0,
               linewidths=0, rasterized=True)
  _draw_boxes(ax, None if gt_boxes is None else np.asarray(gt_boxes), GT_COLOR, 1.4,
              "ground truth")
  _draw_boxes(ax, pred, PRED_COLOR, 1.0, "prediction", texts)
  if extent is None and len(points):
    extent = (points[:, 0].min(), points[:, 0].max(), points[:, 1].min(), points[:, 1].max())
  if extent is not None:
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
  ax.set_aspect("equal")
  ax.set_xlabel("x (m)")
  ax.set_ylabel("y (m)")
  ax.legend(loc="upper right", fontsize=8)
  ax.set_title(title or "BEV: ground truth (red) vs predictions (blue)")
  fig.tight_layout()
  return _save(fig, path)


def cpr_tradeoff_plot(teacher: Mapping[str, Any], students: Sequence[Mapping[str, Any]],
                      path: str, device: str = "") -> str:
  """Latency (x) vs mAP (y): teacher star, students coloured by CPR, top 3 ringed."""
  ranked = cpr_lib.rank_students(teacher, students)
  fig = Figure(figsize=(7, 5))
  ax = fig.add_subplot(111)
  lat = np.array([r["latency_ms"] for r in ranked], float)
  m = np.array([r["mAP"] for r in ranked], float)
  c = np.array([r["cpr"] for r in ranked], float)
  sc = ax.scatter(lat, m, c=c, cmap="viridis", s=70, zorder=3, edgecolors="k", linewidths=0.5)
  top = [r for r in ranked if r["rank"] <= 3]
  ax.scatter([r["latency_ms"] for r in top], [r["mAP"] for r in top], s=220, facecolors="none",
             edgecolors="#e41a1c", linewidths=1.5, zorder=2, label="top-3 CPR")
  ax.scatter([teacher["latency_ms"]], [teacher["mAP"]], marker="*", s=260, c="#ff9800",
             edgecolors="k", zorder=4, label=teacher["name"])
  xr = max(np.ptp(np.r_[lat, teacher["latency_ms"]]), 1e-9)
  yr = max(np.ptp(np.r_[m, teacher["mAP"]]), 1e-9)
  placed = []
  for r in sorted(ranked, key=lambda r: r["latency_ms"]):
    near = sum(abs(r["latency_ms"] - x) < 0.12 * xr and abs(r["mAP"] - y) < 0.05 * yr
               for x, y in placed)
    placed.append((r["latency_ms"], r["mAP"]))
    ax.annotate(f"{r['name']} ({r['cpr']:.2f})", (r["latency_ms"], r["mAP"]),
                textcoords="offset points", xytext=(6, 5 - 14 * near), fontsize=8)
  ax.margins(x=0.12, y=0.08)
  ax.annotate(teacher["name"], (teacher["latency_ms"], teacher["mAP"]),
              textcoords="offset points", xytext=(6, -12), fontsize=8)
  fig.colorbar(sc, ax=ax, label="CPR")
  ax.set_xlabel("latency (ms)" + (f" on {device}" if device else ""))
  ax.set_ylabel("mAP")
  ax.set_title("Cost-performance trade-off")
  ax.grid(alpha=0.3)
  ax.legend(loc="lower right", fontsize=8)
  fig.tight_layout()
  return _save(fig, path)


def per_class_ap_bars(results: Mapping[str, Mapping[str, float]], path: str,
                      title: str = "Per-class AP", percent: bool = True) -> str:
  """Grouped bars: results = method -> {class: AP in [0, 1]}; classes from the first method."""
  if not results:
    raise ValueError("per_class_ap_bars needs at least one method")
  methods = list(results)
  classes = list(results[methods[0]])
  scale = 100.0 if percent else 1.0
  fig = Figure(figsize=(max(6, 1.1 * len(classes) + 2), 4.5))
  ax = fig.add_subplot(111)
  width = 0.8 / len(methods)
  x = np.arange(len(classes))
  for j, meth in enumerate(methods):
    v = [scale * float(results[meth].get(c, np.nan)) for c in classes]
    bars = ax.bar(x + (j - (len(methods) - 1) / 2) * width, v, width,
                  color=CURVE_COLORS[j % len(CURVE_COLORS)], label=meth)
    for b, val in zip(bars, v):
      if np.isfinite(val):
        ax.text(b.get_x() + b.get_width() / 2, val, f"{val:.1f}", ha="center", va="bottom",
                fontsize=7)
  ax.set_xticks(x)
  ax.set_xticklabels(classes, rotation=30 if len(classes) > 4 else 0, ha="right"
                     if len(classes) > 4 else "center")
  ax.set_ylabel("AP (%)" if percent else "AP")
  ax.set_ylim(0, scale * 1.08)
  ax.set_title(title)
  ax.grid(axis="y", alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  return _save(fig, path)


def validation_curve(histories: Mapping[str, Sequence[Tuple[float, float]]], path: str,
                     title: str = "Validation mAP over training epochs",
                     percent: bool = True) -> str:
  """Lines of (epoch, mAP in [0, 1]) per model, shaded below, final value labelled."""
  if not histories:
    raise ValueError("validation_curve needs at least one history")
  scale = 100.0 if percent else 1.0
  fig = Figure(figsize=(8, 4.8))
  ax = fig.add_subplot(111)
  top = 0.0
  for j, (name, hist) in enumerate(histories.items()):
    h = np.asarray(hist, np.float64).reshape(-1, 2)
    if len(h) == 0:
      raise ValueError(f"history {name!r} is empty")
    h = h[np.argsort(h[:, 0], kind="stable")]
    col = CURVE_COLORS[j % len(CURVE_COLORS)]
    y = scale * h[:, 1]
    ax.plot(h[:, 0], y, "-o", color=col, ms=4, lw=1.8, label=name)
    ax.fill_between(h[:, 0], 0, y, color=col, alpha=0.12)
    ax.annotate(f"{y[-1]:.2f}" + ("%" if percent else ""), (h[-1, 0], y[-1]),
                textcoords="offset points", xytext=(6, 4), fontsize=9, color=col,
                fontweight="bold")
    top = max(top, float(np.nanmax(y)))
  ax.margins(x=0.07)
  ax.set_xlabel("epoch")
  ax.xaxis.set_major_locator(MaxNLocator(integer=True))
  ax.set_ylabel("mAP (%)" if percent else "mAP")
  ax.set_ylim(0, max(top * 1.15, 0.05 * scale))   # at least 0 .. 5 %: a flat start stays readable
  ax.set_title(title)
  ax.grid(alpha=0.3)
  ax.legend(loc="upper left", fontsize=9)
  fig.tight_layout()
  return _save(fig, path)


def plot_validation_curve(history: Any, path: str,
                          title: str = "Validation mAP over training epochs",
                          name: str = "model") -> str:
  """Adapter for training logs: history = [{"epoch": e, "mAP": m, ...}, ...] (one model) or
  {model name: such a list}; mAP in [0, 1]. Rows without a finite mAP are skipped."""
  runs = history if isinstance(history, Mapping) else {name: history}
  curves = {}
  for run, rows in runs.items():
    pts = [(float(r["epoch"]), float(r["mAP"])) for r in rows
           if "mAP" in r and r["mAP"] is not None and np.isfinite(float(r["mAP"]))]
    if pts:
      curves[run] = pts
  if not curves:
    raise ValueError("plot_validation_curve: no (epoch, mAP) rows in the history")
  return validation_curve(curves, path, title=title)


def stop_timeline_plot(times: Sequence[float], gt_stop: Sequence[bool], det_stop: Sequence[bool],
                       latency_ms: Sequence[float], path: str,
                       title: str = "Stop for pedestrians: decision per frame") -> str:
  """Per frame of a walking sequence: the ground-truth and detected "stop" decisions (top) and the
  detector's latency (bottom)."""
  t = np.asarray(times, np.float64)
  g, d = np.asarray(gt_stop, bool), np.asarray(det_stop, bool)
  lat = np.asarray(latency_ms, np.float64)
  if not (len(t) == len(g) == len(d) == len(lat)) or len(t) == 0:
    raise ValueError("stop_timeline_plot: times, gt_stop, det_stop and latency_ms need one equal, "
                     "non-zero length")
  fig = Figure(figsize=(8, 4.8))
  ax = fig.add_subplot(211)
  bx = fig.add_subplot(212, sharex=ax)
  w = float(np.median(np.diff(t))) * 0.8 if len(t) > 1 else 0.1
  ax.bar(t, g * 1.0, width=w, color=GT_COLOR, alpha=0.35, label="stop (ground truth)")
  ax.step(t, d * 1.0, where="mid", color=PRED_COLOR, lw=1.8, label="stop (detections)")
  ax.set_yticks([0, 1])
  ax.set_yticklabels(["go", "stop"])
  ax.set_ylim(-0.1, 1.25)
  ax.legend(loc="upper right", fontsize=8, ncol=2)
  ax.set_title(title)
  bx.plot(t, lat, "-o", ms=3, color=CURVE_COLORS[1])
  bx.set_xlabel("time (s)")
  bx.set_ylabel("latency (ms)")
  bx.grid(alpha=0.3)
  fig.tight_layout()
  return _save(fig, path)
