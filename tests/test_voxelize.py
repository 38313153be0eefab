"""voxelize vs a naive per-point Python reference (dict in order of first appearance)."""

import glob
import os
import math
import warnings

import numpy as np
import pytest
from conftest import SHARED_DATA
from hypothesis import given, settings, strategies as st

from mambakd_jax.data.voxelize import grid_size, spatial_shape, voxelize, voxelize_jax


def naive_voxelize(points, pcr, vs, max_voxels):
  gx, gy, gz = (int(round((pcr[i + 3] - pcr[i]) / vs[i])) for i in range(3))
  slots, pv, members = {}, [], []
  for p in points.astype(np.float32):
    if not all(math.isfinite(float(v)) for v in p):
      pv.append(-1)
      continue
    idx = [int(np.floor((p[i] - np.float32(pcr[i])) / np.float32(vs[i]))) for i in range(3)]
    if not all(0 <= idx[i] < g for i, g in enumerate((gx, gy, gz))):
      pv.append(-1)
      continue
    key = (idx[2], idx[1], idx[0])
    if key not in slots:
      if len(slots) >= max_voxels:
        pv.append(-2)
        continue
      slots[key] = len(slots)
      members.append([])
    pv.append(slots[key])
    members[slots[key]].append(p.astype(np.float64))
  return slots, np.array(pv), members


PCR = [-2.0, -2.0, -1.0, 2.0, 2.0, 1.0]
VS = [0.5, 0.5, 0.5]


def _check(points, pcr, vs, max_voxels):
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    r = voxelize(points, pcr, vs, max_voxels)
  slots, pv, members = naive_voxelize(points, pcr, vs, max_voxels)
  n = len(slots)
  assert r.mask.sum() == n and r.mask[:n].all()
  for key, s in slots.items():
    assert tuple(r.coords[s]) == key
    assert r.num_points[s] == len(members[s])
    np.testing.assert_allclose(r.mean[s], np.mean(members[s], axis=0), rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(r.point_voxel, np.where(pv < 0, -1, pv))
  assert r.num_dropped_capacity == int(np.sum(pv == -2))
  assert not r.coords[n:].any() and not r.mean[n:].any()
  return r


def test_matches_naive_with_nonfinite_and_out_of_range():
  rng = np.random.default_rng(0)
  pts = rng.uniform(-2.5, 2.5, (400, 4)).astype(np.float32)
  pts[5, 0] = np.nan
  pts[7, 2] = np.inf
  pts[9, 3] = -np.inf
  r = _check(pts, PCR, VS, 1000)
  assert r.num_dropped_nonfinite == 3
  finite = np.isfinite(pts).all(1)
  inside = finite & np.all((pts[:, :3] >= PCR[:3]) & (pts[:, :3] < PCR[3:]), axis=1)
  assert r.num_out_of_range == int(finite.sum() - inside.sum())


@pytest.mark.parametrize("layout", ["float64", "fortran", "strided"])
def test_input_layouts_match_naive(layout):
  # The column-wise fast path must not depend on dtype or memory layout of the input.
  rng = np.random.default_rng(2)
  pts = rng.uniform(-2.5, 2.5, (300, 4)).astype(np.float32)
  pts[:80, :3] = np.round(pts[:80, :3] * 2) / 2
  pts[11, 1] = np.nan
  pts[12, 3] = -np.inf
  if layout == "float64":
    pts = pts.astype(np.float64)
  elif layout == "fortran":
    pts = np.asfortranarray(pts)
  else:
    pts = np.repeat(pts, 2, axis=1)[:, ::2]
  _check(pts, PCR, VS, 40)


def test_half_open_range():
  pts = np.array([[-2.0, -2.0, -1.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0],
                  [1.99, 1.99, 0.99]], np.float32)
  r = voxelize(pts, PCR, VS, 10)
  np.testing.assert_array_equal(r.point_voxel, [0, -1, -1, -1, 1])
  np.testing.assert_array_equal(r.coords[:2], [[0, 0, 0], [3, 7, 7]])
  assert r.num_out_of_range == 3


def test_capacity_policy_warns_and_keeps_first_appearance():
  rng = np.random.default_rng(1)
  pts = rng.uniform(-2, 2, (300, 3)).astype(np.float32)
  with pytest.warns(RuntimeWarning, match="max_voxels"):
    voxelize(pts, PCR, VS, 20)
  r = _check(pts, PCR, VS, 20)
  assert r.mask.all() and r.num_dropped_capacity > 0


def test_empty_and_all_invalid():
  r = voxelize(np.zeros((0, 5), np.float32), PCR, VS, 8)
  assert not r.mask.any() and r.point_voxel.shape == (0,) and r.mean.shape == (8, 5)
  r = voxelize(np.full((3, 4), np.nan, np.float32), PCR, VS, 8)
  assert not r.mask.any() and r.num_dropped_nonfinite == 3 and (r.point_voxel == -1).all()


@pytest.mark.parametrize("bad", [np.zeros((5,), np.float32), np.zeros((5, 2), np.float32),
                                 np.zeros((5, 4), np.int32), np.zeros((2, 3, 4), np.float32)])
def test_bad_points_raise(bad):
  with pytest.raises(ValueError):
    voxelize(bad, PCR, VS, 8)


@pytest.mark.parametrize("kw", [dict(pcr=[0, 0, 0, 1, 1]), dict(vs=[0.5, 0.0, 0.5]),
                                dict(pcr=[1, 0, 0, 0, 1, 1]), dict(max_voxels=0)])
def test_bad_config_raises(kw):
  with pytest.raises(ValueError):
    voxelize(np.zeros((2, 3), np.float32), kw.get("pcr", PCR), kw.get("vs", VS), kw.get("max_voxels", 8))


def test_grid_and_spatial_shape():
  assert grid_size([-54, -54, -5, 54, 54, 3], [0.3, 0.3, 0.25]) == (360, 360, 32)
  assert spatial_shape([-54, -54, -5, 54, 54, 3], [0.3, 0.3, 0.25]) == (32, 360, 360)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.integers(1, 60), st.integers(1, 40))
