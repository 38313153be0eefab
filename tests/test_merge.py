"""Voxel merging / diffusion / expanding vs naive Python dict implementations."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erf

from mambakd_jax.ops import merge
from mambakd_jax.ops.voxels import SparseVoxels

SHAPE = (4, 6, 5)
B = 2


def random_voxels(seed, n_valid=40, n_pad=7, c=4):
  rng = np.random.default_rng(seed)
  cells = np.array(list(itertools.product(range(B), *(range(s) for s in SHAPE))))
  pick = cells[rng.choice(len(cells), n_valid, replace=False)]
  coords = np.concatenate([pick, np.zeros((n_pad, 4), int)]).astype(np.int32)
  mask = np.concatenate([np.ones(n_valid, bool), np.zeros(n_pad, bool)])
  feats = rng.normal(size=(n_valid + n_pad, c)).astype(np.float32) * mask[:, None]
  p = rng.permutation(n_valid + n_pad)
  return feats[p], coords[p], mask[p]


def test_downsample_and_sum_pool_match_dict():
  feats, coords, mask = random_voxels(0)
  stride = (2, 1, 2)
  ds = jax.jit(merge.downsample_voxels, static_argnums=(2, 3, 4, 5))(coords, mask, SHAPE, stride, None, B)
  assert ds.new_shape == (2, 6, 3)
  parents = {}
  for f, c, m in zip(feats, coords, mask):
    if m:
      key = (c[0], c[1] // 2, c[2], c[3] // 2)
      parents[key] = parents.get(key, 0) + f.astype(np.float64)
  keys = sorted(parents)
  pc = np.asarray(ds.parent_coords)
  pm = np.asarray(ds.parent_mask)
  assert pm.sum() == len(keys) and int(ds.num_dropped) == 0
  assert [tuple(r) for r in pc[: len(keys)]] == keys
  pooled = np.asarray(merge.sum_pool(jnp.asarray(feats), ds.child_to_parent, jnp.asarray(mask), len(coords)))
  for i, k in enumerate(keys):
    np.testing.assert_allclose(pooled[i], parents[k], rtol=1e-5, atol=1e-5)
  assert not pooled[len(keys):].any()
  c2p = np.asarray(ds.child_to_parent)
  for i in range(len(coords)):
    if mask[i]:
      c = coords[i]
      assert tuple(pc[c2p[i]]) == (c[0], c[1] // 2, c[2], c[3] // 2)
    else:
      assert c2p[i] == -1


def test_downsample_capacity_drops_largest_keys():
  feats, coords, mask = random_voxels(1)
  full = merge.downsample_voxels(coords, mask, SHAPE, (2, 2, 2), batch_size=B)
  n = int(np.asarray(full.parent_mask).sum())
  cap = n - 2
  ds = merge.downsample_voxels(coords, mask, SHAPE, (2, 2, 2), out_capacity=cap, batch_size=B)
  assert int(ds.num_dropped) == 2 and np.asarray(ds.parent_mask).all()
  np.testing.assert_array_equal(np.asarray(ds.parent_coords), np.asarray(full.parent_coords)[:cap])
  fc, dc = np.asarray(full.child_to_parent), np.asarray(ds.child_to_parent)
  np.testing.assert_array_equal(dc, np.where(fc < cap, fc, -1))


def naive_diffusion(coords, mask, scores, shape, ratio_num, ratio_den):
  """Returns the set of valid output coords and the set of selected rows."""
  out = {tuple(c) for c, m in zip(coords, mask) if m}
  selected = set()
  for b in range(B):
    rows = [i for i in range(len(coords)) if mask[i] and coords[i][0] == b]
    k = len(rows) * ratio_num // ratio_den
    rows.sort(key=lambda i: (-scores[i], i))
    for i in rows[:k]:
      selected.add(i)
      bb, z, y, x = coords[i]
      for dx, dy in ((-1, 1), (1, 1), (-1, -1), (1, -1)):
        out.add((bb, z, min(max(y + dy, 0), shape[1] - 1), min(max(x + dx, 0), shape[2] - 1)))
  return out, selected


@pytest.mark.parametrize("seed,ratio,num,den", [(2, 0.2, 1, 5), (3, 0.5, 1, 2), (4, 0.25, 1, 4)])
def test_diffusion_matches_naive(seed, ratio, num, den):
  feats, coords, mask = random_voxels(seed, n_valid=33)
  scores = np.random.default_rng(seed).normal(size=len(coords)).astype(np.float32)
  scores[3] = scores[4]  # a tie
  d = jax.jit(merge.diffuse_voxels, static_argnums=(3, 4, 5))(coords, mask, scores, SHAPE, B, ratio)
  n = len(coords)
  assert d.coords.shape == (merge.diffusion_capacity(n, ratio), 4)
  dc, dm, ic = np.asarray(d.coords), np.asarray(d.mask), np.asarray(d.is_copy)
  want, sel = naive_diffusion(coords, mask, scores, SHAPE, num, den)
  got = [tuple(c) for c, m in zip(dc, dm) if m]
  assert len(got) == len(set(got))           # deduplicated
  assert set(got) == want
  assert set(np.flatnonzero(np.asarray(d.selected))) == sel
  np.testing.assert_array_equal(dm[:n], mask)  # real voxels are always kept
  assert not ic[:n].any() and ic[n:].all()


def _ln(x, scale, bias, eps=1e-5):
  mu = x.mean(-1, keepdims=True)
  var = ((x - mu) ** 2).mean(-1, keepdims=True)
  return (x - mu) / np.sqrt(var + eps) * scale + bias


@pytest.mark.parametrize("diffusion,down", [(False, (2, 2, 2)), (True, (1, 1, 2))])
def test_patch_merging_and_expanding_match_naive(diffusion, down):
  feats, coords, mask = random_voxels(5, n_valid=30, c=4)
  vox = SparseVoxels(jnp.asarray(feats), jnp.asarray(coords), jnp.asarray(mask), SHAPE, B)
  mod = merge.PatchMerging3D(dim=4, down_scale_xyz=down, diffusion=diffusion, diff_scale=0.2)
  shapes = jax.eval_shape(mod.init, jax.random.PRNGKey(0), vox)  # no compile needed for init
  rng = np.random.default_rng(1)
  params = jax.tree_util.tree_map(
      lambda q: jnp.asarray(rng.normal(0.5 if q.ndim == 1 else 0.0, 0.3, q.shape), jnp.float32), shapes)
  parent, c2p = jax.jit(mod.apply)(params, vox)
  p = jax.tree_util.tree_map(np.asarray, params["params"])

  # Naive: dict of sites, explicit 27-neighbour loop.
  sites = {tuple(c): f.astype(np.float64) for c, f, m in zip(coords, feats, mask) if m}
  k = p["subm_kernel"]
  desc = {}
  for (b, z, y, x) in sites:
    acc = np.zeros(4)
    for kz, ky, kx in itertools.product(range(3), repeat=3):
      nb = (b, z + kz - 1, y + ky - 1, x + kx - 1)
      if nb in sites:
        acc += sites[nb] @ k[kz, ky, kx]
    h = _ln(acc, p["descriptor_norm"]["scale"], p["descriptor_norm"]["bias"])
    desc[(b, z, y, x)] = 0.5 * h * (1 + erf(h / np.sqrt(2)))
  children = dict(desc)
  if diffusion:
    rows = [i for i in range(len(coords)) if mask[i]]
    scores = np.zeros(len(coords), np.float32)
    for i in rows:
      scores[i] = np.mean(desc[tuple(coords[i])])
    out, _ = naive_diffusion(coords, mask, scores, SHAPE, 1, 5)
    for c in out:
      children.setdefault(c, np.zeros(4))
  sz, sy, sx = down[::-1]
  pooled = {}
  for (b, z, y, x), f in children.items():
    key = (b, z // sz, y // sy, x // sx)
    pooled[key] = pooled.get(key, 0) + f
  pc, pm, pf = np.asarray(parent.coords), np.asarray(parent.mask), np.asarray(parent.features)
  got = {tuple(c): f for c, f, m in zip(pc, pf, pm) if m}
  assert set(got) == set(pooled)
  for key, f in pooled.items():
    want = _ln(f, p["norm"]["scale"], p["norm"]["bias"])
    np.testing.assert_allclose(got[key], want, rtol=2e-4, atol=2e-4)
  assert not pf[~pm].any()
  assert parent.spatial_shape == tuple(-(-a // s) for a, s in zip(SHAPE, (sz, sy, sx)))

  # Expanding: skip + parent feature of each child.
  expanded = jax.jit(merge.PatchExpanding3D().apply)({}, parent, vox, c2p)
  ef = np.asarray(expanded.features)
  for i in range(len(coords)):
    if mask[i]:
      b, z, y, x = coords[i]
      want = feats[i] + got[(b, z // sz, y // sy, x // sx)]
      np.testing.assert_allclose(ef[i], want, rtol=1e-5, atol=1e-5)
    else:
      assert not ef[i].any()


def test_bad_stride_raises():
  with pytest.raises(ValueError):
    merge.downsampled_shape(SHAPE, (0, 1, 1))
