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
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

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


def load_points(path: str) -> np.ndarray:
  """Reads a point file (nuScenes .pcd.bin 5 cols, KITTI .bin 4 cols, .npy, Livox .csv) via
  `data/io.py` -> float32 (N, F)."""
  from mambakd_jax.data import io as pio
  return np.asarray(pio.load_points(path), np.float32)


def stack_sweeps(points: np.ndarray, num_sweeps: int = 10, step_m: float = 0.5,
                 dt_s: float = 0.05) -> np.ndarray:
  """A multi-sweep-sized cloud from one frame: sweep k is the frame moved by k * step_m along x
  (ego motion of 10 m/s at 20 Hz) with time lag k * dt_s in column 4. (P * num_sweeps, 5)."""
  p = np.asarray(points, np.float32)
  if p.ndim != 2 or p.shape[1] < 3:
    raise ValueError(f"points must be (N, F>=3), got {p.shape}")
  base = np.zeros((len(p), 5), np.float32)
  base[:, :min(4, p.shape[1])] = p[:, :min(4, p.shape[1])]
  out = []
  for k in range(int(num_sweeps)):
    s = base.copy()
    s[:, 0] -= k * step_m
    s[:, 4] = k * dt_s
    out.append(s)
  return np.concatenate(out, axis=0)


def jittered_sweeps(frame: np.ndarray, num_sweeps: int = 10, sigma_m: float = 0.3, dt_s: float = 0.05,
                    seed: int = 0) -> np.ndarray:
  """A dense multi-sweep cloud from one (P, 5) frame: the frame itself plus num_sweeps - 1 copies with
  N(0, sigma_m) xyz jitter; column 4 (time lag) of copy k is k * dt_s. (P * num_sweeps, 5) float32.
  Used by the sparse-op benchmark and the spconv agreement test (~10x the voxels of one sweep)."""
  f = np.asarray(frame, np.float32)
  if f.ndim != 2 or f.shape[1] != 5:
    raise ValueError(f"frame must be (P, 5), got {f.shape}")
  rng = np.random.default_rng(seed)
  out = []
  for k in range(int(num_sweeps)):
    p = f.copy()
    if k:
      p[:, :3] += rng.normal(0.0, sigma_m, (len(p), 3)).astype(np.float32)
    p[:, 4] = dt_s * k
    out.append(p)
  return np.concatenate(out)


