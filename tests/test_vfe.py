"""DynamicVoxelVFE vs a naive per-voxel numpy computation with the same parameters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.data.voxelize import voxelize
from mambakd_jax.models.vfe import DynamicVoxelVFE

PCR = (-2.0, -2.0, -1.0, 2.0, 2.0, 1.0)
VS = (0.5, 0.5, 0.5)


def _batch(seed, b=2, p=120, v=64):
  rng = np.random.default_rng(seed)
  pts = np.zeros((b, p, 5), np.float32)
  pm = np.zeros((b, p), bool)
  pv = np.full((b, p), -1, np.int32)
  vc = np.zeros((b, v, 3), np.int32)
  vm = np.zeros((b, v), bool)
  for i in range(b):
    n = p - 20 * i
    cloud = rng.uniform(-2.3, 2.3, (n, 5)).astype(np.float32)
    r = voxelize(cloud, PCR, VS, v)
    pts[i, :n] = cloud
    pm[i, :n] = True
    pv[i, :n] = r.point_voxel
    vc[i], vm[i] = r.coords, r.mask
  pts[~pm] = 7.0  # junk in padded points must not matter
  return pts, pm, pv, vc, vm


def _bn(x, stats, scale, bias, eps=1e-3):
  mean, var = stats
  return (x - mean) / np.sqrt(var + eps) * scale + bias


def naive_vfe(params, pts, pm, pv, vc, vm, train, stats=None):
  b, p, f = pts.shape
  v = vc.shape[1]
  valid = [(i, j) for i in range(b) for j in range(p) if pm[i, j] and pv[i, j] >= 0]
  dec = {}
  for i, j in valid:
    s = pv[i, j]
    members = [pts[i, k, :3].astype(np.float64) for k in range(p) if pm[i, k] and pv[i, k] == s]
    mean = np.mean(members, axis=0)
    z, y, x = vc[i, s]
    centre = np.array([x, y, z]) * np.array(VS) + np.array(VS) / 2 + np.array(PCR[:3])
    xyz = pts[i, j, :3].astype(np.float64)
    dec[(i, j)] = np.concatenate([pts[i, j].astype(np.float64), xyz - mean, xyz - centre])
  x1 = {k: d @ params["pfn1_linear"]["kernel"] for k, d in dec.items()}
  a = np.stack(list(x1.values()))
  st1 = (a.mean(0), a.var(0)) if train else stats[0]
  x1 = {k: np.maximum(_bn(h, st1, params["pfn1_norm"]["scale"], params["pfn1_norm"]["bias"]), 0) for k, h in x1.items()}
  vmax1 = {}
  for (i, j), h in x1.items():
    key = (i, pv[i, j])
    vmax1[key] = np.maximum(vmax1.get(key, h), h)
  x2 = {(i, j): np.concatenate([h, vmax1[(i, pv[i, j])]]) @ params["pfn2_linear"]["kernel"] for (i, j), h in x1.items()}
  a = np.stack(list(x2.values()))
  st2 = (a.mean(0), a.var(0)) if train else stats[1]
  x2 = {k: np.maximum(_bn(h, st2, params["pfn2_norm"]["scale"], params["pfn2_norm"]["bias"]), 0) for k, h in x2.items()}
  out = np.zeros((b * v, x2[valid[0]].shape[0]))
  for (i, j), h in x2.items():
    out[i * v + pv[i, j]] = np.maximum(out[i * v + pv[i, j]], h)
  return out, (st1, st2)


@pytest.mark.parametrize("train", [True, False])
def test_vfe_matches_naive(train):
  pts, pm, pv, vc, vm = _batch(0)
  mod = DynamicVoxelVFE(num_filters=(8, 6), point_cloud_range=PCR, voxel_size=VS)
  shapes = jax.eval_shape(lambda *a: mod.init(jax.random.PRNGKey(0), *a, True), pts, pm, pv, vc, vm)
  rng = np.random.default_rng(2)
  rand = lambda lo, q: jnp.asarray(lo + 0.3 * rng.random(q.shape), jnp.float32)
  params = jax.tree_util.tree_map(lambda q: rand(-0.15 if q.ndim == 2 else 0.8, q), shapes["params"])
  stats = jax.tree_util.tree_map(lambda q: rand(0.2, q), shapes["batch_stats"])  # non-trivial stats
  fwd = jax.jit(lambda pr, bs, *a: mod.apply({"params": pr, "batch_stats": bs}, *a, train=train,
                                             mutable=["batch_stats"]))
  out, new_vars = fwd(params, stats, pts, pm, pv, vc, vm)
  npp = jax.tree_util.tree_map(np.asarray, params)
  nps = jax.tree_util.tree_map(np.asarray, stats)
  run = None if train else ((nps["pfn1_norm"]["mean"], nps["pfn1_norm"]["var"]),
                            (nps["pfn2_norm"]["mean"], nps["pfn2_norm"]["var"]))
  want, (s1, _) = naive_vfe(npp, pts, pm, pv, vc, vm, train, run)
  np.testing.assert_allclose(np.asarray(out.features), want, rtol=1e-4, atol=1e-4)
  assert out.features.shape == (2 * 64, 6)
  assert out.spatial_shape == (4, 8, 8) and out.batch_size == 2
  np.testing.assert_array_equal(np.asarray(out.mask), vm.reshape(-1))
  co = np.asarray(out.coords)
  for i in range(2):
    for s in range(64):
      if vm[i, s]:
        np.testing.assert_array_equal(co[i * 64 + s], [i, *vc[i, s]])
  if train:  # running mean moves by 1% towards the masked batch mean
    np.testing.assert_allclose(np.asarray(new_vars["batch_stats"]["pfn1_norm"]["mean"]),
                               0.99 * nps["pfn1_norm"]["mean"] + 0.01 * s1[0], rtol=1e-4, atol=1e-5)


def test_vfe_bad_shapes_raise():
  pts, pm, pv, vc, vm = _batch(1)
  mod = DynamicVoxelVFE(num_filters=(8, 6), point_cloud_range=PCR, voxel_size=VS)
  with pytest.raises(ValueError):
    mod.init(jax.random.PRNGKey(0), pts, pm[:, :5], pv, vc, vm, True)
  with pytest.raises(ValueError):
    DynamicVoxelVFE(num_filters=(7, 6), point_cloud_range=PCR, voxel_size=VS).init(
        jax.random.PRNGKey(0), pts, pm, pv, vc, vm, True)
