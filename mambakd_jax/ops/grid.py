"""The voxel grid of a point-cloud range and voxel size (numpy only; shared by data/ and models/).

Conventions (spconv `PointToVoxel`, OpenPCDet): the grid size per axis is
`round((max - min) / voxel)`; the sparse shape is ordered (Z, Y, X) like voxel coords.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np


def grid_size(point_cloud_range: Sequence[float], voxel_size: Sequence[float]) -> Tuple[int, int, int]:
  """(X, Y, Z) number of voxels per axis: `round((max - min) / voxel)` (spconv / OpenPCDet)."""
  pcr = np.asarray(point_cloud_range, dtype=np.float64)
  vs = np.asarray(voxel_size, dtype=np.float64)
  if pcr.shape != (6,):
    raise ValueError(f"point_cloud_range must have 6 values (xmin,ymin,zmin,xmax,ymax,zmax), got shape {pcr.shape}")
  if vs.shape != (3,):
    raise ValueError(f"voxel_size must have 3 values (vx,vy,vz), got shape {vs.shape}")
  if not np.all(np.isfinite(pcr)) or not np.all(np.isfinite(vs)):
    raise ValueError("point_cloud_range and voxel_size must be finite")
  if np.any(vs <= 0):
    raise ValueError(f"voxel_size must be positive, got {vs.tolist()}")
  if np.any(pcr[3:] <= pcr[:3]):
    raise ValueError(f"point_cloud_range max must exceed min on every axis, got {pcr.tolist()}")
  g = np.round((pcr[3:] - pcr[:3]) / vs).astype(np.int64)
  if np.any(g < 1):
    raise ValueError(f"grid size {g.tolist()} has an empty axis")
  return int(g[0]), int(g[1]), int(g[2])


def spatial_shape(point_cloud_range: Sequence[float], voxel_size: Sequence[float]) -> Tuple[int, int, int]:
  """(Z, Y, X) sparse shape of the grid."""
  gx, gy, gz = grid_size(point_cloud_range, voxel_size)
  return gz, gy, gx
