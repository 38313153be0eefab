"""Peer check against spconv 2.x (the sparse library LION / OpenPCDet use), on the real frames.

Optional: skipped unless `spconv` and `torch` import (`pip install torch==2.13.0 spconv==2.3.8`;
neither is a dependency of the package). spconv runs single-threaded here: its CPU convolution
gives wrong rows with more than one thread (upstream issue #679).

* `voxelize` vs `spconv.pytorch.utils.PointToVoxel.generate_voxel_with_id`: the same voxels in
  the same order, the same point -> voxel ids, the same point counts and means, also when the
  capacity overflows and for points on the range boundaries.
* `subm_conv3d` vs `spconv.pytorch.SubMConv3d` with the same weights (spconv's layout
  (Cout, kz, ky, kx, Cin) is ours (kz, ky, kx, Cin, Cout) transposed; `kernel_from_spconv`).
"""

import glob
import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")
spconv_utils = pytest.importorskip("spconv.pytorch.utils")
spconv = pytest.importorskip("spconv.pytorch")

import jax.numpy as jnp  # noqa: E402

from conftest import DATA_DIR  # noqa: E402
from mambakd_jax.bench.complexity import jittered_sweeps  # noqa: E402
from mambakd_jax.data.voxelize import spatial_shape, voxelize  # noqa: E402
from mambakd_jax.ops.sparse import kernel_from_spconv, subm_conv3d  # noqa: E402

