"""The paper's safety behaviour: stop when a pedestrian (or any chosen class) is in the robot's path.

The path is a forward corridor in the robot frame (x forward, y left): the rectangle
`start <= x <= start + length`, `|y| <= width / 2`. A detection is "in the path" when its rotated
BEV footprint (optionally inflated by `margin` metres) overlaps that rectangle, tested exactly with
the separating-axis theorem. Detections come in the sensor frame; `sensor_to_robot` (a 4x4 or 3x3
homogeneous transform, z-axis aligned) maps them to the robot frame (e.g. nuScenes LIDAR_TOP has
y forward: use `yaw_transform(-pi / 2)`). Pure numpy, no training code.
"""

from __future__ import annotations

import dataclasses
import math
from typing import List, Optional, Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class Corridor:
  """Forward corridor in the robot frame (metres)."""
  width: float
  length: float
  start: float = 0.0

  def __post_init__(self):
    for k in ("width", "length"):
      v = getattr(self, k)
      if not (np.isfinite(v) and v > 0):
        raise ValueError(f"corridor {k} must be a positive finite number, got {v!r}")
    if not np.isfinite(self.start):
      raise ValueError(f"corridor start must be finite, got {self.start!r}")

  def corners(self) -> np.ndarray:
    """(4, 2) corners, counter-clockwise."""
    x0, x1, h = self.start, self.start + self.length, self.width / 2
    return np.array([[x0, -h], [x1, -h], [x1, h], [x0, h]], np.float64)


@dataclasses.dataclass
class CorridorReport:
  """Result of `check_corridor`.

  in_path: True when at least one considered detection overlaps the corridor (-> stop).
  hit_indices: (H,) indices (into the input rows) of the overlapping detections.
  hit_classes: class names of those detections.
  nearest_distance: smallest forward distance (robot x, clipped to the corridor) of any hit box
    corner, inf when nothing is in the path.
  num_considered: detections of the chosen classes above the score threshold.
  """
  in_path: bool
  hit_indices: np.ndarray
  hit_classes: List[str]
  nearest_distance: float
  num_considered: int


def yaw_transform(yaw: float, tx: float = 0.0, ty: float = 0.0) -> np.ndarray:
  """3x3 homogeneous BEV transform: rotate by `yaw` (from +x towards +y), then translate."""
  c, s = math.cos(yaw), math.sin(yaw)
  return np.array([[c, -s, tx], [s, c, ty], [0.0, 0.0, 1.0]])


