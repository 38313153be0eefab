"""Point-cloud file reading and writing (host numpy).

Supported formats (picked from the file name):
  * nuScenes `*.pcd.bin`: float32, 5 columns (x, y, z, intensity 0..255, ring index).
  * KITTI-style `*.bin`: float32, 4 columns (x, y, z, reflectance) unless `num_features` says otherwise.
  * `*.npy`: a 2-D float array (N, F) with F >= 3.
  * Livox `*.csv`: text rows `x,y,z,reflectivity[,]`; rows that repeat the same xyz many times are
    the sensor's "no return" markers and are dropped (see `load_livox_csv`).

Every reader returns a float32 array (N, F) and raises ValueError naming the file on bad content (a
missing file, a directory, a non-numeric `.npy`; with `allow_empty=False` also a file without points).
Integer / bool `.npy` arrays are cast to float32 with a warning.
"""

from __future__ import annotations

import os
import warnings
from typing import Optional

import numpy as np

NUSCENES_COLUMNS = 5
KITTI_COLUMNS = 4


def _check_finite(points: np.ndarray, path: str) -> None:
  bad = ~np.isfinite(points)
  if bad.any():
    row = int(np.argwhere(bad.any(axis=1))[0, 0])
    raise ValueError(f"{path}: point row {row} contains NaN/inf values ({points[row].tolist()})")


def _check_file(path: str) -> None:
  if os.path.isdir(path):
    raise ValueError(f"{path} is a directory, not a point file")
  if not os.path.isfile(path):
    raise ValueError(f"point file not found: {path}")


def load_bin(path: str, num_features: int) -> np.ndarray:
  """Reads a raw float32 `.bin` file with `num_features` columns -> (N, num_features)."""
  _check_file(path)
  size = os.path.getsize(path)
  if size % 4 != 0:
    raise ValueError(f"{path}: size {size} bytes is not a multiple of 4 (not float32 data)")
  raw = np.fromfile(path, dtype=np.float32)
  if raw.size % num_features != 0:
    raise ValueError(f"{path}: {raw.size} float32 values do not split into rows of {num_features} "
                     f"columns; pass the right num_features")
  pts = raw.reshape(-1, num_features)
  _check_finite(pts, path)
  return pts


def load_npy(path: str) -> np.ndarray:
  """Reads an `.npy` point array (N, F>=3) -> float32 (N, F); integer / bool arrays are cast (warning)."""
  _check_file(path)
  try:
    arr = np.load(path, allow_pickle=False)
  except Exception as e:  # numpy raises several types for corrupt files
    raise ValueError(f"{path}: cannot read as .npy ({e})") from e
  if arr.size == 0 and arr.dtype.kind in "biuf":
    return np.zeros((0, arr.shape[1] if arr.ndim == 2 else 3), np.float32)
  if arr.ndim != 2 or arr.shape[1] < 3:
    raise ValueError(f"{path}: expected a 2-D array (N, F>=3), got shape {arr.shape}")
  if arr.dtype.kind in "biu":
    warnings.warn(f"{path}: {arr.dtype} points cast to float32", RuntimeWarning, stacklevel=3)
  elif arr.dtype.kind != "f":
    raise ValueError(f"{path}: expected a real (float) array, got dtype {arr.dtype}")
  pts = arr.astype(np.float32)
  _check_finite(pts, path)
  return pts


def load_livox_csv(path: str, drop_repeated: int = 100) -> np.ndarray:
  """Reads a Livox csv (x, y, z, reflectivity) -> float32 (N, 4).

  Points whose exact xyz occurs more than `drop_repeated` times are no-return markers and dropped
  (0 disables the filter).
  """
  _check_file(path)
  rows = []
  with open(path, "r", errors="replace") as f:
    for ln, line in enumerate(f, start=1):
      s = line.strip().rstrip(",")
      if not s or s.startswith("#"):
        continue
      parts = [p for p in s.split(",")]
      if len(parts) < 4:
        raise ValueError(f"{path}:{ln}: expected at least 4 comma-separated values "
                         f"(x,y,z,reflectivity), got {len(parts)}")
      try:
        rows.append([float(p) for p in parts[:4]])
      except ValueError as e:
        raise ValueError(f"{path}:{ln}: non-numeric value ({e})") from e
  pts = np.asarray(rows, dtype=np.float32).reshape(-1, 4)
  _check_finite(pts, path)
  if drop_repeated and len(pts):
    _, inv, counts = np.unique(pts[:, :3], axis=0, return_inverse=True, return_counts=True)
    pts = pts[counts[inv.reshape(-1)] <= drop_repeated]
  return pts


def load_points(path: str, num_features: Optional[int] = None, allow_empty: bool = True) -> np.ndarray:
  """Reads any supported point file -> float32 (N, F).

  Args:
    path: the file; its suffix picks the format (`.pcd.bin`, `.bin`, `.npy`, `.csv`).
    num_features: column count of raw `.bin` files (default 5 for `.pcd.bin`, 4 otherwise).
    allow_empty: False raises "holds no points" for a file without points (single-frame tools;
      datasets keep empty sweeps).
  """
  path = os.fspath(path)
  p = path.lower()
  if p.endswith(".pcd.bin"):
    pts = load_bin(path, num_features or NUSCENES_COLUMNS)
  elif p.endswith(".bin"):
    pts = load_bin(path, num_features or KITTI_COLUMNS)
  elif p.endswith(".npy"):
    pts = load_npy(path)
  elif p.endswith(".csv"):
    pts = load_livox_csv(path)
  else:
    if os.path.isdir(path):
      raise ValueError(f"{path} is a directory, not a point file")
    raise ValueError(f"{path}: unsupported point-file type (use .pcd.bin, .bin, .npy or .csv)")
  if not allow_empty and len(pts) == 0:
    raise ValueError(f"{path} holds no points")
  return pts


def write_bin(path: str, points: np.ndarray) -> None:
  """Writes (N, F) points as raw float32 (the nuScenes / KITTI `.bin` layout)."""
  pts = np.ascontiguousarray(points, dtype=np.float32)
  if pts.ndim != 2:
    raise ValueError(f"write_bin({path}): points must be 2-D, got shape {pts.shape}")
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  pts.tofile(path)
