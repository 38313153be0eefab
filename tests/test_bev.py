"""Height compression and BEV-cell lookup vs naive loops."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from mambakd_jax.ops import bev
from mambakd_jax.ops.voxels import SparseVoxels


def _voxels(seed, shape=(2, 5, 7), b=2, n=25, c=3, pad=4):
  rng = np.random.default_rng(seed)
  cells = np.array(list(itertools.product(range(b), *(range(s) for s in shape))))
  pick = cells[rng.choice(len(cells), n, replace=False)]
  coords = np.concatenate([pick, np.zeros((pad, 4), int)]).astype(np.int32)
  mask = np.arange(n + pad) < n
  feats = rng.normal(size=(n + pad, c)).astype(np.float32)
  return feats, coords, mask


def test_height_compress_channel_order():
  shape, b, c = (2, 5, 7), 2, 3
  feats, coords, mask = _voxels(0, shape, b, c=c)
  vox = SparseVoxels(jnp.asarray(feats), jnp.asarray(coords), jnp.asarray(mask), shape, b)
  out = np.asarray(jax.jit(bev.height_compress)(vox))
  assert out.shape == (b, 5, 7, c * 2)
  want = np.zeros((b, 5, 7, c * 2), np.float32)
  for f, (bb, z, y, x), m in zip(feats, coords, mask):
    if m:
      for ch in range(c):
        want[bb, y, x, ch * 2 + z] = f[ch]   # index c*Z + z
  np.testing.assert_array_equal(out, want)


def test_bev_cell_and_gather():
  shape = (2, 5, 7)
  feats, coords, mask = _voxels(1, shape)
  for stride in (1, 2):
    cell = bev.bev_cell_of_voxel(jnp.asarray(coords), shape, stride)
    w = -(-7 // stride)
    for i, (bb, z, y, x) in enumerate(coords):
      assert int(cell.batch[i]) == bb and int(cell.y[i]) == y // stride and int(cell.x[i]) == x // stride
      assert int(cell.flat[i]) == (y // stride) * w + x // stride
  vox = SparseVoxels(jnp.asarray(feats), jnp.asarray(coords), jnp.asarray(mask), shape, 2)
  m = np.asarray(bev.height_compress(vox))
  g = np.asarray(bev.gather_bev(jnp.asarray(m), jnp.asarray(coords), jnp.asarray(mask)))
  for i, (bb, z, y, x) in enumerate(coords):
    np.testing.assert_array_equal(g[i], m[bb, y, x] if mask[i] else 0)
