"""Host-side (numpy) dynamic voxelization of one point cloud into fixed-size padded arrays.

Conventions (spconv `PointToVoxel`, OpenPCDet):
  * the grid size per axis is `round((max - min) / voxel)`; a point belongs to voxel
    `floor((p - min) / voxel)` computed in float32, and is kept only when that index is in
    `[0, grid)` on every axis, i.e. the range is half-open `[min, max)`;
  * coordinates are returned as (z, y, x) int32;
  * capacity policy: voxels are numbered in the order of their first point (the order in which
    spconv allocates them). When there are more than `max_voxels` distinct voxels, the first
    `max_voxels` in that order are kept and the points of every later voxel are dropped
    (`point_voxel = -1`), with a `warnings.warn` and `num_dropped_capacity` counting the
    dropped points. This is spconv's policy too, so the kept voxel set is the same.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple, Sequence, Tuple

import numpy as np

from mambakd_jax.ops.grid import grid_size, spatial_shape

__all__ = ["VoxelizationResult", "grid_size", "spatial_shape", "voxelize", "voxelize_jax"]


class VoxelizationResult(NamedTuple):
  """Output of `voxelize`; all arrays are numpy, V = max_voxels, P = number of input points.

  coords: (V, 3) int32 (z, y, x); padded rows are 0.
  mask: (V,) bool, True for real voxels (rows [0, num_voxels) are real, the rest padding).
  num_points: (V,) int32 points per voxel.
  point_voxel: (P,) int32 voxel slot of each point, -1 when dropped (non-finite, out of range
    or over capacity).
  mean: (V, F) float32 mean of every point feature over the voxel's points (0 for padding).
  num_dropped_nonfinite: points dropped because a feature was NaN/inf.
  num_dropped_capacity: points dropped because their voxel did not fit into `max_voxels`.
  num_out_of_range: finite points outside the half-open range.
  """

  coords: np.ndarray
  mask: np.ndarray
  num_points: np.ndarray
  point_voxel: np.ndarray
  mean: np.ndarray
  num_dropped_nonfinite: int
  num_dropped_capacity: int
  num_out_of_range: int


_DENSE_TABLE_MAX_CELLS = 1 << 26


def _unique_first_order(key: np.ndarray, num_cells: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Distinct keys in order of first appearance.

  Returns (uniq (U,) keys ordered by first occurrence, first (U,) index of that occurrence,
  slot (S,) intp position of each key in `uniq`). Uses a lookup table over the grid when it
  is small enough: three passes over the S keys into the table (only the touched cells are
  ever written or read), the rest in (S,) arrays; else a sort.
  """
  s = key.size
  idx = np.arange(s, dtype=np.int32)
  if num_cells <= _DENSE_TABLE_MAX_CELLS:
    table = np.empty(num_cells, np.int32)
    table[key] = s
    # Smallest point index per cell (ufunc.at applies every update, so order does not matter).
    np.minimum.at(table, key, idx)
    head = table[key]                          # (S,) first index of each key's cell
    is_first = head == idx
    first = np.flatnonzero(is_first)           # sorted by point index = first-appearance order
    rank = np.cumsum(is_first) - 1            # intp
    return key[first], first, rank[head]
  u, first, inv = np.unique(key, return_index=True, return_inverse=True)
  order = np.argsort(first, kind="stable")
  rank = np.empty(order.size, np.intp)
  rank[order] = np.arange(order.size)
  return u[order], first[order], rank[inv.reshape(-1)]


