"""Voxel merging (downsampling + sum pooling), voxel diffusion and LION's PatchMerging3D /
PatchExpanding3D modules (happinesslz/LION `pcdet/models/backbones_3d/lion_backbone_one_stride.py`), on padded arrays with masks.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import NamedTuple, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mambakd_jax.ops.sparse import (_check_coords, _check_shape, key_space, linear_key, stable_argsort,
                                    subm_conv3d, unique_coords)
from mambakd_jax.ops.voxels import SparseVoxels


class DownsampleResult(NamedTuple):
  """parent_coords (M, 4) int32 sorted by linear key; parent_mask (M,); child_to_parent (N,)
  int32 (-1 for padded or dropped children); new_shape static (Z', Y', X');
  num_dropped () int32 parents that did not fit into M = out_capacity."""

  parent_coords: jax.Array
  parent_mask: jax.Array
  child_to_parent: jax.Array
  new_shape: Tuple[int, int, int]
  num_dropped: jax.Array


def downsampled_shape(spatial_shape: Sequence[int], stride_zyx: Sequence[int]) -> Tuple[int, int, int]:
  """ceil(old / stride) per axis."""
  s = _check_shape(spatial_shape)
  if len(stride_zyx) != 3 or min(stride_zyx) < 1:
    raise ValueError(f"stride_zyx must be 3 positive ints, got {stride_zyx}")
  return tuple(-(-a // int(b)) for a, b in zip(s, stride_zyx))  # type: ignore[return-value]


def downsample_voxels(coords: jax.Array, mask: jax.Array, spatial_shape: Sequence[int],
                      stride_zyx: Sequence[int], out_capacity: Optional[int] = None,
                      batch_size: Optional[int] = None) -> DownsampleResult:
  """Parents `(b, z//sz, y//sy, x//sx)` of the valid voxels, deduplicated.

  Args:
    coords: (N, 4) int32 (batch, z, y, x); mask: (N,) bool.
    spatial_shape: (Z, Y, X); stride_zyx: (sz, sy, sx).
    out_capacity: M parent slots (default N: never drops). When the distinct parents exceed M,
      those with the largest linear keys (last samples, then largest z, y, x) are dropped and
      counted; their children get child_to_parent = -1.
    batch_size: used only for the int32 key-range check (default: the largest that fits).
  """
  _check_coords(coords, mask)
  new_shape = downsampled_shape(spatial_shape, stride_zyx)
  n = coords.shape[0]
  m = n if out_capacity is None else int(out_capacity)
  if m < 1:
    raise ValueError(f"out_capacity must be >= 1, got {out_capacity}")
  if batch_size is None:
    # The batch index only enters the int32 key: allow every index that keeps keys in range.
    batch_size = max(1, (2 ** 31 - 2) // int(math.prod(new_shape)))
  st = jnp.asarray([1, *[int(v) for v in stride_zyx]], jnp.int32)
  pc = jnp.asarray(coords, jnp.int32) // st
  u = unique_coords(pc, mask, new_shape, int(batch_size), m)
  return DownsampleResult(u.coords, u.mask, u.inverse, new_shape, u.num_dropped)


def sum_pool(features: jax.Array, child_to_parent: jax.Array, child_mask: jax.Array,
             out_capacity: int) -> jax.Array:
  """(N, C) children -> (out_capacity, C) sums per parent (rows with parent -1 or mask False skip)."""
  seg = jnp.where(child_mask & (child_to_parent >= 0), child_to_parent, out_capacity)
  return jax.ops.segment_sum(features, seg, num_segments=out_capacity + 1)[:out_capacity]


def diffusion_capacity(num_rows: int, ratio: float) -> int:
  """Rows after diffusion: N + 4 * ceil(ratio * N)."""
  return num_rows + 4 * math.ceil(ratio * num_rows)


class DiffusionResult(NamedTuple):
  """coords (N + 4K, 4) int32: the N input rows first, then 4 diagonal copies per selected
  voxel (copy d of selection s at row N + d*K + s, d order (x-1,y+1), (x+1,y+1), (x-1,y-1),
  (x+1,y-1)); mask (N + 4K,): copies that coincide with a real voxel or an earlier copy are
  masked out, so valid coordinates stay unique; is_copy (N + 4K,) bool; selected (N,) bool."""

  coords: jax.Array
  mask: jax.Array
  is_copy: jax.Array
  selected: jax.Array


def diffuse_voxels(coords: jax.Array, mask: jax.Array, scores: jax.Array, spatial_shape: Sequence[int],
                   batch_size: int, ratio: float = 0.2) -> DiffusionResult:
  """LION's voxel diffusion: per sample, the top `int(ratio * N_b)` voxels by `scores` each get 4
  diagonal copies at the same z, clamped to the grid (their features are to be zero).

  Ties in `scores` are broken by lower row index. K = ceil(ratio * N) (static).
  """
  _check_coords(coords, mask)
  z_, y_, x_ = _check_shape(spatial_shape)
  if not 0.0 <= ratio <= 1.0:
    raise ValueError(f"ratio must be in [0, 1], got {ratio}")
  n = coords.shape[0]
  k = math.ceil(ratio * n)
  frac = Fraction(ratio).limit_denominator(1000)
  c = jnp.asarray(coords, jnp.int32)
  mask = jnp.asarray(mask, bool)
  scores = jnp.asarray(scores)
  bvox = jnp.where(mask, c[:, 0], batch_size)
  counts = jax.ops.segment_sum(mask.astype(jnp.int32), bvox, num_segments=batch_size + 1)[:batch_size]
  kb = (counts * frac.numerator) // frac.denominator        # int(ratio * N_b)
  starts = jnp.cumsum(counts) - counts
  iota = jnp.arange(n, dtype=jnp.int32)
  neg = -jnp.where(mask, scores.astype(jnp.float32), 0.0)
  *_, order = jax.lax.sort(((~mask).astype(jnp.int32), jnp.where(mask, c[:, 0], 0), neg, iota), num_keys=4)
  bs = jnp.clip(bvox[order], 0, batch_size - 1)
  rank = iota - starts[bs]
  sel_sorted = mask[order] & (rank < kb[bs])
  selected = jnp.zeros((n,), bool).at[order].set(sel_sorted)
  # Compact the selection (in sorted order) into K slots.
  slot = jnp.cumsum(sel_sorted.astype(jnp.int32)) - 1
  dest = jnp.where(sel_sorted, slot, k)
  src_rows = jnp.zeros((k,), jnp.int32).at[dest].set(order, mode="drop")
  src_valid = jnp.zeros((k,), bool).at[dest].set(True, mode="drop")
  base = c[src_rows]
  copies, cmask = [], []
  for dx, dy in ((-1, 1), (1, 1), (-1, -1), (1, -1)):
    cc = base.at[:, 3].set(jnp.clip(base[:, 3] + dx, 0, x_ - 1))
    cc = cc.at[:, 2].set(jnp.clip(base[:, 2] + dy, 0, y_ - 1))
    copies.append(cc)
    cmask.append(src_valid)
  all_coords = jnp.concatenate([c] + copies, axis=0)
  all_mask = jnp.concatenate([mask] + cmask, axis=0)
  is_copy = jnp.concatenate([jnp.zeros((n,), bool), jnp.ones((4 * k,), bool)])
  # Deduplicate: among equal valid coordinates keep the first row (real voxels come first).
  space = key_space(spatial_shape, batch_size)
  key = jnp.where(all_mask, linear_key(all_coords, spatial_shape), space)
  srow = stable_argsort(key)   # sorted by (key, row)
  skey = key[srow]
  first = jnp.concatenate([jnp.ones((1,), bool), skey[1:] != skey[:-1]])
  keep = jnp.zeros((n + 4 * k,), bool).at[srow].set(first)
  all_mask = all_mask & keep
  all_coords = jnp.where(all_mask[:, None], all_coords, 0)
  return DiffusionResult(all_coords, all_mask, is_copy, selected)


class PatchMerging3D(nn.Module):
  """LION voxel merging (`PatchMerging3D` of the source named in the module docstring).

  descriptor = GELU(LayerNorm(SubMConv3d(C->C, 3, no bias))) replaces the features; optional
  diffusion (top `diff_scale` by channel mean -> 4 zero-feature diagonal copies); parents by
  `coords // down_scale`; children sum-pooled; LayerNorm.

  Attributes:
    dim: C.
    down_scale_xyz: stride (sx, sy, sz).
    diffusion: enable voxel diffusion.
    diff_scale: the diffusion ratio.
    out_capacity: parent slots (None: the number of child rows, never drops).
    eps: LayerNorm epsilon (torch default 1e-5).
  Returns from __call__(voxels): (parent SparseVoxels, child_to_parent (N_children,)); with
  diffusion the children are the N input rows followed by the 4K copies, so only the first N
  entries of child_to_parent refer to input rows.
  """

  dim: int
  down_scale_xyz: Sequence[int] = (2, 2, 2)
  diffusion: bool = False
  diff_scale: float = 0.2
  out_capacity: Optional[int] = None
  eps: float = 1e-5

  @nn.compact
  def __call__(self, voxels: SparseVoxels,
               neighbors: Optional[jax.Array] = None) -> Tuple[SparseVoxels, jax.Array]:
    """`neighbors`: optional (N, 27) `neighbor_table` of `voxels` for the descriptor conv."""
    c = voxels.num_channels
    if c != self.dim:
      raise ValueError(f"PatchMerging3D(dim={self.dim}) got features with {c} channels")
    # U(+-1/sqrt(27 C)): torch / spconv's default kaiming_uniform(a=sqrt(5)).
    kernel = self.param("subm_kernel", nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform",
                                                                        in_axis=(0, 1, 2, 3), out_axis=4),
                        (3, 3, 3, c, c))
    x = subm_conv3d(voxels.features, voxels.coords, voxels.mask, kernel, voxels.spatial_shape,
                    voxels.batch_size, neighbors=neighbors)
    x = nn.LayerNorm(epsilon=self.eps, name="descriptor_norm")(x)
    x = nn.gelu(x, approximate=False)
    coords, mask = voxels.coords, voxels.mask
    x = jnp.where(mask[:, None], x, 0)
    if self.diffusion:
      d = diffuse_voxels(coords, mask, jnp.mean(x, axis=-1), voxels.spatial_shape, voxels.batch_size,
                         self.diff_scale)
      x = jnp.concatenate([x, jnp.zeros((d.coords.shape[0] - x.shape[0], c), x.dtype)], axis=0)
      coords, mask = d.coords, d.mask
    stride_zyx = tuple(int(s) for s in self.down_scale_xyz[::-1])
    cap = coords.shape[0] if self.out_capacity is None else int(self.out_capacity)
    ds = downsample_voxels(coords, mask, voxels.spatial_shape, stride_zyx, cap, voxels.batch_size)
    pooled = sum_pool(x, ds.child_to_parent, mask, cap)
    pooled = nn.LayerNorm(epsilon=self.eps, name="norm")(pooled)
    parent = SparseVoxels(jnp.where(ds.parent_mask[:, None], pooled, 0), ds.parent_coords, ds.parent_mask,
                          ds.new_shape, voxels.batch_size)
    return parent, ds.child_to_parent


class PatchExpanding3D(nn.Module):
  """LION voxel expanding (`PatchExpanding3D`): skip.features + coarse.features[child_to_parent]. No parameters."""

  @nn.compact
  def __call__(self, coarse: SparseVoxels, skip: SparseVoxels, child_to_parent: jax.Array) -> SparseVoxels:
    n = skip.capacity
    c2p = child_to_parent[:n]
    if c2p.shape != (n,):
      raise ValueError(f"child_to_parent needs >= {n} rows (skip capacity), got {child_to_parent.shape}")
    if coarse.num_channels != skip.num_channels:
      raise ValueError(f"channel mismatch: coarse {coarse.num_channels} vs skip {skip.num_channels}")
    up = jnp.where((c2p >= 0)[:, None], coarse.features[jnp.maximum(c2p, 0)], 0)
    return skip.with_features(skip.features + up)