def synthetic_frame(config: Any, seed: int = 0, num_points: Optional[int] = None) -> np.ndarray:
  """A LiDAR-like frame inside the config's range: a ground ring pattern plus box-shaped objects."""
  rng = np.random.default_rng(seed)
  r = config.data.point_cloud_range
  n = int(num_points or min(int(config.data.max_points), 200_000))
  ng = n * 2 // 3
  rad = np.sqrt(rng.uniform(4.0, max(r[3], r[4]) ** 2, ng))
  ang = rng.uniform(-np.pi, np.pi, ng)
  ground = np.stack([rad * np.cos(ang), rad * np.sin(ang), np.full(ng, r[2] + 0.3 * (r[5] - r[2]))], 1)
  no = n - ng
  centres = rng.uniform([r[0] * 0.8, r[1] * 0.8], [r[3] * 0.8, r[4] * 0.8], size=(max(1, no // 200), 2))
  obj = centres[rng.integers(0, len(centres), no)] + rng.normal(0, [1.0, 0.5], size=(no, 2))
  objz = r[2] + (r[5] - r[2]) * rng.uniform(0.3, 0.6, no)
  pts = np.concatenate([ground, np.concatenate([obj, objz[:, None]], 1)], 0)
  feats = np.zeros((len(pts), max(5, _num_features(config))), np.float32)
  feats[:, :3] = pts
  feats[:, 3] = rng.uniform(0, 255, len(pts))
  return feats[:, :_num_features(config)]


# ----------------------------------------------------------------------------- activations
_LEAF_TYPES = ("Dense", "DenseGeneral", "Conv", "ConvTranspose", "PatchConv", "OccupiedConv3x3", "DepthwiseConv1D",
               "Einsum")
# Modules that run a functional sparse conv (subm_conv3d / strided sparse conv) themselves.
_SPARSE_CONV_OWNERS = ("PatchMerging3D", "ShallowBranch", "SubMConvBNReLU", "StridedSparseConv")


def count_activations(model: Any, variables: Any, batch: Mapping[str, Any]) -> jax.Array:
  """Activations of one inference pass (of a model without `nn.scan`-stacked layers, e.g.
  config.model.backbone3d.stack_directions = False): the output elements of every conv / linear layer
  (SparseKD / fvcore count outputs of conv, linear and matmul layers, not of norms or pointwise
  ops). Rows of sparse voxel arrays, grouped Mamba sequences and point arrays are counted only
  where valid (their mask); dense BEV maps and head queries are counted in full. The selective
  scan itself is not a layer here, as the CUDA op is not one for fvcore. Returns an int count
  (traceable: call under jit)."""
  from flax import linen as nn
  from mambakd_jax.ops.voxels import SparseVoxels

  masks: List[jax.Array] = []
  total: List[jax.Array] = []

  def leaf_count(x: jax.Array, out: jax.Array) -> jax.Array:
    for m in reversed(masks):
      if tuple(m.shape) == tuple(x.shape[:-1]):
        return jnp.sum(m.astype(jnp.float32)) * out.shape[-1]
    return jnp.asarray(float(math.prod(out.shape)), jnp.float32)

  def interceptor(next_fun, args, kwargs, context):
    mod = context.module
    name = type(mod).__name__
    if context.method_name != "__call__":
      return next_fun(*args, **kwargs)
    pushed = 0
    first = args[0] if args else None
    if isinstance(first, SparseVoxels):
      masks.append(first.mask)
      pushed = 1
    elif name == "MambaBlock" and len(args) >= 2 and args[1] is not None:
      masks.append(jnp.asarray(args[1], bool))
      pushed = 1
    elif name == "DynamicVoxelVFE" and len(args) >= 2:
      masks.append(jnp.asarray(args[1], bool).reshape(-1))
      pushed = 1
    try:
      out = next_fun(*args, **kwargs)
    finally:
      for _ in range(pushed):
        masks.pop()
    if name in _LEAF_TYPES and isinstance(first, jax.Array):
      total.append(leaf_count(first, out))
    elif name in _SPARSE_CONV_OWNERS:
      if name == "StridedSparseConv":
        v = out[0]
        total.append(jnp.sum(v.mask.astype(jnp.float32)) * v.num_channels)
      elif isinstance(first, SparseVoxels):
        ch = getattr(mod, "dim", None) or getattr(mod, "features", None) or first.num_channels
        total.append(jnp.sum(first.mask.astype(jnp.float32)) * int(ch))
    return out

  with nn.intercept_methods(interceptor):
    model.apply(variables, batch, train=False)
  return sum(total[1:], total[0]) if total else jnp.zeros((), jnp.float32)


# ----------------------------------------------------------------------------- latency
def _device_string() -> str:
  d = jax.devices()[0]
  kind = getattr(d, "device_kind", "") or d.platform
  return f"{d.platform}:{kind}" + (f" x{jax.device_count()}" if jax.device_count() > 1 else "")


def time_fn(fn, args, runs: int, warmup: int) -> List[float]:
  """Wall times (ms) of `fn(*args)` with block_until_ready, after `warmup` calls."""
  for _ in range(max(0, int(warmup))):
    jax.block_until_ready(fn(*args))
  times = []
  for _ in range(max(1, int(runs))):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append((time.perf_counter() - t0) * 1e3)
  return times


def frame_batch(config: Any, points: Optional[np.ndarray]) -> Dict[str, np.ndarray]:
  """Batch of one frame at the config's geometry (a synthetic frame when points is None).

  V is the smallest capacity bucket (`config.data.capacity_buckets`, data/buckets.py) that holds the
  frame's voxels, or config.data.max_voxels when bucketing is off; raised to the frame's voxel
  count (a multiple of 1024) when that is larger, so no voxel is dropped."""
  from mambakd_jax.data import buckets
  if points is None:
    points = synthetic_frame(config)
  points = np.asarray(points, np.float32)
  r = voxelize(points[:, :3], config.data.point_cloud_range, config.data.voxel_size, len(points))
  nvox = int(r.mask.sum())
  ladders = buckets.ladders_from_config(config.data)
  v = int(config.data.max_voxels) if ladders is None else buckets.rung_for(nvox, ladders[0])
  v = max(v, -(-nvox // 1024) * 1024)
  return make_point_batch([points], config, max_points=len(points), max_voxels=v)


def measure_complexity(config: Any, points: Optional[np.ndarray] = None, runs: int = 20,
                       warmup: int = 3, staged: bool = True) -> Dict[str, Any]:
  """params, activations, latency_ms (median), latency_p90_ms, device, num_voxels for batch 1.

  `points` (P, F) numpy (None: `synthetic_frame`). Parameters are random (complexity does not
  depend on the weights); inference mode (running BatchNorm statistics). `staged`: time
  `deploy.staged.StagedForward` (each 3D stage on a rung of its real voxels; its rows per stage are
  returned as stage_rows) instead of the single-jit forward."""
  from mambakd_jax.models.detector import build_detector, init_detector
  batch = frame_batch(config, points)
  jb = {k: jnp.asarray(v) for k, v in batch.items()}
  params = count_params(config)
  variables = init_detector(config, jax.random.PRNGKey(0), batch)
  model = build_detector(config)
  # Activations are counted per module call, so on the layout with one MambaBlock per direction
  # (an nn.scan traces its body once; the parameter values do not change the count).
  flat = config.copy_and_resolve_references()
  flat.model.backbone3d.stack_directions = False
  flat_model = build_detector(flat)
  flat_vars = init_detector(flat, jax.random.PRNGKey(0), batch)
  acts = jax.jit(lambda v, b: count_activations(flat_model, v, b))(flat_vars, jb)
  extra: Dict[str, Any] = {}
  if staged:
    from mambakd_jax.deploy.staged import StagedForward
    fwd = StagedForward(config)
    stats = fwd(variables, jb)[1]
    if stats:
      extra = {"stage_rows": stats["stage_rows"], "stage_voxels": stats["stage_voxels"]}
  else:
    fwd = jax.jit(lambda v, b: model.apply(v, b, train=False).head)
  times = time_fn(fwd, (variables, jb), runs, warmup)
  return {
      "params": int(params), "activations": int(round(float(acts))),
      "latency_ms": float(np.median(times)), "latency_p90_ms": float(np.percentile(times, 90)),
      "latency_forward": "staged" if staged else "single_jit", **extra,
      "device": _device_string(), "num_points": int(batch["point_mask"].sum()),
      "num_voxels": int(batch["voxel_mask"].sum()), "runs": int(runs), "warmup": int(warmup),
  }
