"""Dynamic voxel feature encoder (LION / OpenPCDet DynamicVoxelVFE with PFNLayerV2:
OpenPCDet `pcdet/models/backbones_3d/vfe/dynamic_voxel_vfe.py` and `dynamic_pillar_vfe.py`).

Per point: [raw F features, xyz - mean xyz of its voxel, xyz - voxel centre] (F + 6 channels).
PFN 1: Linear(F+6 -> num_filters[0] // 2, no bias) + BatchNorm + ReLU, concatenated with the
voxel's max over its points -> num_filters[0]. PFN 2: Linear(-> num_filters[1], no bias) +
BatchNorm + ReLU, max over the voxel's points -> voxel feature. Masked points are excluded from
every statistic (means, BatchNorm, maxima); voxels without points get zero features.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mambakd_jax.ops.grid import spatial_shape as _spatial_shape
from mambakd_jax.ops.linear import dense_dot_general
from mambakd_jax.ops.voxels import SparseVoxels


def _segment_max0(x: jax.Array, seg: jax.Array, num: int) -> jax.Array:
  """Max per segment over rows with seg < num; empty segments -> 0. x (P, C) -> (num, C)."""
  m = jax.ops.segment_max(x, seg, num_segments=num + 1)[:num]
  return jnp.where(jnp.isfinite(m), m, 0)


class DynamicVoxelVFE(nn.Module):
  """Attributes: num_filters (2 entries), point_cloud_range (6), voxel_size (3), BatchNorm
  eps 1e-3 and momentum 0.99 (= torch momentum 0.01)."""

  num_filters: Sequence[int] = (128, 128)
  point_cloud_range: Sequence[float] = (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)
  voxel_size: Sequence[float] = (0.3, 0.3, 0.25)
  bn_eps: float = 1e-3
  bn_momentum: float = 0.99

  @property
  def spatial_shape(self) -> Tuple[int, int, int]:
    return _spatial_shape(self.point_cloud_range, self.voxel_size)

  @nn.compact
  def __call__(self, points: jax.Array, point_mask: jax.Array, point_voxel: jax.Array,
               voxel_coords: jax.Array, voxel_mask: jax.Array, train: bool) -> SparseVoxels:
    """points (B, P, F), point_mask (B, P), point_voxel (B, P) slot in [0, V) or -1,
    voxel_coords (B, V, 3) (z, y, x), voxel_mask (B, V) -> SparseVoxels with N = B*V rows
    (row b*V + v), coords (b, z, y, x)."""
    if len(self.num_filters) != 2:
      raise ValueError(f"num_filters must have 2 entries, got {self.num_filters}")
    if self.num_filters[0] % 2:
      raise ValueError(f"num_filters[0] must be even (half from the point layer), got {self.num_filters[0]}")
    if points.ndim != 3 or points.shape[-1] < 3:
      raise ValueError(f"points must be (B, P, F>=3), got {points.shape}")
    b_, p_, f_ = points.shape
    if point_mask.shape != (b_, p_) or point_voxel.shape != (b_, p_):
      raise ValueError(f"point_mask/point_voxel must be {(b_, p_)}, got {point_mask.shape}/{point_voxel.shape}")
    if voxel_coords.ndim != 3 or voxel_coords.shape[0] != b_ or voxel_coords.shape[2] != 3:
      raise ValueError(f"voxel_coords must be (B, V, 3), got {voxel_coords.shape}")
    v_ = voxel_coords.shape[1]
    if voxel_mask.shape != (b_, v_):
      raise ValueError(f"voxel_mask must be {(b_, v_)}, got {voxel_mask.shape}")
    nv = b_ * v_
    pv = point_voxel.astype(jnp.int32)
    vc = jnp.asarray(voxel_coords, jnp.int32)
    inrange = (pv >= 0) & (pv < v_)
    pvc = jnp.clip(pv, 0, v_ - 1)
    valid = point_mask & inrange & jnp.take_along_axis(voxel_mask, pvc, axis=1)
    seg = jnp.where(valid, jnp.arange(b_, dtype=jnp.int32)[:, None] * v_ + pvc, nv).reshape(-1)
    vflat = valid.reshape(-1)
    pts = jnp.where(valid[..., None], points, 0).reshape(-1, f_).astype(jnp.float32)
    xyz = pts[:, :3]

    cnt = jax.ops.segment_sum(vflat.astype(jnp.float32), seg, num_segments=nv + 1)[:nv]
    ssum = jax.ops.segment_sum(xyz, seg, num_segments=nv + 1)[:nv]
    vmean = ssum / jnp.maximum(cnt, 1.0)[:, None]
    segc = jnp.minimum(seg, nv - 1)
    f_cluster = xyz - vmean[segc]
    vs = jnp.asarray(self.voxel_size, jnp.float32)
    pmin = jnp.asarray(self.point_cloud_range[:3], jnp.float32)
    coords_xyz = vc.reshape(nv, 3)[:, ::-1].astype(jnp.float32)  # (x, y, z)
    centre = coords_xyz * vs + vs / 2 + pmin
    f_center = xyz - centre[segc]
    feat = jnp.concatenate([pts, f_cluster, f_center], axis=-1)
    feat = jnp.where(vflat[:, None], feat, 0)

    init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")  # torch Linear default
    h = nn.Dense(self.num_filters[0] // 2, use_bias=False, kernel_init=init, dot_general=dense_dot_general,
                 name="pfn1_linear")(feat)
    h = nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum, epsilon=self.bn_eps,
                     name="pfn1_norm")(h, mask=vflat[:, None])
    h = jax.nn.relu(h)
    h = jnp.where(vflat[:, None], h, 0)
    hmax = _segment_max0(h, seg, nv)
    h = jnp.concatenate([h, hmax[segc]], axis=-1)
    h = jnp.where(vflat[:, None], h, 0)
    h = nn.Dense(self.num_filters[1], use_bias=False, kernel_init=init, dot_general=dense_dot_general,
                 name="pfn2_linear")(h)
    h = nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum, epsilon=self.bn_eps,
                     name="pfn2_norm")(h, mask=vflat[:, None])
    h = jax.nn.relu(h)
    h = jnp.where(vflat[:, None], h, 0)
    vfeat = _segment_max0(h, seg, nv)

    vmask = voxel_mask.reshape(nv)
    bidx = jnp.repeat(jnp.arange(b_, dtype=jnp.int32), v_)
    coords4 = jnp.concatenate([bidx[:, None], vc.reshape(nv, 3)], axis=1)
    coords4 = jnp.where(vmask[:, None], coords4, 0)
    return SparseVoxels(jnp.where(vmask[:, None], vfeat, 0), coords4, vmask, self.spatial_shape, b_)
