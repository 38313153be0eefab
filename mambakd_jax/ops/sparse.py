"""Sparse voxel primitives on padded arrays: linear keys, unique coordinates, neighbour tables and
submanifold 3D convolution. Everything is jittable with static shapes; padded rows (mask False)
never appear as neighbours and produce zero output.
"""

from __future__ import annotations

import functools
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


def stable_argsort(key: jax.Array) -> jax.Array:
  """Stable argsort (N,) int32 of int32 keys (N,), ties in row order, as
  `jnp.argsort(key, stable=True)`. Lowered for CPU to the native radix sort
  (`ops.scan_cpu.argsort_s32`) where the native kernels build, for other platforms (or with
  MAMBAKD_NO_NATIVE=1) to `lax.sort`."""
  key = jnp.asarray(key)
  if key.ndim != 1 or key.dtype != jnp.int32:
    raise ValueError(f"stable_argsort needs (N,) int32 keys, got {key.shape} {key.dtype}")
  iota = jnp.arange(key.shape[0], dtype=jnp.int32)
  portable = lambda k: jax.lax.sort((k, iota), num_keys=1, is_stable=True)[1]
  from mambakd_jax.ops import scan_cpu
  if key.shape[0] < 2 or not scan_cpu.available():
    return portable(key)
  return jax.lax.platform_dependent(key, cpu=scan_cpu.argsort_s32, default=portable)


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
  order = stable_argsort(key)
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
  order = stable_argsort(key)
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


class PairTiles(NamedTuple):
  """Compacted submanifold rulebook of an (N, K) neighbour table, in tiles of one offset each.

  pairs: (max_tiles * T,) int32 flat pair ids `i * K + o` (output row i, kernel offset o, input
    row `neighbors[i, o]`), grouped by offset and ascending in i inside a group; each group is
    padded to a multiple of T with the sentinel `N * K`, so tile t (slots [t * T, (t + 1) * T))
    belongs to the single offset `pairs[t * T] % K`. `max_tiles = ceil(N * K / T) + K` holds
    every possible pair: the capacity can never overflow.
  num_tiles: () int32 tiles in use (the loop trip count; work scales with the real pairs).
  centre: (N,) bool rows whose centre neighbour is the row itself, done as one dense GEMM (any
    other centre entry is an ordinary pair).
  """

  pairs: jax.Array
  num_tiles: jax.Array
  centre: jax.Array


