"""Sparse primitives vs dense / naive references."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.ops import sparse

SHAPE = (4, 6, 5)  # (Z, Y, X)
B = 2


def random_voxels(seed, n_valid=40, n_pad=9, c=3, shape=SHAPE, batch=B):
  """Unique random coords, shuffled, with padded rows interleaved."""
  rng = np.random.default_rng(seed)
  cells = np.array(list(itertools.product(range(batch), *(range(s) for s in shape))))
  pick = cells[rng.choice(len(cells), n_valid, replace=False)]
  coords = np.concatenate([pick, np.zeros((n_pad, 4), int)]).astype(np.int32)
  mask = np.concatenate([np.ones(n_valid, bool), np.zeros(n_pad, bool)])
  feats = rng.normal(size=(n_valid + n_pad, c)).astype(np.float32)
  feats[~mask] = rng.normal(size=(n_pad, c))  # junk in padded rows must be ignored
  perm = rng.permutation(n_valid + n_pad)
  return feats[perm], coords[perm], mask[perm]


def dense_conv_at_sites(feats, coords, mask, kernel, shape, batch):
  dense = np.zeros((batch, *shape, feats.shape[1]), np.float32)
  for f, c, m in zip(feats, coords, mask):
    if m:
      dense[tuple(c)] = f
  out = jax.lax.conv_general_dilated(jnp.asarray(dense), jnp.asarray(kernel), (1, 1, 1), "SAME",
                                     dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                                     precision=jax.lax.Precision.HIGHEST)
  out = np.asarray(out)
  return np.where(mask[:, None], out[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]], 0)


@pytest.mark.parametrize("seed,row_chunk,impl,tile_rows", [(0, None, "gather", None), (1, 8, "gather", None),
                                                         (0, None, "pairs", None), (1, None, "pairs", 4),
                                                         (2, None, "pairs", 1), (3, None, "auto", None)])
def test_subm_conv3d_equals_dense_conv(seed, row_chunk, impl, tile_rows):
  feats, coords, mask = random_voxels(seed)
  kernel = np.random.default_rng(seed + 10).normal(size=(3, 3, 3, 3, 5)).astype(np.float32)
  f = jax.jit(sparse.subm_conv3d, static_argnums=(4, 5, 8), static_argnames=("impl", "tile_rows"))
  out = np.asarray(f(feats, coords, mask, kernel, SHAPE, B, None, None, row_chunk, impl=impl, tile_rows=tile_rows))
  ref = dense_conv_at_sites(feats, coords, mask, kernel, SHAPE, B)
  np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-4)
  assert not out[~mask].any()


@pytest.mark.parametrize("impl", ["gather", "pairs"])
def test_subm_conv3d_k5_and_full_grid(impl):
  # Every site occupied (27 / 125 neighbours inside): the pair capacity must hold all N * K pairs.
  shape, k = (3, 4, 3), 5
  coords = np.array(list(itertools.product(range(1), *(range(s) for s in shape))), np.int32)
  mask = np.ones(len(coords), bool)
  feats = np.random.default_rng(0).normal(size=(len(coords), 2)).astype(np.float32)
  kernel = np.random.default_rng(1).normal(size=(k, k, k, 2, 3)).astype(np.float32)
  out = np.asarray(sparse.subm_conv3d(feats, coords, mask, kernel, shape, 1, impl=impl, tile_rows=3))
  np.testing.assert_allclose(out, dense_conv_at_sites(feats, coords, mask, kernel, shape, 1), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("tile_rows", [1, 5, 64])
def test_pair_tiles_cover_every_pair_once(tile_rows):
  feats, coords, mask = random_voxels(8, n_valid=70)
  nb = np.asarray(sparse.neighbor_table(coords, mask, SHAPE, B))
  n, kk = nb.shape
  pt = sparse.pair_tiles(nb, tile_rows)
  pairs, used = np.asarray(pt.pairs), int(pt.num_tiles)
  want = {(i, o) for i in range(n) for o in range(kk) if nb[i, o] >= 0 and not (o == kk // 2 and nb[i, o] == i)}
  tiles = pairs.reshape(-1, tile_rows)
  assert len(tiles) == -(-n * kk // tile_rows) + kk
  assert (tiles[used:] == n * kk).all()  # unused capacity is all padding
  got = []
  for t in tiles[:used]:
    real = t[t < n * kk]
    assert len(real) and real[0] == t[0] and len(set(real % kk)) == 1  # one offset per tile
    assert (np.diff(real // kk) > 0).all()                              # output rows ascending
    got += [(int(p // kk), int(p % kk)) for p in real]
  assert len(got) == len(set(got)) and set(got) == want
  np.testing.assert_array_equal(np.asarray(pt.centre), mask & (nb[:, kk // 2] == np.arange(n)))


@pytest.mark.parametrize("k", [3, 5])
def test_neighbor_table_matches_dict(k):
  feats, coords, mask = random_voxels(3, n_valid=90)
  nb = np.asarray(sparse.neighbor_table(coords, mask, SHAPE, B, k))
  lut = {tuple(c): i for i, (c, m) in enumerate(zip(coords, mask)) if m}
  r = range(-(k // 2), k // 2 + 1)
  offs = [(dz, dy, dx) for dz in r for dy in r for dx in r]
  assert nb.shape == (len(coords), k ** 3)
  for i, (c, m) in enumerate(zip(coords, mask)):
    for o, (dz, dy, dx) in enumerate(offs):
      want = lut.get((c[0], c[1] + dz, c[2] + dy, c[3] + dx), -1) if m else -1
      assert nb[i, o] == want


@pytest.mark.parametrize("row_chunk,impl,tile_rows", [(None, "gather", None), (6, "gather", None),
                                                   (None, "pairs", None), (None, "pairs", 3)])
def test_subm_conv3d_gradient_matches_dense(row_chunk, impl, tile_rows):
  feats, coords, mask = random_voxels(4, n_valid=25, c=2)
  kernel = np.random.default_rng(5).normal(size=(3, 3, 3, 2, 3)).astype(np.float32)
  w = np.random.default_rng(6).normal(size=(feats.shape[0], 3)).astype(np.float32)

  def sparse_loss(f, k):
    out = sparse.subm_conv3d(f, coords, mask, k, SHAPE, B, row_chunk=row_chunk, impl=impl, tile_rows=tile_rows)
    return jnp.sum(out * w)

  def dense_loss(f, k):
    dense = sparse.scatter_dense(f, coords, mask, SHAPE, B)
    out = jax.lax.conv_general_dilated(dense, k, (1, 1, 1), "SAME",
                                       dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                                       precision=jax.lax.Precision.HIGHEST)
    at = out[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]]
    return jnp.sum(jnp.where(mask[:, None], at, 0) * w)

  gs = jax.grad(sparse_loss, argnums=(0, 1))(feats, kernel)
  gd = jax.grad(dense_loss, argnums=(0, 1))(feats, kernel)
  for a, b in zip(gs, gd):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_unique_coords_matches_numpy_and_capacity():
  rng = np.random.default_rng(7)
  coords = np.concatenate([rng.integers(0, 2, (30, 1)), rng.integers(0, 3, (30, 3))], 1).astype(np.int32)
  mask = rng.random(30) < 0.8
  valid = coords[mask]
  want = np.unique(valid, axis=0)  # lexicographic (b, z, y, x) == linear-key order
  u = sparse.unique_coords(coords, mask, (3, 3, 3), 2, 40)
  n = len(want)
  np.testing.assert_array_equal(np.asarray(u.coords)[:n], want)
  assert np.asarray(u.mask).sum() == n and int(u.num_dropped) == 0
  inv = np.asarray(u.inverse)
  for i in range(30):
    if mask[i]:
      np.testing.assert_array_equal(want[inv[i]], coords[i])
    else:
      assert inv[i] == -1
  cap = max(1, n - 3)
  u2 = sparse.unique_coords(coords, mask, (3, 3, 3), 2, cap)
  np.testing.assert_array_equal(np.asarray(u2.coords), want[:cap])
  assert int(u2.num_dropped) == n - cap
  inv2 = np.asarray(u2.inverse)
  for i in range(30):
    expect = inv[i] if (mask[i] and inv[i] < cap) else -1
    assert inv2[i] == expect


def test_bad_inputs_raise():
  with pytest.raises(ValueError):
    sparse.key_space((400, 4000, 4000), 2)
  with pytest.raises(ValueError):
    sparse.subm_conv3d(np.zeros((3, 2), np.float32), np.zeros((3, 4), np.int32), np.ones(3, bool),
                       np.zeros((3, 3, 3, 4, 2), np.float32), SHAPE, 1)
  with pytest.raises(ValueError):
    sparse.neighbor_table(np.zeros((3, 3), np.int32), np.ones(3, bool), SHAPE, 1)
  with pytest.raises(ValueError):
    sparse.kernel_offsets(2)
  with pytest.raises(ValueError):
    sparse.subm_conv3d(np.zeros((3, 2), np.float32), np.zeros((3, 4), np.int32), np.ones(3, bool),
                       np.zeros((3, 3, 3, 2, 2), np.float32), SHAPE, 1, impl="dense")
