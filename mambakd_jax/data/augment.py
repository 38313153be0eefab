"""Training augmentations (host numpy, seeded with np.random.Generator).

Every transform takes `points (N, F)` (x, y, z first) and `boxes (M, 9)`
(x, y, z_centre, dx, dy, dz, yaw, vx, vy) and returns new arrays; boxes, yaw and velocities are
transformed consistently with the points (OpenPCDet's augmentor conventions).
"""

from __future__ import annotations

from typing import Dict, List, Sequence

import numpy as np


def limit_period(a: np.ndarray, offset: float = 0.5, period: float = 2 * np.pi) -> np.ndarray:
  return a - np.floor(a / period + offset) * period


def points_in_boxes(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
  """(N, M) bool: point n lies inside box m (boxes (M, >=7); `margin` enlarges every half-size)."""
  pts = np.asarray(points, np.float64)[:, :3]
  b = np.asarray(boxes, np.float64)
  b = b[None] if b.ndim == 1 else b
  if len(b) == 0 or len(pts) == 0:
    return np.zeros((len(pts), len(b)), bool)
  d = pts[:, None, :] - b[None, :, :3]
  c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
  lx = d[..., 0] * c + d[..., 1] * s
  ly = -d[..., 0] * s + d[..., 1] * c
  return ((np.abs(lx) <= b[:, 3] / 2 + margin) & (np.abs(ly) <= b[:, 4] / 2 + margin)
          & (np.abs(d[..., 2]) <= b[:, 5] / 2 + margin))


def bev_corners(boxes: np.ndarray) -> np.ndarray:
  """(M, 4, 2) BEV corners (counter-clockwise) of boxes (M, >=7)."""
  b = np.asarray(boxes, np.float64)
  c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
  hx, hy = b[:, 3] / 2, b[:, 4] / 2
  loc = np.stack([np.stack([hx, hy], -1), np.stack([-hx, hy], -1), np.stack([-hx, -hy], -1),
                  np.stack([hx, -hy], -1)], 1)                  # (M, 4, 2)
  rx = loc[..., 0] * c[:, None] - loc[..., 1] * s[:, None]
  ry = loc[..., 0] * s[:, None] + loc[..., 1] * c[:, None]
  return np.stack([rx + b[:, None, 0], ry + b[:, None, 1]], -1)


def bev_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """(N, M) bool: the BEV rectangles of boxes a (N, >=7) and b (M, >=7) intersect.

  Separating-axis test on the 2 edge normals of each rectangle; touching counts as overlap.
  """
  ca, cb = bev_corners(a), bev_corners(b)
  if len(ca) == 0 or len(cb) == 0:
    return np.zeros((len(ca), len(cb)), bool)
  sep = np.zeros((len(ca), len(cb)), bool)
  for owner in (0, 1):
    corners = ca if owner == 0 else cb
    edges = np.roll(corners, -1, axis=1) - corners                # (K, 4, 2)
    for k in range(2):
      ax = np.stack([-edges[:, k, 1], edges[:, k, 0]], -1)        # (K, 2) normal of edge k
      if owner == 0:
        pa = np.einsum("ncd,nd->nc", ca, ax)[:, None, :]          # (N, 1, 4)
        pb = np.einsum("mcd,nd->nmc", cb, ax)                     # (N, M, 4)
      else:
        pa = np.einsum("ncd,md->nmc", ca, ax)                     # (N, M, 4)
        pb = np.einsum("mcd,md->mc", cb, ax)[None, :, :]          # (1, M, 4)
      sep |= (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
  return ~sep


def random_flip(points: np.ndarray, boxes: np.ndarray, axis: str, enable: bool):
  """Flip along x ('x': y -> -y) or y ('y': x -> -x) when `enable`."""
  if not enable:
    return points, boxes
  p, b = points.copy(), boxes.copy()
  if axis == "x":
    p[:, 1] = -p[:, 1]
    b[:, 1] = -b[:, 1]
    b[:, 6] = -b[:, 6]
    if b.shape[1] > 8:
      b[:, 8] = -b[:, 8]
  elif axis == "y":
    p[:, 0] = -p[:, 0]
    b[:, 0] = -b[:, 0]
    b[:, 6] = -(b[:, 6] + np.pi)
    if b.shape[1] > 7:
      b[:, 7] = -b[:, 7]
  else:
    raise ValueError(f"flip axis must be 'x' or 'y', got {axis!r}")
  b[:, 6] = limit_period(b[:, 6])
  return p, b


def rotate_z(points: np.ndarray, boxes: np.ndarray, angle: float):
  """Rotates the scene by `angle` about +z (points, box centres, yaw, velocities)."""
  c, s = np.cos(angle), np.sin(angle)
  r = np.array([[c, -s], [s, c]])
  p, b = points.copy(), boxes.copy()
  p[:, :2] = (points[:, :2].astype(np.float64) @ r.T).astype(points.dtype)
  b[:, :2] = boxes[:, :2] @ r.T
  b[:, 6] = limit_period(boxes[:, 6] + angle)
  if b.shape[1] > 8:
    b[:, 7:9] = boxes[:, 7:9] @ r.T
  return p, b


def scale(points: np.ndarray, boxes: np.ndarray, factor: float):
  """Scales xyz, box centres / sizes and velocities by `factor`."""
  p, b = points.copy(), boxes.copy()
  p[:, :3] *= factor
  b[:, :6] *= factor
  if b.shape[1] > 7:
    b[:, 7:] *= factor
  return p, b


def translate(points: np.ndarray, boxes: np.ndarray, offset: Sequence[float]):
  """Adds `offset` (3,) to the points and box centres."""
  o = np.asarray(offset, np.float64)
  p, b = points.copy(), boxes.copy()
  p[:, :3] += o.astype(points.dtype)
  b[:, :3] += o
  return p, b


def global_augment(points: np.ndarray, boxes: np.ndarray, rng: np.random.Generator, *,
                   flip: Sequence[str] = ("x", "y"), rotation: Sequence[float] = (-np.pi / 4, np.pi / 4),
                   scaling: Sequence[float] = (0.9, 1.1),
                   translate_std: Sequence[float] = (0.5, 0.5, 0.5)):
  """OpenPCDet order: flips, rotation, scaling, translation (one draw of each per scene)."""
  for ax in flip:
    points, boxes = random_flip(points, boxes, ax, bool(rng.random() < 0.5))
  if rotation is not None and rotation[1] > rotation[0]:
    points, boxes = rotate_z(points, boxes, float(rng.uniform(rotation[0], rotation[1])))
  if scaling is not None and scaling[1] > scaling[0]:
    points, boxes = scale(points, boxes, float(rng.uniform(scaling[0], scaling[1])))
  if translate_std is not None and np.any(np.asarray(translate_std) > 0):
    points, boxes = translate(points, boxes, rng.normal(0.0, np.asarray(translate_std, float)))
  return points, boxes


def gt_sampling_enabled(epoch: int, total_epochs: int, fade_epochs: int) -> bool:
  """The 'fade' strategy: GT sampling is off during the last `fade_epochs` epochs."""
  return epoch < total_epochs - fade_epochs


class GTSampler:
  """Pastes database objects into a scene (OpenPCDet's DataBaseSampler, BEV collision check).

  db: {class name: {"boxes": (K, 9), "points": (T, F) object points relative to the box centre,
                    "offsets": (K + 1,) row ranges into points, "num_points": (K,)}}.
  """

  def __init__(self, db: Dict[str, Dict[str, np.ndarray]], sample_groups: Dict[str, int],
               class_names: Sequence[str], min_points: int = 5):
    self.class_names = list(class_names)
    self.groups = {k: int(v) for k, v in dict(sample_groups).items() if k in self.class_names and v > 0}
    self.pools: Dict[str, np.ndarray] = {}
    self.db = db
    for name in self.groups:
      if name not in db:
        self.pools[name] = np.zeros(0, np.int64)
        continue
      self.pools[name] = np.nonzero(np.asarray(db[name]["num_points"]) >= min_points)[0]

  def __call__(self, points: np.ndarray, boxes: np.ndarray, labels: np.ndarray,
               rng: np.random.Generator):
    """Returns (points, boxes, labels) with sampled objects added and the scene points inside the
    added boxes removed. A candidate is accepted only if its BEV box overlaps neither a scene box
    nor an already accepted one."""
    placed = np.asarray(boxes, np.float64)[:, :7]
    new_boxes: List[np.ndarray] = []
    new_pts: List[np.ndarray] = []
    new_labels: List[int] = []
    for name, want in self.groups.items():
      ci = self.class_names.index(name)
      n = want - int(np.sum(labels == ci))
      pool = self.pools[name]
      if n <= 0 or len(pool) == 0:
        continue
      pick = rng.choice(pool, size=min(n, len(pool)), replace=False)
      entry = self.db[name]
      for j in pick:
        cand = np.asarray(entry["boxes"][j], np.float64)
        if len(placed) and bev_overlap(cand[None, :7], placed).any():
          continue
        placed = np.concatenate([placed, cand[None, :7]], 0)
        rel = np.asarray(entry["points"][entry["offsets"][j]:entry["offsets"][j + 1]], np.float32)
        pts = rel.copy()
        pts[:, :3] += cand[:3].astype(np.float32)
        new_boxes.append(cand)
        new_pts.append(pts)
        new_labels.append(ci)
    if not new_boxes:
      return points, boxes, labels
    nb = np.stack(new_boxes).astype(np.float32)
    inside = points_in_boxes(points, nb).any(1)
    f = points.shape[1]
    extra = [p[:, :f] if p.shape[1] >= f else np.pad(p, ((0, 0), (0, f - p.shape[1]))) for p in new_pts]
    pts = np.concatenate([points[~inside]] + extra, 0).astype(points.dtype)
    nbf = np.zeros((len(nb), boxes.shape[1]), np.float32)
    k = min(boxes.shape[1], nb.shape[1])
    nbf[:, :k] = nb[:, :k]
    return (pts, np.concatenate([boxes, nbf], 0).astype(boxes.dtype),
            np.concatenate([labels, np.asarray(new_labels, labels.dtype)]))