def voxelize(points: np.ndarray, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
             max_voxels: int) -> VoxelizationResult:
  """Dynamic voxelization of one cloud.

  Args:
    points: (P, F) float array, F >= 3, columns x, y, z, ... (float64 is cast to float32).
    point_cloud_range: (xmin, ymin, zmin, xmax, ymax, zmax), half-open.
    voxel_size: (vx, vy, vz).
    max_voxels: V, number of voxel slots in the output.

  Returns:
    A `VoxelizationResult` (see its docstring).
  """
  if not isinstance(points, np.ndarray):
    points = np.asarray(points)
  if points.ndim != 2:
    raise ValueError(f"points must be 2-D (P, F), got shape {points.shape}")
  if points.shape[1] < 3:
    raise ValueError(f"points need at least 3 columns (x, y, z), got {points.shape[1]}")
  if not np.issubdtype(points.dtype, np.floating):
    raise ValueError(f"points must be a float array (float32), got dtype {points.dtype}")
  if isinstance(max_voxels, bool) or not isinstance(max_voxels, (int, np.integer)) or max_voxels < 1:
    raise ValueError(f"max_voxels must be a positive int, got {max_voxels!r}")
  max_voxels = int(max_voxels)
  gx, gy, gz = grid_size(point_cloud_range, voxel_size)
  # The voxel index is computed in float32 (exact below 2**24) and keyed as one int64.
  if max(gx, gy, gz) > 1 << 24:
    raise ValueError(f"grid {gx} x {gy} x {gz} has an axis over 2**24 voxels: float32 voxel indices "
                     "are not exact; use a larger voxel_size or a smaller point_cloud_range")
  if gx * gy * gz >= np.iinfo(np.int64).max:
    raise ValueError(f"grid of {gx * gy * gz} cells overflows int64 keys")
  pts = np.asarray(points, dtype=np.float32)
  num_p, num_f = pts.shape

  coords = np.zeros((max_voxels, 3), np.int32)
  mask = np.zeros((max_voxels,), bool)
  num_points = np.zeros((max_voxels,), np.int32)
  mean = np.zeros((max_voxels, num_f), np.float32)
  point_voxel = np.full((num_p,), -1, np.int32)
  if num_p == 0:
    return VoxelizationResult(coords, mask, num_points, point_voxel, mean, 0, 0, 0)

  # Column by column: 1-D passes over a (P, F) array are several times faster than axis-1
  # reductions with a small F.
  finite = np.isfinite(pts[:, 0])
  for f in range(1, num_f):
    finite &= np.isfinite(pts[:, f])
  num_finite = int(np.count_nonzero(finite))
  pcr_min = np.asarray(point_cloud_range[:3], np.float32)
  vs = np.asarray(voxel_size, np.float32)
  inside = finite  # updated in place; `finite` is not needed after the count
  axes = []
  with np.errstate(invalid="ignore", over="ignore"):
    for a, g in enumerate((gx, gy, gz)):
      i_f = np.floor((pts[:, a] - pcr_min[a]) / vs[a])  # float32, as spconv
      inside &= (i_f >= 0) & (i_f < g)                  # NaN / inf compare False
      axes.append(i_f)
  num_out = num_finite - int(np.count_nonzero(inside))
  num_nonfinite = num_p - num_finite
  sel = np.flatnonzero(inside)
  if sel.size == 0:
    return VoxelizationResult(coords, mask, num_points, point_voxel, mean, num_nonfinite, 0, num_out)

  ix, iy, iz = (v[sel].astype(np.int64) for v in axes)  # exact: in [0, grid) < 2**24
  key = (iz * gy + iy) * gx + ix
  uniq, first, slot = _unique_first_order(key, gx * gy * gz)
  n_vox = min(int(uniq.size), max_voxels)
  num_cap = 0
  if uniq.size > max_voxels:
    keep = slot < max_voxels
    num_cap = int(sel.size - np.count_nonzero(keep))
    warnings.warn(f"voxelize: {uniq.size} voxels exceed max_voxels={max_voxels}; dropped "
                  f"{uniq.size - max_voxels} voxels ({num_cap} points), keeping voxels in order of "
                  "first point", RuntimeWarning, stacklevel=2)
    sel, slot = sel[keep], slot[keep]
  point_voxel[sel] = slot

  vkey = uniq[:n_vox]
  coords[:n_vox, 0] = vkey // (gy * gx)
  coords[:n_vox, 1] = (vkey // gx) % gy
  coords[:n_vox, 2] = vkey % gx
  mask[:n_vox] = True
  # Per-point bin over all P points (dropped points -> spare bin n_vox), so the feature columns
  # feed bincount without a gather; NaN / inf of dropped points only reach the spare bin.
  bins = np.full(num_p, n_vox, np.intp)
  bins[sel] = slot
  cnt = np.bincount(bins, minlength=n_vox + 1)[:n_vox]
  num_points[:n_vox] = cnt
  for f in range(num_f):  # float64 sums, one 1-D column at a time
    mean[:n_vox, f] = np.bincount(bins, weights=pts[:, f], minlength=n_vox + 1)[:n_vox] / cnt
  return VoxelizationResult(coords, mask, num_points, point_voxel, mean, num_nonfinite, num_cap, num_out)


def voxelize_jax(points, point_mask, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                 max_voxels: int) -> VoxelizationResult:
  """Jittable twin of `voxelize` (same conventions and capacity policy) for on-device use.

  Args:
    points: (P, F) float array; point_mask: (P,) bool or None (all points real).
    point_cloud_range, voxel_size, max_voxels: static, as in `voxelize`.
  Returns:
    A `VoxelizationResult` of jax arrays (the three counters are int32 scalars).
  """
  import jax
  import jax.numpy as jnp

  if points.ndim != 2 or points.shape[1] < 3:
    raise ValueError(f"points must be (P, F>=3), got shape {points.shape}")
  if not jnp.issubdtype(points.dtype, jnp.floating):
    raise ValueError(f"points must be a float array, got dtype {points.dtype}")
  if isinstance(max_voxels, bool) or not isinstance(max_voxels, (int, np.integer)) or max_voxels < 1:
    raise ValueError(f"max_voxels must be a positive int, got {max_voxels!r}")
  gx, gy, gz = grid_size(point_cloud_range, voxel_size)
  space = gx * gy * gz
  if space >= np.iinfo(np.int32).max:
    raise ValueError(f"grid of {space} cells overflows int32 keys")
  num_p, num_f = points.shape
  v = int(max_voxels)
  pts = points.astype(jnp.float32)
  pm = jnp.ones((num_p,), bool) if point_mask is None else jnp.asarray(point_mask, bool)
  finite = jnp.all(jnp.isfinite(pts), axis=1) & pm
  lo = jnp.asarray(point_cloud_range[:3], jnp.float32)
  vs = jnp.asarray(voxel_size, jnp.float32)
  idx_f = jnp.floor((jnp.where(finite[:, None], pts[:, :3], 0.0) - lo) / vs)
  inside = finite & jnp.all((idx_f >= 0) & (idx_f < jnp.asarray([gx, gy, gz], jnp.float32)), axis=1)
  idx = jnp.where(inside[:, None], idx_f, 0).astype(jnp.int32)
  key = jnp.where(inside, (idx[:, 2] * gy + idx[:, 1]) * gx + idx[:, 0], space)
  iota = jnp.arange(num_p, dtype=jnp.int32)
  skey, sidx = jax.lax.sort((key, iota), num_keys=2)
  valid_s = skey < space
  is_first = jnp.concatenate([jnp.ones((1,), bool), skey[1:] != skey[:-1]]) & valid_s
  run = jnp.cumsum(is_first.astype(jnp.int32)) - 1               # run (distinct voxel) id
  # First point index of each run; runs ranked by it = order of first appearance.
  run_first = jnp.full((num_p,), num_p, jnp.int32).at[jnp.where(is_first, run, num_p)].set(sidx, mode="drop")
  _, run_order = jax.lax.sort((run_first, iota), num_keys=2)
  run_rank = jnp.zeros((num_p,), jnp.int32).at[run_order].set(iota)
  slot_s = jnp.where(valid_s, run_rank[jnp.maximum(run, 0)], v)
  keep_s = slot_s < v
  point_voxel = jnp.full((num_p,), -1, jnp.int32).at[sidx].set(jnp.where(keep_s, slot_s, -1))
  dest = jnp.where(is_first & keep_s, slot_s, v)
  vkey = jnp.zeros((v,), jnp.int32).at[dest].set(skey, mode="drop")
  vmask = jnp.zeros((v,), bool).at[dest].set(True, mode="drop")
  coords = jnp.stack([vkey // (gy * gx), (vkey // gx) % gy, vkey % gx], axis=1)
  coords = jnp.where(vmask[:, None], coords, 0).astype(jnp.int32)
  seg = jnp.where(point_voxel >= 0, point_voxel, v)
  cnt = jax.ops.segment_sum(jnp.ones((num_p,), jnp.int32), seg, num_segments=v + 1)[:v]
  ssum = jax.ops.segment_sum(jnp.where(point_voxel[:, None] >= 0, pts, 0.0), seg, num_segments=v + 1)[:v]
  mean = ssum / jnp.maximum(cnt, 1)[:, None].astype(jnp.float32)
  num_nonfinite = jnp.sum((pm & ~finite).astype(jnp.int32))
  num_out = jnp.sum((finite & ~inside).astype(jnp.int32))
  num_cap = jnp.sum((valid_s & ~keep_s).astype(jnp.int32))
  return VoxelizationResult(coords, vmask, cnt, point_voxel, mean, num_nonfinite, num_cap, num_out)
