"""Model complexity: parameter count (no compilation), activations and latency.

* `count_params(config)`: number of parameters from `jax.eval_shape` of the detector init.
* `measure_complexity(config, points, runs, warmup)`: params, activations (count of output
  elements of every layer, as SparseKD counts them: every flax module call's outputs, with sparse
  voxel outputs counted over valid rows only), forward latency median / p90 (ms, batch 1, after
  warm-up, `block_until_ready`) and the device string.
* `make_point_batch(points_list, config)`: host-side batch dict (data/batch.py) from raw clouds,
  with dynamic voxelization; `load_points(path)`, `synthetic_frame(config, seed)`.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any, Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mambakd_jax.data.batch import BATCH_KEYS
from mambakd_jax.data.voxelize import voxelize

__all__ = ["count_params", "measure_complexity", "make_point_batch", "load_points", "synthetic_frame",
           "count_activations", "stack_sweeps"]


def _num_features(config) -> int:
  return int(config.data.num_point_features)


def make_point_batch(points_list: Sequence[np.ndarray], config: Any, max_points: Optional[int] = None,
                     max_voxels: Optional[int] = None, gt_boxes: Optional[Sequence[np.ndarray]] = None,
                     gt_labels: Optional[Sequence[np.ndarray]] = None) -> Dict[str, np.ndarray]:
  """Batch dict (numpy) from B raw clouds (P_b, F); F is padded/cut to config's feature count.

  Points outside the range are dropped by the voxelizer (point_voxel -1). P defaults to the
  largest cloud, V to config.data.max_voxels. GT boxes (M_b, 9) / labels (M_b,) are optional.
  """
  d = config.data
  f = _num_features(config)
  if not points_list:
    raise ValueError("make_point_batch needs at least one point cloud")
  clouds = []
  for i, p in enumerate(points_list):
    p = np.asarray(p, np.float32)
    if p.ndim != 2 or p.shape[1] < 3:
      raise ValueError(f"point cloud {i} must be (P, F>=3), got shape {p.shape}")
    if p.shape[1] < f:
      p = np.concatenate([p, np.zeros((p.shape[0], f - p.shape[1]), np.float32)], axis=1)
    clouds.append(p[:, :f])
  pmax = int(max_points or max(len(p) for p in clouds))
  vmax = int(max_voxels or d.max_voxels)
  b = len(clouds)
  mmax = int(d.max_boxes)
  out = {
      "points": np.zeros((b, pmax, f), np.float32), "point_mask": np.zeros((b, pmax), bool),
      "point_voxel": np.full((b, pmax), -1, np.int32), "voxel_coords": np.zeros((b, vmax, 3), np.int32),
      "voxel_mask": np.zeros((b, vmax), bool), "gt_boxes": np.zeros((b, mmax, 9), np.float32),
      "gt_labels": np.full((b, mmax), -1, np.int32), "gt_mask": np.zeros((b, mmax), bool),
  }
  for i, p in enumerate(clouds):
    if len(p) > pmax:
      raise ValueError(f"point cloud {i} has {len(p)} points > max_points={pmax}")
    r = voxelize(p, d.point_cloud_range, d.voxel_size, vmax)
    out["points"][i, :len(p)] = p
    out["point_mask"][i, :len(p)] = True
    out["point_voxel"][i, :len(p)] = r.point_voxel
    out["voxel_coords"][i] = r.coords
    out["voxel_mask"][i] = r.mask
    if gt_boxes is not None:
      g = np.asarray(gt_boxes[i], np.float32).reshape(-1, 9)
      if len(g) > mmax:
        raise ValueError(f"sample {i} has {len(g)} boxes > config.data.max_boxes={mmax}")
      out["gt_boxes"][i, :len(g)] = g
      out["gt_labels"][i, :len(g)] = np.asarray(gt_labels[i], np.int32)
      out["gt_mask"][i, :len(g)] = True
  return out


def batch_shape_struct(config: Any, batch_size: int = 1, num_points: int = 64,
                       num_voxels: int = 64) -> Dict[str, jax.ShapeDtypeStruct]:
  """Abstract batch (ShapeDtypeStructs) for `jax.eval_shape`."""
  f = _num_features(config)
  m = int(config.data.max_boxes)
  sd = jax.ShapeDtypeStruct
  return {
      "points": sd((batch_size, num_points, f), jnp.float32), "point_mask": sd((batch_size, num_points), jnp.bool_),
      "point_voxel": sd((batch_size, num_points), jnp.int32),
      "voxel_coords": sd((batch_size, num_voxels, 3), jnp.int32),
      "voxel_mask": sd((batch_size, num_voxels), jnp.bool_), "gt_boxes": sd((batch_size, m, 9), jnp.float32),
      "gt_labels": sd((batch_size, m), jnp.int32), "gt_mask": sd((batch_size, m), jnp.bool_),
  }


def param_shapes(config: Any) -> Any:
  """Abstract variables {'params', 'batch_stats'} of the detector (no compilation)."""
  from mambakd_jax.models.detector import build_detector  # local: keeps this module light
  model = build_detector(config)
  batch = batch_shape_struct(config)
  rngs = {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}
  return jax.eval_shape(lambda b: model.init(rngs, b, train=False), batch)


def count_params(config: Any, by_module: bool = False):
  """Number of trainable parameters (BatchNorm statistics excluded). With by_module, also a dict
  {top-level module name: count}."""
  shapes = param_shapes(config)["params"]
  total = int(sum(math.prod(x.shape) for x in jax.tree.leaves(shapes)))
  if not by_module:
    return total
  parts = {k: int(sum(math.prod(x.shape) for x in jax.tree.leaves(v))) for k, v in shapes.items()}
  return total, parts