def pair_tile_rows(n: int, cin: int, cout: int) -> int:
  """Rows T per pair tile: 2**18 / max(Cin, Cout) (2048 for C <= 128: the best or within 10 % of
  the best of 256..2048 for C = 16, 64, 128 on the idle CPU, docs/bench_sparse.txt), at most
  N / 4 (bounds the padding of small sets), a power of two in [128, 2048]."""
  t = min(max(1, (1 << 18) // max(int(cin), int(cout), 1)), max(1, int(n) // 4))
  return int(min(2048, max(128, 1 << (t.bit_length() - 1))))


def pair_tiles(neighbors: jax.Array, tile_rows: int) -> PairTiles:
  """`PairTiles` of an (N, K) neighbour table (K odd, centre column K // 2), T = tile_rows.

  Cost: one cumsum over (N, K) and one scatter of N * K int32 (no sort).
  """
  n, kk = neighbors.shape
  t_ = int(tile_rows)
  if t_ < 1:
    raise ValueError(f"tile_rows must be >= 1, got {tile_rows}")
  max_tiles = -(-n * kk // t_) + kk
  if max_tiles * t_ >= _INT32_MAX:
    raise ValueError(f"N * K = {n * kk} pairs overflow int32 pair ids; use impl='gather'")
  c = kk // 2
  nb = jnp.asarray(neighbors, jnp.int32)
  rows = jnp.arange(n, dtype=jnp.int32)
  centre = nb[:, c] == rows
  valid = ((nb >= 0) & (nb < n)).at[:, c].set((nb[:, c] >= 0) & (nb[:, c] < n) & ~centre)
  tiles = (jnp.sum(valid, axis=0, dtype=jnp.int32) + t_ - 1) // t_   # (K,) tiles per offset
  first_tile = jnp.cumsum(tiles) - tiles
  rank = jnp.cumsum(valid, axis=0, dtype=jnp.int32) - 1               # position inside offset
  slot = jnp.where(valid, first_tile[None, :] * t_ + rank, max_tiles * t_)
  flat = rows[:, None] * kk + jnp.arange(kk, dtype=jnp.int32)[None, :]
  pairs = jnp.full((max_tiles * t_,), n * kk, jnp.int32).at[slot.reshape(-1)].set(
      flat.reshape(-1), mode="drop", unique_indices=True)
  return PairTiles(pairs, jnp.sum(tiles).astype(jnp.int32), centre)


_ROW_GATHER = jax.lax.GatherDimensionNumbers(offset_dims=(1,), collapsed_slice_dims=(0,),
                                             start_index_map=(0,))


def _rows(src: jax.Array, idx: jax.Array) -> jax.Array:
  """src[idx] for (M, C) src and in-range (T,) idx (no negative-index wrap, no clamping)."""
  return jax.lax.gather(src, idx[:, None], _ROW_GATHER, (1, src.shape[1]),
                        mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)


def _tile(pairs: jax.Array, nbr_ext: jax.Array, t: jax.Array, t_: int, kk: int):
  """(offset, input rows, output rows) of tile t; padding slots map to row N (zero / dummy)."""
  p = jax.lax.dynamic_slice_in_dim(pairs, t * t_, t_)
  rin = _rows(nbr_ext[:, None], p)[:, 0]
  # Materialise the (T,) row ids: fused into the (T, C) row gather they would be recomputed per
  # element (measured ~20% slower at C=64).
  rin, rout = jax.lax.optimization_barrier((rin, p // kk))
  return p[0] % kk, rin, rout


def _pair_conv_impl(t_, feat, w, pairs, nbr_ext, num_tiles, centre):
  n, cin = feat.shape
  kk, _, cout = w.shape
  fpad = jnp.concatenate([feat, jnp.zeros((1, cin), feat.dtype)], axis=0)
  out = jnp.dot(jnp.where(centre[:, None], feat, 0), w[kk // 2], preferred_element_type=jnp.float32)
  out = jnp.concatenate([out, jnp.zeros((1, cout), jnp.float32)], axis=0)

  def body(t, acc):
    o, rin, rout = _tile(pairs, nbr_ext, t, t_, kk)
    y = jnp.dot(_rows(fpad, rin), w[o], preferred_element_type=jnp.float32)
    return acc.at[rout].add(y, indices_are_sorted=True)

  return jax.lax.fori_loop(0, num_tiles, body, out)[:n]


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _pair_conv(t_, feat, w, pairs, nbr_ext, num_tiles, centre):
  """Gather-GEMM-scatter over the used pair tiles.

  Args:
    t_: static tile rows T.
    feat: (N, Cin), zero on padded rows. w: (K, Cin, Cout), same dtype.
    pairs, num_tiles, centre: from `pair_tiles`.
    nbr_ext: (N * K + 1,) int32 flattened neighbour table with -1 -> N, plus a trailing N.
  Returns:
    (N, Cout) float32. The backward pass is a second tile loop (exact transpose, no scatter of
    the whole gathered matrix): d feat by scatter-add per tile, d w[o] by one GEMM per tile.
  """
  return _pair_conv_impl(t_, feat, w, pairs, nbr_ext, num_tiles, centre)


def _pair_conv_fwd(t_, feat, w, pairs, nbr_ext, num_tiles, centre):
  out = _pair_conv_impl(t_, feat, w, pairs, nbr_ext, num_tiles, centre)
  return out, (feat, w, pairs, nbr_ext, num_tiles, centre)


def _pair_conv_bwd(t_, res, g):
  feat, w, pairs, nbr_ext, num_tiles, centre = res
  n, cin = feat.shape
  kk, _, cout = w.shape
  c = kk // 2
  g = g.astype(jnp.float32)
  fpad = jnp.concatenate([feat, jnp.zeros((1, cin), feat.dtype)], axis=0).astype(jnp.float32)
  gpad = jnp.concatenate([g, jnp.zeros((1, cout), jnp.float32)], axis=0)
  wt = jnp.swapaxes(w.astype(jnp.float32), 1, 2)                      # (K, Cout, Cin)
  gc = jnp.where(centre[:, None], g, 0)
  dfeat = jnp.concatenate([jnp.dot(gc, wt[c]), jnp.zeros((1, cin), jnp.float32)], axis=0)
  dw = jnp.zeros((kk, cin, cout), jnp.float32).at[c].set(jnp.dot(fpad[:n].T, gc))

  def body(t, acc):
    dfeat, dw = acc
    o, rin, rout = _tile(pairs, nbr_ext, t, t_, kk)
    x, gy = _rows(fpad, rin), _rows(gpad, rout)
    dfeat = dfeat.at[rin].add(jnp.dot(gy, wt[o]))
    # x.T materialised first: XLA:CPU's dot with a transposed (T, Cin) operand is ~2x slower.
    xt = jax.lax.optimization_barrier(x.T)
    dw = jax.lax.dynamic_update_index_in_dim(dw, dw[o] + jnp.dot(xt, gy), o, 0)
    return dfeat, dw

  dfeat, dw = jax.lax.fori_loop(0, num_tiles, body, (dfeat, dw))
  return (dfeat[:n].astype(feat.dtype), dw.astype(w.dtype), None, None, None, None)


_pair_conv.defvjp(_pair_conv_fwd, _pair_conv_bwd)


def _gather_conv(feat, neighbors, w, row_chunk):
  """Dense-table path: gather all K neighbours per row (N, K * Cin) and one GEMM, in row tiles."""
  n, cin = feat.shape
  kk = neighbors.shape[1]
  padded = jnp.concatenate([feat, jnp.zeros((1, cin), feat.dtype)], axis=0)
  idx = jnp.where(neighbors >= 0, neighbors, n)
  w = w.reshape(kk * cin, -1)
  if row_chunk is None:
    # On CPU, tiles of ~4 MiB of gathered rows keep the gather in cache (~1.6x faster);
    # accelerators take the whole gather + one GEMM.
    row_chunk = max(64, (1 << 20) // (kk * cin)) if jax.default_backend() == "cpu" else n
  row_chunk = max(1, min(int(row_chunk), n))
  if row_chunk >= n:
    return jnp.dot(padded[idx].reshape(n, kk * cin), w, preferred_element_type=jnp.float32)
  steps = -(-n // row_chunk)
  idx = jnp.concatenate([idx, jnp.full((steps * row_chunk - n, kk), n, idx.dtype)], axis=0)

  @jax.checkpoint  # recompute the gathered tile in the backward pass instead of storing it
  def tile(ix: jax.Array) -> jax.Array:
    return jnp.dot(padded[ix].reshape(row_chunk, kk * cin), w, preferred_element_type=jnp.float32)

  return jax.lax.map(tile, idx.reshape(steps, row_chunk, kk)).reshape(-1, w.shape[1])[:n]


# Smallest N for which "auto" takes the pair-tile path on CPU (measured, docs/bench_sparse.txt).
PAIR_MIN_ROWS = 512


def subm_conv3d(features: jax.Array, coords: jax.Array, mask: jax.Array, kernel: jax.Array,
                spatial_shape: Sequence[int], batch_size: int,
                neighbors: Optional[jax.Array] = None, bias: Optional[jax.Array] = None,
                row_chunk: Optional[int] = None, *, impl: str = "auto",
                tile_rows: Optional[int] = None) -> jax.Array:
  """Submanifold sparse 3D convolution (cross-correlation, stride 1, 'same' padding).

  out[i] = sum_{kz,ky,kx} kernel[kz,ky,kx].T @ features[j] over neighbours j at
  (z+kz-c, y+ky-c, x+kx-c), c = k // 2, output only at the input's active sites.

  Two exact implementations:
    * "pairs": compacted rulebook (`pair_tiles`): the centre offset as one dense GEMM, the
      other real (input, output, offset) pairs sorted by offset in tiles of T rows, then one
      gather-GEMM-scatter per used tile in a loop whose trip count is the number of used tiles
      (static shapes, capacity for all N * K pairs, so nothing can overflow). Work is
      proportional to the real pairs (~9-11 of 27 per voxel on nuScenes) instead of N * 27.
      Differentiable through a custom VJP (features and kernel); no forward-mode (jvp).
    * "gather": gathers all K offsets per row into (N, K * Cin) and does one GEMM (in row tiles
      of `row_chunk` on CPU).
  "auto" takes "pairs" on CPU for N >= PAIR_MIN_ROWS, else "gather" (accelerators: "gather").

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
    row_chunk: "gather" only: rows per gather-GEMM tile (None: ~4 MiB tiles on CPU, one tile
      elsewhere).
    impl: "auto", "pairs" or "gather".
    tile_rows: "pairs" only: rows T per pair tile (None: `pair_tile_rows(N, Cin, Cout)`).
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
  if impl not in ("auto", "pairs", "gather"):
    raise ValueError(f"impl must be 'auto', 'pairs' or 'gather', got {impl!r}")
  cout = kernel.shape[4]
  if neighbors is None:
    neighbors = neighbor_table(coords, mask, spatial_shape, batch_size, k)
  if neighbors.shape != (n, k ** 3):
    raise ValueError(f"neighbors must be (N, k^3) = {(n, k ** 3)}, got {neighbors.shape}")
  if impl == "auto":
    impl = "pairs" if jax.default_backend() == "cpu" and n >= PAIR_MIN_ROWS else "gather"
  feat = jnp.where(mask[:, None], features, 0)
  w = jnp.asarray(kernel).reshape(k ** 3, cin, cout).astype(feat.dtype)
  neighbors = jnp.asarray(neighbors, jnp.int32)
  if impl == "pairs":
    t_ = int(tile_rows) if tile_rows is not None else pair_tile_rows(n, cin, cout)
    pt = pair_tiles(neighbors, t_)
    ok = (neighbors >= 0) & (neighbors < n)
    nbr_ext = jnp.concatenate([jnp.where(ok, neighbors, n).reshape(-1), jnp.full((1,), n, jnp.int32)])
    out = _pair_conv(t_, feat, w, pt.pairs, nbr_ext, pt.num_tiles, pt.centre)
  else:
    out = _gather_conv(feat, neighbors, w, row_chunk)
  out = out.astype(feat.dtype)
  if bias is not None:
    out = out + bias
  return jnp.where(mask[:, None], out, 0)


def kernel_from_spconv(weight) -> np.ndarray:
  """spconv 2.x `SubMConv3d` / `SparseConv3d` weight (Cout, kz, ky, kx, Cin) -> our kernel
  (kz, ky, kx, Cin, Cout), e.g. to load a LION / OpenPCDet checkpoint. Both are
  cross-correlations over (z, y, x) (checked against spconv in tests/test_spconv_agreement.py)."""
  w = np.asarray(weight)
  if w.ndim != 5:
    raise ValueError(f"spconv weight must be (Cout, kz, ky, kx, Cin), got shape {w.shape}")
  return np.ascontiguousarray(np.transpose(w, (1, 2, 3, 4, 0)))


def scatter_dense(features: jax.Array, coords: jax.Array, mask: jax.Array, spatial_shape: Sequence[int],
                  batch_size: int) -> jax.Array:
  """Dense grid (B, Z, Y, X, C) with each valid voxel's features at its site (duplicates add)."""
  z_, y_, x_ = _check_shape(spatial_shape)
  c = jnp.asarray(coords, jnp.int32)
  b = jnp.where(mask, c[:, 0], batch_size)  # out of range -> dropped
  dense = jnp.zeros((batch_size, z_, y_, x_, features.shape[-1]), features.dtype)
  return dense.at[b, c[:, 1], c[:, 2], c[:, 3]].add(features, mode="drop")
