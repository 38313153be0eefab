"""Sparse voxel primitives on padded arrays: linear keys, unique coordinates, neighbour tables and
submanifold 3D convolution. Everything is jittable with static shapes; padded rows (mask False)
never appear as neighbours and produce zero output.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

_INT32_MAX = np.iinfo(np.int32).max


def _check_shape(spatial_shape: Sequence[int]) -> Tuple[int, int, int]:
  s = tuple(int(v) for v in spatial_shape)
  if len(s) != 3 or min(s) < 1:
    raise ValueError(f"spatial_shape must be 3 positive ints (Z, Y, X), got {spatial_shape}")
  return s  # type: ignore[return-value]


def _check_coords(coords: jax.Array, mask: jax.Array) -> None:
  """Raises ValueError unless coords is (N, 4) and mask is (N,)."""
  if coords.ndim != 2 or coords.shape[1] != 4:
    raise ValueError(f"coords must be (N, 4) as (batch, z, y, x), got shape {coords.shape}")
  if mask.shape != coords.shape[:1]:
    raise ValueError(f"mask must be (N,) = {coords.shape[:1]}, got shape {mask.shape}")


def linear_key(coords: jax.Array, spatial_shape: Sequence[int]) -> jax.Array:
  """Row-major key `((b * Z + z) * Y + y) * X + x`, int32.

  Args:
    coords: (N, 4) int (batch, z, y, x).
    spatial_shape: (Z, Y, X).
  Returns:
    (N,) int32. The caller must keep `batch_size * Z * Y * X` below 2**31 (checked by
    `key_space`).
  """
  z_, y_, x_ = _check_shape(spatial_shape)
  c = jnp.asarray(coords, jnp.int32)
  return ((c[:, 0] * z_ + c[:, 1]) * y_ + c[:, 2]) * x_ + c[:, 3]


def key_space(spatial_shape: Sequence[int], batch_size: int) -> int:
  """Number of distinct keys `batch_size * Z * Y * X`; raises ValueError if it overflows int32."""
  z_, y_, x_ = _check_shape(spatial_shape)
  if batch_size < 1:
    raise ValueError(f"batch_size must be >= 1, got {batch_size}")
  n = int(batch_size) * z_ * y_ * x_
  if n >= _INT32_MAX:
    raise ValueError(f"batch_size * Z * Y * X = {n} overflows int32 keys; use a smaller batch or grid")
  return n


class UniqueResult(NamedTuple):
  """Unique coordinates in padded form.

  coords: (capacity, 4) int32 unique (batch, z, y, x) sorted by `linear_key`; padding rows 0.
  mask: (capacity,) bool.
  inverse: (N,) int32 row of each input row in `coords`; -1 for masked or dropped input rows.
  num_dropped: () int32 number of distinct coordinates that did not fit into `capacity`.
  """

  coords: jax.Array
  mask: jax.Array
  inverse: jax.Array
  num_dropped: jax.Array


def unique_coords(coords: jax.Array, mask: jax.Array, spatial_shape: Sequence[int], batch_size: int,
                  capacity: int) -> UniqueResult:
  """Distinct valid coordinates, sorted by linear key, in `capacity` slots.

  Capacity policy: when there are more distinct coordinates than `capacity`, those with the
  largest keys are dropped (their input rows get inverse -1) and counted in `num_dropped`.
  """
  _check_coords(coords, mask)
  space = key_space(spatial_shape, batch_size)
  n = coords.shape[0]
  key = jnp.where(mask, linear_key(coords, spatial_shape), space)
  order = jnp.argsort(key, stable=True)
  skey = key[order]
  is_new = jnp.concatenate([jnp.ones((1,), bool), skey[1:] != skey[:-1]]) & (skey < space)
  uid = jnp.cumsum(is_new.astype(jnp.int32)) - 1  # unique id per sorted row
  total = jnp.sum(is_new.astype(jnp.int32))
  keep = (skey < space) & (uid < capacity)
  inv_sorted = jnp.where(keep, uid, -1)
  inverse = jnp.zeros((n,), jnp.int32).at[order].set(inv_sorted)
  dest = jnp.where(is_new & keep, uid, capacity)
  ucoords = jnp.zeros((capacity, 4), jnp.int32).at[dest].set(coords[order].astype(jnp.int32), mode="drop")
  umask = jnp.zeros((capacity,), bool).at[dest].set(True, mode="drop")
  return UniqueResult(ucoords, umask, inverse, jnp.maximum(total - capacity, 0).astype(jnp.int32))


def kernel_offsets(kernel_size: int = 3) -> np.ndarray:
  """(k^3, 3) offsets (dz, dy, dx); row `(kz * k + ky) * k + kx` is `(kz, ky, kx) - k // 2`."""
  if kernel_size < 1 or kernel_size % 2 == 0:
    raise ValueError(f"kernel_size must be odd and positive, got {kernel_size}")
  r = np.arange(kernel_size) - kernel_size // 2
  dz, dy, dx = np.meshgrid(r, r, r, indexing="ij")
  return np.stack([dz.ravel(), dy.ravel(), dx.ravel()], axis=1).astype(np.int32)


def neighbor_table(coords: jax.Array, mask: jax.Array, spatial_shape: Sequence[int], batch_size: int,
                   kernel_size: int = 3) -> jax.Array:
  """Row index of every neighbour of every voxel (submanifold rule).

  Args:
    coords: (N, 4) int32 (batch, z, y, x); coordinates of valid rows must be unique.
    mask: (N,) bool.
    spatial_shape: (Z, Y, X).
    batch_size: B.
    kernel_size: k (odd).
  Returns:
    (N, k^3) int32: entry [i, o] is the row of the voxel at `coords[i] + kernel_offsets(k)[o]`,
    or -1 when that site is empty, outside the grid, or row i is padding.
  """
  _check_coords(coords, mask)
  z_, y_, x_ = _check_shape(spatial_shape)
  space = key_space(spatial_shape, batch_size)
  mask = jnp.asarray(mask, bool)
  c = jnp.asarray(coords, jnp.int32)
  n = c.shape[0]
  if n == 0:
    raise ValueError("neighbor_table needs at least one row (padded arrays have N >= 1)")
  key = jnp.where(mask, linear_key(c, spatial_shape), space)
  order = jnp.argsort(key).astype(jnp.int32)
  skey = key[order]
  offs = kernel_offsets(kernel_size)
  r = kernel_size // 2
  out = [None] * offs.shape[0]
  # One binary search per (dz, dy) row of the kernel: along x the keys are consecutive, so the
  # neighbours at x + dx sit at fixed distances from the search position in the sorted keys.
  for dz in range(-r, r + 1):
    for dy in range(-r, r + 1):
      nz, ny = c[:, 1] + dz, c[:, 2] + dy
      inside = mask & (nz >= 0) & (nz < z_) & (ny >= 0) & (ny < y_)
      qkey = jnp.where(inside, ((c[:, 0] * z_ + nz) * y_ + ny) * x_ + c[:, 3], space)
      pos = jnp.searchsorted(skey, qkey, method="scan").astype(jnp.int32)  # first >= qkey
      for dx in range(-r, r + 1):
        if dx in (-1, 0):
          cand = pos + dx                    # the element at / just below the search position
        elif dx == 1:
          hit0 = skey[jnp.minimum(pos, n - 1)] == qkey
          cand = pos + hit0.astype(jnp.int32)
        else:                                # |dx| >= 2 (kernels > 3): search on its own
          cand = jnp.searchsorted(skey, qkey + dx, method="scan").astype(jnp.int32)
        ok = inside & (c[:, 3] + dx >= 0) & (c[:, 3] + dx < x_) & (cand >= 0) & (cand < n)
        cc = jnp.clip(cand, 0, n - 1)
        ok = ok & (skey[cc] == qkey + dx)
        o = ((dz + r) * kernel_size + (dy + r)) * kernel_size + (dx + r)
        out[o] = jnp.where(ok, order[cc], -1)
  return jnp.stack(out, axis=1).astype(jnp.int32)


def subm_conv3d(features: jax.Array, coords: jax.Array, mask: jax.Array, kernel: jax.Array,
                spatial_shape: Sequence[int], batch_size: int,
                neighbors: Optional[jax.Array] = None, bias: Optional[jax.Array] = None,
                row_chunk: Optional[int] = None) -> jax.Array:
  """Submanifold sparse 3D convolution (cross-correlation, stride 1, 'same' padding).

  out[i] = sum_{kz,ky,kx} kernel[kz,ky,kx].T @ features[j] over neighbours j at
  (z+kz-c, y+ky-c, x+kx-c), c = k // 2, output only at the input's active sites.

  Args:
    features: (N, Cin).
    coords: (N, 4) int32 (batch, z, y, x), unique among valid rows.
    mask: (N,) bool.
    kernel: (k, k, k, Cin, Cout) indexed [kz, ky, kx].
    spatial_shape: (Z, Y, X).
    batch_size: B.
    neighbors: optional (N, k^3) table from `neighbor_table` (reuse across layers on the same
      voxels).
    bias: optional (Cout,).
    row_chunk: rows per gather-GEMM tile (None: ~4 MiB tiles on CPU, one tile elsewhere).
  Returns:
    (N, Cout); padded rows are zero.
  """
  if kernel.ndim != 5 or kernel.shape[0] != kernel.shape[1] or kernel.shape[1] != kernel.shape[2]:
    raise ValueError(f"kernel must be (k, k, k, Cin, Cout), got shape {kernel.shape}")
  k = kernel.shape[0]
  n, cin = features.shape
  if kernel.shape[3] != cin:
    raise ValueError(f"kernel Cin={kernel.shape[3]} does not match features Cin={cin}")
  if coords.shape[0] != n:
    raise ValueError(f"coords rows {coords.shape[0]} != features rows {n}")
  cout = kernel.shape[4]
  if neighbors is None:
    neighbors = neighbor_table(coords, mask, spatial_shape, batch_size, k)
  if neighbors.shape != (n, k ** 3):
    raise ValueError(f"neighbors must be (N, k^3) = {(n, k ** 3)}, got {neighbors.shape}")
  feat = jnp.where(mask[:, None], features, 0)
  padded = jnp.concatenate([feat, jnp.zeros((1, cin), feat.dtype)], axis=0)
  idx = jnp.where(neighbors >= 0, neighbors, n)
  w = kernel.reshape(k ** 3 * cin, cout).astype(feat.dtype)
  if row_chunk is None:
    # On CPU, tiles of ~4 MiB of gathered rows keep the gather in cache (~1.6x faster);
    # accelerators take the whole gather + one GEMM.
    row_chunk = max(64, (1 << 20) // (k ** 3 * cin)) if jax.default_backend() == "cpu" else n
  row_chunk = max(1, min(int(row_chunk), n))
  if row_chunk >= n:
    out = jnp.dot(padded[idx].reshape(n, k ** 3 * cin), w, preferred_element_type=jnp.float32)
  else:
    steps = -(-n // row_chunk)
    idx = jnp.concatenate([idx, jnp.full((steps * row_chunk - n, k ** 3), n, idx.dtype)], axis=0)

    @jax.checkpoint  # recompute the gathered tile in the backward pass instead of storing it
    def tile(ix: jax.Array) -> jax.Array:
      return jnp.dot(padded[ix].reshape(row_chunk, k ** 3 * cin), w, preferred_element_type=jnp.float32)

    out = jax.lax.map(tile, idx.reshape(steps, row_chunk, k ** 3)).reshape(-1, cout)[:n]
  out = out.astype(feat.dtype)
  if bias is not None:
    out = out + bias
  return jnp.where(mask[:, None], out, 0)


def scatter_dense(features: jax.Array, coords: jax.Array, mask: jax.Array, spatial_shape: Sequence[int],
                  batch_size: int) -> jax.Array:
  """Dense grid (B, Z, Y, X, C) with each valid voxel's features at its site (duplicates add)."""
  z_, y_, x_ = _check_shape(spatial_shape)
  c = jnp.asarray(coords, jnp.int32)
  b = jnp.where(mask, c[:, 0], batch_size)  # out of range -> dropped
  dense = jnp.zeros((batch_size, z_, y_, x_, features.shape[-1]), features.dtype)
  return dense.at[b, c[:, 1], c[:, 2], c[:, 3]].add(features, mode="drop")
