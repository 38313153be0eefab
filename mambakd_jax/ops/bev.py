"""Height compression of sparse voxels into a dense BEV map (OpenPCDet / LION
`pcdet/models/backbones_2d/map_to_bev/height_compression.py`) and the voxel -> BEV cell lookup."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

from mambakd_jax.ops.sparse import _check_shape
from mambakd_jax.ops.voxels import SparseVoxels


def height_compress(voxels: SparseVoxels) -> jax.Array:
  """Dense BEV map (B, Y, X, C*Z): channel `c*Z + z` holds feature c of the voxel at height z.

  Empty cells are zero; padded rows are ignored; duplicate coordinates (not expected) add up.
  """
  z_, y_, x_ = _check_shape(voxels.spatial_shape)
  b_ = voxels.batch_size
  c_ = voxels.num_channels
  co = jnp.asarray(voxels.coords, jnp.int32)
  b = jnp.where(voxels.mask, co[:, 0], b_)  # out of range -> dropped
  dense = jnp.zeros((b_, y_, x_, c_, z_), voxels.features.dtype)
  dense = dense.at[b, co[:, 2], co[:, 3], :, co[:, 1]].add(voxels.features, mode="drop")
  return dense.reshape(b_, y_, x_, c_ * z_)


class BevCell(NamedTuple):
  """batch (N,), y (N,), x (N,) BEV cell of each voxel and flat = y * W + x (all int32)."""

  batch: jax.Array
  y: jax.Array
  x: jax.Array
  flat: jax.Array


def bev_cell_of_voxel(coords: jax.Array, spatial_shape: Sequence[int], stride: int = 1) -> BevCell:
  """BEV cell (after an extra BEV stride `stride`) of each voxel (N, 4) (b, z, y, x).

  The BEV map has W = ceil(X / stride) columns; y = voxel_y // stride, x = voxel_x // stride.
  """
  _, _, x_ = _check_shape(spatial_shape)
  if stride < 1:
    raise ValueError(f"stride must be >= 1, got {stride}")
  w = -(-x_ // stride)
  c = jnp.asarray(coords, jnp.int32)
  y = c[:, 2] // stride
  x = c[:, 3] // stride
  return BevCell(c[:, 0], y, x, y * w + x)


def gather_bev(bev: jax.Array, coords: jax.Array, mask: jax.Array, stride: int = 1) -> jax.Array:
  """Reads a BEV map (B, H, W, C) at each voxel's cell: (N, C), zero for padded rows."""
  b_, h, w, _ = bev.shape
  c = jnp.asarray(coords, jnp.int32)
  y = jnp.clip(c[:, 2] // stride, 0, h - 1)
  x = jnp.clip(c[:, 3] // stride, 0, w - 1)
  out = bev[jnp.clip(c[:, 0], 0, b_ - 1), y, x]
  return jnp.where(mask[:, None], out, 0)
