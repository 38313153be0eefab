"""Height compression of sparse voxels into a dense BEV map (OpenPCDet / LION
`pcdet/models/backbones_2d/map_to_bev/height_compression.py`), the voxel -> BEV cell lookup, and the
BEV backbone's first convolutions computed on the map's occupied cells only (inference)."""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence, Tuple

import flax.struct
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


@flax.struct.dataclass
class OccupiedCells:
  """Flat indices (b * H * W + y * W + x) of a BEV map's nonzero cells, first, padded with B*H*W to a
  multiple of `chunk`; their `count` (() int32); `chunk` and the map's (B, H, W) are static."""

  index: jax.Array
  count: jax.Array
  chunk: int = flax.struct.field(pytree_node=False)
  shape: Tuple[int, int, int] = flax.struct.field(pytree_node=False)


def occupied_cells(x: jax.Array, chunk: int = 4096) -> OccupiedCells:
  """The cells of x (B, H, W, C) with any nonzero channel."""
  b, h, w, _ = x.shape
  total = b * h * w
  size = -(-total // chunk) * chunk
  active = jnp.any(x != 0, axis=-1).reshape(-1)
  idx = jnp.nonzero(active, size=size, fill_value=total)[0].astype(jnp.int32)
  return OccupiedCells(idx, jnp.sum(active, dtype=jnp.int32), int(chunk), (b, h, w))


def _over_cells(cells: OccupiedCells, out_rows: int, features: int, dtype, update) -> jax.Array:
  """zeros (out_rows, features), then `out = update(out, chunk_cells, valid)` for each chunk of
  `cells.chunk` occupied cells, in a while loop that stops after the last occupied cell (so the work
  follows cells.count)."""
  n = cells.chunk

  def body(carry):
    i, out = carry
    chunk = jax.lax.dynamic_slice(cells.index, (i * n,), (n,))
    valid = chunk < math.prod(cells.shape)
    return i + 1, update(out, jnp.where(valid, chunk, 0), valid)

  out = jnp.zeros((out_rows, features), dtype)
  return jax.lax.while_loop(lambda c: c[0] * n < cells.count, body, (jnp.int32(0), out))[1]


def _check_cells(x: jax.Array, cells: OccupiedCells) -> None:
  if tuple(x.shape[:3]) != tuple(cells.shape):
    raise ValueError(f"occupied cells of a {cells.shape} map, used on an input of shape {x.shape}")


def conv3x3_occupied(x: jax.Array, kernel: jax.Array, cells: OccupiedCells) -> jax.Array:
  """A bias-free 3x3 convolution, stride 1, zero padding 1 (NHWC / HWIO: `flax.linen.Conv(F, (3, 3),
  padding=1, use_bias=False)`) of x (B, H, W, C) whose cells outside `cells = occupied_cells(x)` are
  zero: each occupied cell's row times the kernel's 9 taps at once, (C, 9 F), added into the 9 output
  cells it reaches. Returns (B, H, W, F); the same sums as the dense convolution up to float summation
  order, with a cost that follows the number of occupied cells, not H * W. Its loop's trip count
  depends on the data, so it is not reverse-differentiable: for inference."""
  _check_cells(x, cells)
  b, h, w, c = x.shape
  if tuple(kernel.shape[:3]) != (3, 3, c):
    raise ValueError(f"conv3x3_occupied needs a (3, 3, {c}, F) kernel, got {kernel.shape}")
  f = kernel.shape[-1]
  flat = x.reshape(b * h * w, c)
  taps = kernel.transpose(2, 0, 1, 3).reshape(c, 9 * f).astype(x.dtype)
  hp, wp = h + 2, w + 2
  # Input cell (y, x) reaches output (y + 1 - dy, x + 1 - dx) through tap (dy, dx): in the map padded
  # by one cell, (y + 2 - dy, x + 2 - dx).
  shift = jnp.asarray([(2 - dy) * wp + (2 - dx) for dy in range(3) for dx in range(3)], jnp.int32)

  def update(out, chunk, valid):
    vals = jnp.dot(flat[chunk], taps).reshape(-1, f)
    cb, rem = chunk // (h * w), chunk % (h * w)
    corner = cb * (hp * wp) + (rem // w) * wp + rem % w
    dest = jnp.where(valid[:, None], corner[:, None] + shift[None, :], b * hp * wp).reshape(-1)
    return out.at[dest].add(vals, mode="drop")

  out = _over_cells(cells, b * hp * wp, f, x.dtype, update)
  return out.reshape(b, hp, wp, f)[:, 1:-1, 1:-1]


def dense_occupied(x: jax.Array, kernel: jax.Array, cells: OccupiedCells) -> jax.Array:
  """x (B, H, W, C) @ kernel (C, F) on the occupied cells only, zero elsewhere (a bias-free 1x1
  convolution of a map that is zero outside `cells`). For inference (see `conv3x3_occupied`)."""
  _check_cells(x, cells)
  b, h, w, c = x.shape
  flat = x.reshape(b * h * w, c)
  k = kernel.astype(x.dtype)
  update = lambda out, chunk, valid: out.at[jnp.where(valid, chunk, b * h * w)].set(
      jnp.dot(flat[chunk], k), mode="drop")
  return _over_cells(cells, b * h * w, kernel.shape[-1], x.dtype, update).reshape(b, h, w, -1)