NUSC_RANGE = [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
NUSC_VOXEL = [0.3, 0.3, 0.25]
PER_VOXEL_CAP = 64   # spconv keeps at most this many points per voxel (we keep all)


@pytest.fixture(autouse=True)
def _one_thread():
  old = torch.get_num_threads()
  torch.set_num_threads(1)
  yield
  torch.set_num_threads(old)


def _nuscenes_frame() -> np.ndarray:
  files = sorted(glob.glob(os.path.join(DATA_DIR, "mmdet3d_demo_nuscenes", "*.pcd.bin")))
  if not files:
    pytest.skip(f"nuScenes frame not found under {DATA_DIR}")
  return np.fromfile(files[0], np.float32).reshape(-1, 5)


def _spconv_voxelize(points, pcr, vs, max_voxels):
  gen = spconv_utils.PointToVoxel(vsize_xyz=list(vs), coors_range_xyz=list(pcr),
                                  num_point_features=points.shape[1], max_num_voxels=max_voxels,
                                  max_num_points_per_voxel=PER_VOXEL_CAP)
  vox, coords, num, pid = gen.generate_voxel_with_id(torch.from_numpy(points))
  return vox.numpy(), coords.numpy(), num.numpy(), pid.numpy()


def _assert_same_voxels(points, pcr, vs, max_voxels):
  import warnings
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    ours = voxelize(points, pcr, vs, max_voxels)
  vox, coords, num, pid = _spconv_voxelize(points, pcr, vs, max_voxels)
  nv = int(ours.mask.sum())
  assert nv == coords.shape[0]
  np.testing.assert_array_equal(ours.coords[:nv], coords)          # same voxels, same order
  np.testing.assert_array_equal(ours.point_voxel, pid)              # same point -> voxel ids
  np.testing.assert_array_equal(np.minimum(ours.num_points[:nv], PER_VOXEL_CAP), num)
  full = num < PER_VOXEL_CAP                                         # spconv holds every point
  mean = vox[full].sum(axis=1) / num[full][:, None]
  np.testing.assert_allclose(ours.mean[:nv][full], mean, rtol=1e-5, atol=1e-4)
  return nv


def test_voxelize_matches_point_to_voxel_on_nuscenes_frame():
  nv = _assert_same_voxels(_nuscenes_frame(), NUSC_RANGE, NUSC_VOXEL, 200_000)
  assert nv > 5000


def test_voxelize_matches_point_to_voxel_on_ten_sweeps():
  nv = _assert_same_voxels(jittered_sweeps(_nuscenes_frame(), 10), NUSC_RANGE, NUSC_VOXEL, 200_000)
  assert nv > 50_000


def test_voxelize_capacity_overflow_keeps_the_same_voxels_as_spconv():
  points = jittered_sweeps(_nuscenes_frame(), 3)
  nv = _assert_same_voxels(points, NUSC_RANGE, NUSC_VOXEL, 9000)
  assert nv == 9000


def test_voxelize_range_boundaries_match_spconv():
  rng = np.random.default_rng(1)
  pcr, vs = [-2.0, -2.0, -1.0, 2.0, 2.0, 1.0], [0.5, 0.5, 0.5]
  lo, hi = np.asarray(pcr[:3], np.float32), np.asarray(pcr[3:], np.float32)
  # Points on every voxel face, the lower and upper range edges, and just outside them.
  grid = np.stack(np.meshgrid(*[np.arange(l, h + 0.25, 0.25, dtype=np.float32) for l, h in zip(lo, hi)],
                              indexing="ij"), axis=-1).reshape(-1, 3)
  eps = np.float32(1e-4)
  near = np.concatenate([np.tile(lo - eps, (8, 1)), np.tile(hi - eps, (8, 1)), np.tile(hi, (8, 1))])
  xyz = np.concatenate([grid, near, rng.uniform(lo - 0.5, hi + 0.5, (500, 3)).astype(np.float32)])
  points = np.concatenate([xyz, rng.normal(size=(len(xyz), 1)).astype(np.float32)], axis=1)
  _assert_same_voxels(points, pcr, vs, 10_000)


@pytest.mark.parametrize("impl", ["pairs", "gather"])
def test_subm_conv3d_matches_spconv_submconv3d(impl):
  frame = _nuscenes_frame()
  shape = spatial_shape(NUSC_RANGE, NUSC_VOXEL)
  rows = []
  for b, points in enumerate([frame, jittered_sweeps(frame, 2, seed=3)[len(frame):]]):
    r = voxelize(points, NUSC_RANGE, NUSC_VOXEL, 100_000)
    nv = int(r.mask.sum())
    rows.append(np.concatenate([np.full((nv, 1), b, np.int32), r.coords[:nv]], axis=1))
  coords = np.concatenate(rows)
  rng = np.random.default_rng(0)
  cin, cout = 16, 24
  feats = rng.normal(size=(len(coords), cin)).astype(np.float32)
  conv = spconv.SubMConv3d(cin, cout, 3, bias=True, indice_key="subm")
  w = (rng.normal(size=tuple(conv.weight.shape)) * 0.1).astype(np.float32)
  bias = rng.normal(size=(cout,)).astype(np.float32)
  with torch.no_grad():
    conv.weight.copy_(torch.from_numpy(w))
    conv.bias.copy_(torch.from_numpy(bias))
    x = spconv.SparseConvTensor(torch.from_numpy(feats), torch.from_numpy(coords), list(shape), 2)
    ref = conv(x).features.numpy()
  # Padded rows (mask False) must stay inert: append some with duplicate coordinates.
  pad = 37
  feats_p = np.concatenate([feats, rng.normal(size=(pad, cin)).astype(np.float32)])
  coords_p = np.concatenate([coords, np.repeat(coords[:1], pad, axis=0)])
  mask = np.arange(len(coords_p)) < len(coords)
  out = subm_conv3d(jnp.asarray(feats_p), jnp.asarray(coords_p), jnp.asarray(mask),
                    jnp.asarray(kernel_from_spconv(w)), shape, 2, bias=jnp.asarray(bias), impl=impl)
  out = np.asarray(out)
  np.testing.assert_allclose(out[:len(coords)], ref, rtol=1e-4, atol=2e-5)
  np.testing.assert_array_equal(out[len(coords):], 0.0)