def box_corners_bev(boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
  """(N, >=7) boxes (x, y, z, dx, dy, dz, yaw, ...) -> (N, 4, 2) BEV corners, counter-clockwise."""
  boxes = np.asarray(boxes, np.float64).reshape(-1, np.shape(boxes)[-1] if np.ndim(boxes) else 7)
  hx = boxes[:, 3] / 2 + margin
  hy = boxes[:, 4] / 2 + margin
  loc = np.stack([np.stack([-hx, -hy], -1), np.stack([hx, -hy], -1),
                  np.stack([hx, hy], -1), np.stack([-hx, hy], -1)], 1)        # (N, 4, 2)
  c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
  x = boxes[:, None, 0] + loc[..., 0] * c - loc[..., 1] * s
  y = boxes[:, None, 1] + loc[..., 0] * s + loc[..., 1] * c
  return np.stack([x, y], -1)


def quads_overlap(quads: np.ndarray, rect: np.ndarray) -> np.ndarray:
  """Separating-axis test of (N, 4, 2) convex quads against one (4, 2) convex quad.

  Returns (N,) bool; touching counts as overlapping (like shapely's `intersects`).
  """
  quads = np.asarray(quads, np.float64)
  rect = np.asarray(rect, np.float64)
  n = quads.shape[0]
  if n == 0:
    return np.zeros((0,), bool)
  rects = np.broadcast_to(rect, (n, 4, 2))
  sep = np.zeros((n,), bool)
  for poly in (quads, rects):
    for e in range(2):                                     # two edge directions of a rectangle
      edge = poly[:, e + 1] - poly[:, e]
      axis = np.stack([-edge[:, 1], edge[:, 0]], -1)       # (N, 2) normal
      pa = np.einsum("nkd,nd->nk", quads, axis)
      pb = np.einsum("nkd,nd->nk", rects, axis)
      tol = 1e-12 * (np.abs(pa).max(1) + np.abs(pb).max(1) + 1.0)
      sep |= (pa.max(1) < pb.min(1) - tol) | (pb.max(1) < pa.min(1) - tol)
  return ~sep


def transform_boxes(boxes: np.ndarray, sensor_to_robot: Optional[np.ndarray]) -> np.ndarray:
  """Maps (N, >=7) boxes from the sensor to the robot frame (BEV part of the transform)."""
  boxes = np.array(boxes, np.float64, copy=True)
  if sensor_to_robot is None:
    return boxes
  t = np.asarray(sensor_to_robot, np.float64)
  if t.shape == (4, 4):
    r, tr = t[:2, :2], t[:2, 3]
  elif t.shape == (3, 3):
    r, tr = t[:2, :2], t[:2, 2]
  else:
    raise ValueError(f"sensor_to_robot must be 4x4 or 3x3, got shape {t.shape}")
  boxes[:, :2] = boxes[:, :2] @ r.T + tr
  boxes[:, 6] = boxes[:, 6] + math.atan2(r[1, 0], r[0, 0])
  return boxes


def check_corridor(boxes: np.ndarray, labels: np.ndarray, class_names: Sequence[str],
                   corridor: Corridor, scores: Optional[np.ndarray] = None,
                   mask: Optional[np.ndarray] = None, classes: Sequence[str] = ("pedestrian",),
                   score_thresh: float = 0.3, sensor_to_robot: Optional[np.ndarray] = None,
                   margin: float = 0.0) -> CorridorReport:
  """Reports whether a detection of `classes` is inside the forward corridor.

  Args:
    boxes: (N, >=7) detections in the sensor frame. labels: (N,) 0-based into `class_names`.
    class_names: the detector's class names. corridor: the robot-frame path rectangle.
    scores: (N,) confidences (rows below `score_thresh` are ignored); None = all kept.
    mask: (N,) bool validity (padded rows False); None = all valid.
    classes: class names that trigger a stop (case-insensitive); empty = every class.
    sensor_to_robot: optional 4x4 / 3x3 homogeneous transform. margin: footprint inflation (m).
  """
  boxes = np.asarray(boxes, np.float64)
  if boxes.ndim != 2 or boxes.shape[1] < 7:
    raise ValueError(f"boxes must be (N, >=7), got shape {boxes.shape}")
  n = boxes.shape[0]
  labels = np.asarray(labels).reshape(-1)
  if labels.shape[0] != n:
    raise ValueError(f"labels has {labels.shape[0]} rows, boxes {n}")
  valid = np.ones((n,), bool) if mask is None else np.array(mask, bool).reshape(-1)
  if valid.shape[0] != n:
    raise ValueError(f"mask has {valid.shape[0]} rows, boxes {n}")
  if scores is not None:
    scores = np.asarray(scores, np.float64).reshape(-1)
    if scores.shape[0] != n:
      raise ValueError(f"scores has {scores.shape[0]} rows, boxes {n}")
    valid &= scores >= score_thresh
  if margin < 0:
    raise ValueError(f"margin must be >= 0, got {margin}")
  names = [c.lower() for c in class_names]
  wanted = {c.lower() for c in classes}
  unknown = wanted - set(names)
  if unknown:
    raise ValueError(f"classes {sorted(unknown)} not in the detector's class names {list(class_names)}")
  ok_label = (labels >= 0) & (labels < len(names))
  if wanted:
    want_idx = np.array([i for i, c in enumerate(names) if c in wanted])
    ok_label &= np.isin(labels, want_idx)
  valid &= ok_label & np.all(np.isfinite(boxes[:, :7]), axis=1)
  idx = np.flatnonzero(valid)
  robot = transform_boxes(boxes[idx], sensor_to_robot)
  corners = box_corners_bev(robot, margin) if idx.size else np.zeros((0, 4, 2))
  hit = quads_overlap(corners, corridor.corners())
  hits = idx[hit]
  nearest = float("inf")
  if hits.size:
    xs = np.clip(corners[hit][..., 0], corridor.start, corridor.start + corridor.length)
    nearest = float(xs.min())
  return CorridorReport(bool(hits.size), hits.astype(np.int64),
                        [class_names[int(labels[i])] for i in hits], nearest, int(idx.size))