def test_random_matches_naive(seed, num, cap):
  rng = np.random.default_rng(seed)
  pts = rng.uniform(-2.2, 2.2, (num, 5)).astype(np.float32)
  # Snap some points onto voxel boundaries.
  pts[: num // 3, :3] = np.round(pts[: num // 3, :3] * 2) / 2
  _check(pts, PCR, VS, cap)


def test_real_nuscenes_frame():
  files = glob.glob(os.path.join(SHARED_DATA, "mmdet3d_demo_nuscenes", "*.pcd.bin"))
  if not files:
    pytest.skip("nuScenes demo frame not available")
  pts = np.fromfile(files[0], np.float32).reshape(-1, 5)[::4]
  _check(pts, [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0], [0.3, 0.3, 0.25], 60000)


@pytest.mark.parametrize("cap", [200, 25])
def test_voxelize_jax_matches_numpy(cap):
  import jax

  rng = np.random.default_rng(3)
  pts = rng.uniform(-2.4, 2.4, (300, 4)).astype(np.float32)
  pts[:100, :3] = np.round(pts[:100, :3] * 2) / 2
  pts[3, 1] = np.nan
  pts[8, 3] = np.inf
  pmask = np.ones(300, bool)
  pmask[-10:] = False  # padded tail
  f = jax.jit(voxelize_jax, static_argnums=(2, 3, 4))
  got = f(pts, pmask, tuple(PCR), tuple(VS), cap)
  slots, pv, members = naive_voxelize(pts[:-10], PCR, VS, cap)
  n = len(slots)
  gm, gc = np.asarray(got.mask), np.asarray(got.coords)
  assert gm.sum() == n and gm[:n].all()
  for key, slot in slots.items():
    assert tuple(gc[slot]) == key
    assert int(got.num_points[slot]) == len(members[slot])
    np.testing.assert_allclose(np.asarray(got.mean[slot]), np.mean(members[slot], axis=0), rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(got.point_voxel)[:-10], np.where(pv < 0, -1, pv))
  assert (np.asarray(got.point_voxel)[-10:] == -1).all()
  assert int(got.num_dropped_nonfinite) == 2
  assert int(got.num_dropped_capacity) == int(np.sum(pv == -2))
  assert int(got.num_out_of_range) == int(np.sum(pv == -1)) - 2
