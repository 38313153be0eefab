"""LION's window ordering and fixed-size grouping of sparse voxels (FlattenedWindowMapping, 'v2').

Order ('x' direction): lexicographic over (b, wx, wy, wz, lx, ly, lz) with window index
`w = (coord + shift) // W` and in-window coordinate `l = (coord + shift) % W` per axis, where
shift = W // 2 per axis when enabled. The 'y' direction swaps the roles of x and y:
(b, wy, wx, wz, ly, lx, lz). Valid rows come first in that order, padded rows last.

Grouping: the sorted voxels of each sample b are cut into ceil(N_b / G) groups of G slots,
samples back to back. The G - r tail slots of a sample's last group (r = N_b mod G != 0) are
filled with duplicates (LION's rule): the sources at the same offsets of the previous group when
the sample has >= 2 groups, otherwise the sample's own voxels repeated cyclically from its first.
Duplicates are computed but never written back.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp

from mambakd_jax.ops.sparse import _check_coords, _check_shape, stable_argsort

_INT32_MAX = 2 ** 31 - 1


def _window_parts(coords: jax.Array, spatial_shape: Sequence[int], window_shape_xyz: Sequence[int],
                  direction: str, shift: bool) -> Tuple[jax.Array, jax.Array, jax.Array]:
  """(batch, window_id, local_id) int32 per row for the given direction."""
  if direction not in ("x", "y"):
    raise ValueError(f"direction must be 'x' or 'y', got {direction!r}")
  (nx, ny, nz), (wx_, wy_, wz_) = _window_counts(spatial_shape, window_shape_xyz)
  c = jnp.asarray(coords, jnp.int32)
  sx, sy, sz = (wx_ // 2, wy_ // 2, wz_ // 2) if shift else (0, 0, 0)
  x = c[:, 3] + sx
  y = c[:, 2] + sy
  z = c[:, 1] + sz
  wx, lx = x // wx_, x % wx_
  wy, ly = y // wy_, y % wy_
  wz, lz = z // wz_, z % wz_
  if direction == "x":
    win = (wx * ny + wy) * nz + wz
    loc = (lx * wy_ + ly) * wz_ + lz
  else:
    win = (wy * nx + wx) * nz + wz
    loc = (ly * wx_ + lx) * wz_ + lz
  return c[:, 0], win, loc


def _window_counts(spatial_shape: Sequence[int], window_shape_xyz: Sequence[int]):
  """((nx, ny, nz) windows per axis, one extra for the half-window shift; (Wx, Wy, Wz))."""
  z_, y_, x_ = _check_shape(spatial_shape)
  if len(window_shape_xyz) != 3 or min(window_shape_xyz) < 1:
    raise ValueError(f"window_shape_xyz must be 3 positive ints (Wx, Wy, Wz), got {window_shape_xyz}")
  wx_, wy_, wz_ = (int(v) for v in window_shape_xyz)
  counts = (math.ceil(x_ / wx_) + 1, math.ceil(y_ / wy_) + 1, math.ceil(z_ / wz_) + 1)
  if math.prod(counts) >= _INT32_MAX or wx_ * wy_ * wz_ >= _INT32_MAX:
    raise ValueError("window index space overflows int32")
  return counts, (wx_, wy_, wz_)


def window_sort_order(coords: jax.Array, mask: jax.Array, spatial_shape: Sequence[int],
                      window_shape_xyz: Sequence[int], direction: str, shift: bool,
                      batch_size: Optional[int] = None) -> jax.Array:
  """Permutation (N,) int32: valid rows in LION's key order for `direction`, then padded rows.

  LION's scalar key `(b*Nwin + win) * Wx*Wy*Wz + loc`. With `batch_size` given and the key
  space B * Nwin * Wvol below 2**31 it is sorted as one int32 key (padded rows keyed past
  every valid one) by `sparse.stable_argsort`, a native radix sort on CPU; otherwise as a multi-key
  `lax.sort` that cannot overflow.
  Both give the same permutation (valid keys are unique, padded rows keep their row order).
  """
  _check_coords(coords, mask)
  b, win, loc = _window_parts(coords, spatial_shape, window_shape_xyz, direction, shift)
  iota = jnp.arange(coords.shape[0], dtype=jnp.int32)
  counts, wshape = _window_counts(spatial_shape, window_shape_xyz)
  nwin, vol = math.prod(counts), math.prod(wshape)
  if batch_size is not None and int(batch_size) * nwin * vol < _INT32_MAX:
    key = jnp.where(mask, (b * nwin + win) * vol + loc, _INT32_MAX)
    return stable_argsort(key)
  invalid = (~mask).astype(jnp.int32)
  b = jnp.where(mask, b, 0)
  win = jnp.where(mask, win, 0)
  loc = jnp.where(mask, loc, 0)
  *_, perm = jax.lax.sort((invalid, b, win, loc, iota), num_keys=5)
  return perm


class GroupLayout(NamedTuple):
  """Where each voxel goes in the (num_groups, G) layout.

  flat2win: (num_groups * G,) int32 voxel row feeding each slot (0 for unused slots).
  win_mask: (num_groups, G) bool, True for slots that are computed (real + tail duplicates).
  win_valid: (num_groups, G) bool, True for real slots only.
  win2flat: (N,) int32 slot of each voxel; -1 for padded rows.
  num_used_groups: () int32 groups actually used.
  """

  flat2win: jax.Array
  win_mask: jax.Array
  win_valid: jax.Array
  win2flat: jax.Array
  num_used_groups: jax.Array


def default_num_groups(num_rows: int, group_size: int, batch_size: int) -> int:
  """The smallest static group count that always suffices: floor((N - B) / G) + B (N when N < B).

  Sample b needs ceil(c_b / G) groups, with sum_b c_b <= N: the most groups come from B - 1 samples
  of one row and the rest in one sample. Every group past the used ones still costs its rows in the
  dense layers, so there is no spare one."""
  n, g, b = int(num_rows), int(group_size), int(batch_size)
  return max(1, n if n < b else (n - b) // g + b)


def make_groups(coords: jax.Array, mask: jax.Array, perm: jax.Array, batch_size: int, group_size: int,
                num_groups: Optional[int] = None) -> GroupLayout:
  """Builds LION's padded group layout from a window order `perm` (valid rows first).

  Args:
    coords: (N, 4) int32 (batch, z, y, x); valid rows must have 0 <= batch < batch_size.
    mask: (N,) bool.
    perm: (N,) int32 from `window_sort_order`.
    batch_size: B.
    group_size: G.
    num_groups: static number of groups; None = `default_num_groups` (always enough). Groups
      beyond `num_groups` would be lost, so pass at least the default.
  """
  _check_coords(coords, mask)
  n = coords.shape[0]
  if n == 0:
    raise ValueError("make_groups needs at least one row (padded arrays have N >= 1)")
  g_ = int(group_size)
  if g_ < 1:
    raise ValueError(f"group_size must be >= 1, got {group_size}")
  if num_groups is None:
    num_groups = default_num_groups(n, g_, batch_size)
  bvox = jnp.where(mask, coords[:, 0].astype(jnp.int32), batch_size)
  counts = jax.ops.segment_sum(mask.astype(jnp.int32), bvox, num_segments=batch_size + 1)[:batch_size]
  starts = jnp.cumsum(counts) - counts                      # first sorted index of each sample
  ngroups = (counts + g_ - 1) // g_
  gends = jnp.cumsum(ngroups)
  gstarts = gends - ngroups
  total = gends[-1]

  # win2flat: sorted position i of a valid row -> slot.
  sorted_b = bvox[perm]
  sorted_valid = mask[perm]
  i = jnp.arange(n, dtype=jnp.int32)
  bs = jnp.minimum(sorted_b, batch_size - 1)
  slot_sorted = gstarts[bs] * g_ + (i - starts[bs])
  slot_sorted = jnp.where(sorted_valid, slot_sorted, -1)
  win2flat = jnp.full((n,), -1, jnp.int32).at[perm].set(slot_sorted.astype(jnp.int32))

  # flat2win: slot t -> source voxel row.
  t = jnp.arange(num_groups * g_, dtype=jnp.int32)
  g = t // g_
  o = t % g_
  used = g < total
  b = jnp.clip(jnp.searchsorted(gends, g, side="right"), 0, batch_size - 1)
  nb = counts[b]
  j = (g - gstarts[b]) * g_ + o
  real = used & (j < nb)
  tail = jnp.where(ngroups[b] >= 2, j - g_, j % jnp.maximum(nb, 1))
  src = jnp.where(real, j, tail)
  src_sorted = jnp.clip(starts[b] + src, 0, n - 1)
  flat2win = jnp.where(used, perm[src_sorted], 0).astype(jnp.int32)
  return GroupLayout(flat2win, used.reshape(num_groups, g_), real.reshape(num_groups, g_), win2flat,
                     total.astype(jnp.int32))


def gather_groups(features: jax.Array, layout: GroupLayout) -> jax.Array:
  """(N, C) -> (num_groups, G, C); unused slots are zero, tail slots hold duplicates."""
  ng, g_ = layout.win_mask.shape
  out = features[layout.flat2win].reshape(ng, g_, features.shape[-1])
  return jnp.where(layout.win_mask[..., None], out, 0)


def scatter_groups(grouped: jax.Array, layout: GroupLayout, features: jax.Array) -> jax.Array:
  """Writes each voxel's real slot back: (num_groups, G, C) -> (N, C); padded rows keep `features`."""
  flat = grouped.reshape(-1, grouped.shape[-1])
  w = layout.win2flat
  return jnp.where((w >= 0)[:, None], flat[jnp.maximum(w, 0)], features).astype(grouped.dtype)


def lion_layer_apply(features: jax.Array, coords: jax.Array, mask: jax.Array, spatial_shape: Sequence[int],
                     batch_size: int, window_shape: Sequence[int], group_size: int, direction: str,
                     shift: bool, fn: Callable[[jax.Array, jax.Array], jax.Array],
                     num_groups: Optional[int] = None) -> jax.Array:
  """One LION direction pass: order, group, `fn`, scatter back.

  Args:
    features: (N, C); coords (N, 4); mask (N,).
    window_shape: (Wx, Wy, Wz).
    fn: maps (num_groups, G, C) features and the (num_groups, G) computed-slot mask to
      (num_groups, G, C').
  Returns:
    (N, C'); padded rows are zero.
  """
  perm = window_sort_order(coords, mask, spatial_shape, window_shape, direction, shift, batch_size)
  layout = make_groups(coords, mask, perm, batch_size, group_size, num_groups)
  out = fn(gather_groups(features, layout), layout.win_mask)
  zeros = jnp.zeros(features.shape[:1] + out.shape[-1:], out.dtype)
  return scatter_groups(out, layout, zeros)
