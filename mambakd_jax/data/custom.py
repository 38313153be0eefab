"""A simple custom dataset format for users' own sensors (e.g. a Livox rig), with validation.

Layout under `root`:
  points/<id>.npy   float (N, F>=3) array, columns x, y, z[, intensity, ...]   (or)
  points/<id>.bin   raw float32, `num_point_features` columns (default 4: x, y, z, intensity)
  labels/<id>.txt   one object per line: `x y z dx dy dz yaw class`
                    (LiDAR frame, metres / radians; z = box centre; dx along the heading; yaw from
                    +x towards +y). Empty file = no objects. `#` starts a comment line.
  ImageSets/train.txt, ImageSets/val.txt   one sample id per line
  classes.txt       optional, one class name per line (informative)

Clouds of several sensors must be merged into one frame by the user beforehand. Intensity is
used as given (no rescaling). Records produced here use the same layout as the nuScenes info
records (see data/nuscenes.py): `token`, `lidar_path`, `sweeps` (empty), `gt_boxes` (N, 9) with zero
velocity, `gt_names`, `num_lidar_pts` (-1 = unknown).
"""

from __future__ import annotations

import os
from typing import Dict, List, Optional, Sequence

import numpy as np

from mambakd_jax.data import io as pio

LIVOX_PRESET = ("Pedestrian", "Car", "Motorcyclist")


def parse_labels(path: str, class_names: Optional[Sequence[str]] = None):
  """Parses a label file -> (boxes (N, 7) float32, names list).

  Raises ValueError naming the file and line for wrong column counts, non-numbers, NaN/inf,
  non-positive sizes or classes outside `class_names` (when given).
  """
  if not os.path.isfile(path):
    raise ValueError(f"label file not found: {path}")
  boxes, names = [], []
  allowed = set(class_names) if class_names is not None else None
  with open(path, "r") as f:
    for ln, line in enumerate(f, start=1):
      s = line.strip()
      if not s or s.startswith("#"):
        continue
      parts = s.split()
      if len(parts) != 8:
        raise ValueError(f"{path}:{ln}: expected 8 columns 'x y z dx dy dz yaw class', "
                         f"got {len(parts)}: {s!r}")
      try:
        vals = [float(p) for p in parts[:7]]
      except ValueError as e:
        raise ValueError(f"{path}:{ln}: non-numeric box value in {s!r} ({e})") from e
      if not np.all(np.isfinite(vals)):
        raise ValueError(f"{path}:{ln}: NaN/inf box value in {s!r}")
      if min(vals[3:6]) <= 0:
        raise ValueError(f"{path}:{ln}: box sizes dx dy dz must be > 0, got {vals[3:6]}")
      name = parts[7]
      if allowed is not None and name not in allowed:
        raise ValueError(f"{path}:{ln}: unknown class {name!r}; expected one of {sorted(allowed)}")
      boxes.append(vals)
      names.append(name)
  return np.asarray(boxes, np.float32).reshape(-1, 7), names


def read_ids(root: str, split: str) -> List[str]:
  """Sample ids of ImageSets/<split>.txt."""
  p = os.path.join(root, "ImageSets", f"{split}.txt")
  if not os.path.isfile(p):
    raise ValueError(f"split file not found: {p} (expected ImageSets/{split}.txt under {root})")
  ids: List[str] = []
  first: Dict[str, int] = {}
  with open(p) as f:
    for ln, line in enumerate(f, start=1):
      s = line.strip()
      if not s or s.startswith("#"):
        continue
      if len(s.split()) != 1 or "/" in s or "\\" in s or s in (".", ".."):
        raise ValueError(f"{p}:{ln}: expected one sample id per line (a file name stem without "
                         f"spaces or '/'), got {s!r}")
      if s in first:
        raise ValueError(f"{p}:{ln}: duplicate sample id {s!r} (first on line {first[s]})")
      first[s] = ln
      ids.append(s)
  if not ids:
    raise ValueError(f"{p}: no sample ids (one id per line, e.g. 000000 for points/000000.bin)")
  return ids


def point_path(root: str, sample_id: str) -> str:
  for ext in (".npy", ".bin"):
    p = os.path.join(root, "points", sample_id + ext)
    if os.path.isfile(p):
      return p
  raise ValueError(f"no point file for sample {sample_id!r}: expected points/{sample_id}.npy or .bin "
                   f"under {root}")


def load_custom_points(path: str, num_point_features: int = 4) -> np.ndarray:
  """Loads a custom-format cloud -> float32 (N, 4) x, y, z, intensity (0 when absent)."""
  pts = pio.load_points(path, num_features=num_point_features if path.endswith(".bin") else None)
  if pts.shape[1] < 3:
    raise ValueError(f"{path}: need at least 3 columns, got {pts.shape[1]}")
  out = np.zeros((pts.shape[0], 4), np.float32)
  out[:, :min(4, pts.shape[1])] = pts[:, :4]
  return out


def build_infos(root: str, split: str, class_names: Optional[Sequence[str]] = None,
                num_point_features: int = 4, check_points: bool = True) -> List[Dict]:
  """Info records of one split (validates every label file and, if asked, every point file)."""
  if not os.path.isdir(root):
    raise ValueError(f"custom dataset root not found: {root}")
  infos = []
  for sid in read_ids(root, split):
    pp = point_path(root, sid)
    if check_points:
      load_custom_points(pp, num_point_features)
    lp = os.path.join(root, "labels", sid + ".txt")
    boxes, names = parse_labels(lp, class_names)
    gt = np.zeros((len(boxes), 9), np.float32)
    gt[:, :7] = boxes
    infos.append({"token": sid, "lidar_path": pp, "sweeps": [], "gt_boxes": gt,
                  "gt_names": np.asarray(names, dtype=object).astype(str) if names else np.zeros(0, "<U1"),
                  "num_lidar_pts": np.full(len(boxes), -1, np.int64), "timestamp": 0,
                  "scene_name": "", "lidar2ego": np.eye(4), "ego2global": np.eye(4)})
  return infos


def write_sample(root: str, sample_id: str, points: np.ndarray, label_lines: Sequence[str]) -> None:
  """Writes points/<id>.bin (float32 x 4) and labels/<id>.txt."""
  pts = np.asarray(points, np.float32)
  if pts.ndim != 2 or pts.shape[1] != 4:
    raise ValueError(f"write_sample({sample_id}): points must be (N, 4), got {pts.shape}")
  pio.write_bin(os.path.join(root, "points", sample_id + ".bin"), pts)
  os.makedirs(os.path.join(root, "labels"), exist_ok=True)
  with open(os.path.join(root, "labels", sample_id + ".txt"), "w") as f:
    f.write("".join(l + "\n" for l in label_lines))


def write_imagesets(root: str, ids: Dict[str, Sequence[str]]) -> None:
  """Writes ImageSets/<split>.txt for every split in `ids`."""
  os.makedirs(os.path.join(root, "ImageSets"), exist_ok=True)
  for split, lst in ids.items():
    with open(os.path.join(root, "ImageSets", f"{split}.txt"), "w") as f:
      f.write("".join(i + "\n" for i in lst))
