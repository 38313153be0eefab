"""The GT database for GT-sampling augmentation: the points of every training object, by class.

Layout of the cached file (`np.savez`): for every class `c`, arrays `c/boxes` (K, 9), `c/points`
(T, F) object points relative to their box centre, `c/offsets` (K + 1,) row ranges into `c/points`
and `c/num_points` (K,). Points are counted in the box of the loaded multi-sweep cloud.
"""

from __future__ import annotations

import os
from typing import Callable, Dict, List, Sequence

import numpy as np

from mambakd_jax.data.augment import points_in_boxes


def build_gt_database(infos: Sequence[Dict], load_points: Callable[[Dict], np.ndarray],
                      get_gt: Callable[[Dict], tuple], class_names: Sequence[str],
                      progress: bool = False) -> Dict[str, Dict[str, np.ndarray]]:
  """Collects object points of every info.

  Args:
    infos: info records; load_points(info) -> (N, F) points; get_gt(info) -> (boxes (K, 9),
      labels (K,)) in the same frame as the points.
  Returns:
    {class name: {"boxes", "points", "offsets", "num_points"}} (classes without objects included,
    empty).
  """
  from tqdm import tqdm  # pylint: disable=g-import-not-at-top
  acc: Dict[str, Dict[str, List[np.ndarray]]] = {c: {"boxes": [], "points": []} for c in class_names}
  feat = None
  for info in tqdm(infos, desc="GT database", disable=not progress):
    boxes, labels = get_gt(info)
    if len(boxes) == 0:
      continue
    pts = load_points(info)
    feat = pts.shape[1]
    inside = points_in_boxes(pts, boxes)
    for k in range(len(boxes)):
      rel = pts[inside[:, k]].copy()
      rel[:, :3] -= boxes[k, :3].astype(rel.dtype)
      c = class_names[int(labels[k])]
      acc[c]["boxes"].append(np.asarray(boxes[k], np.float32))
      acc[c]["points"].append(rel.astype(np.float32))
  feat = feat or 5
  db = {}
  for c, a in acc.items():
    counts = np.array([len(p) for p in a["points"]], np.int64)
    db[c] = {"boxes": np.stack(a["boxes"]).astype(np.float32) if a["boxes"] else np.zeros((0, 9), np.float32),
             "points": np.concatenate(a["points"], 0) if a["points"] else np.zeros((0, feat), np.float32),
             "offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
             "num_points": counts}
  return db


def save_gt_database(path: str, db: Dict[str, Dict[str, np.ndarray]]) -> None:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  from mambakd_jax import fileio
  flat = {f"{c}/{k}": v for c, d in db.items() for k, v in d.items()}
  with fileio.atomic_path(path) as tmp:  # per-process temporary name, same .npz extension
    np.savez(tmp, **flat)


def load_gt_database(path: str) -> Dict[str, Dict[str, np.ndarray]]:
  if not os.path.isfile(path):
    raise ValueError(f"GT database not found: {path}")
  db: Dict[str, Dict[str, np.ndarray]] = {}
  with np.load(path, allow_pickle=False) as z:
    for key in z.files:
      c, k = key.rsplit("/", 1)
      db.setdefault(c, {})[k] = z[key]
  return db
