"""Box-aware voxel selection (`voxels_in_boxes`): cell-vs-box overlap against numpy + shapely.

A voxel belongs to a box when its cell's BEV square and the rotated box footprint overlap with positive
area and the two z-extents overlap (paper §III-D, box-aware Mamba KD; the cells of the distilled final
level are up to 4 m tall, so a cell centre is often outside the boxes it covers).
"""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely

from mambakd_jax.config import make_config
from mambakd_jax.distill import losses
from mambakd_jax.distill.step import DistillSpec
from mambakd_jax.ops.merge import downsampled_shape
from mambakd_jax.ops.voxels import SparseVoxels

from conftest import DATA_DIR

NUS_DIR = os.path.join(DATA_DIR, "mmdet3d_demo_nuscenes")
NUS_FRAME = os.path.join(NUS_DIR, "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin")
EPS = 1e-4   # metres: pairs closer than this to touching may go either way in float32


def _final_level(scale):
  """(base grid, final-level grid, final-level cell size, pc_range) as the KD step derives them."""
  cfg = make_config(scale)
  spec = DistillSpec.from_config(cfg)
  base = spec.base_shape()
  shape = downsampled_shape(base, (math.prod(int(s) for s in cfg.model.backbone3d.dow_strides_z), 1, 1))
  return base, shape, losses.level_voxel_size(spec.voxel_size, base, shape), spec.point_cloud_range


def _footprints(boxes, grow=0.0):
  """shapely polygons of (M, 7) boxes, each side grown by `grow` metres (negative: shrunk)."""
  polys = []
  for x, y, _, dx, dy, _, yaw in np.asarray(boxes, np.float64)[:, :7]:
    hx, hy = max(dx / 2 + grow, 0.0), max(dy / 2 + grow, 0.0)
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(x + c * u - s * v, y + s * u + c * v) for u, v in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
    polys.append(shapely.Polygon(corners))
  return polys


def naive_in_boxes(coords, mask, boxes, box_mask, voxel_size, pc_range, grow=0.0):
  """(N,) bool reference: per voxel, per box of its sample, shapely BEV intersection area > 0 and z overlap."""
  vs, lo = np.asarray(voxel_size, np.float64), np.asarray(pc_range[:3], np.float64)
  out = np.zeros(len(coords), bool)
  for b in range(boxes.shape[0]):
    keep = np.flatnonzero(box_mask[b])
    if not len(keep):
      continue
    bx = np.asarray(boxes[b][keep], np.float64)
    polys = _footprints(bx, grow)
    rows = np.flatnonzero(mask & (coords[:, 0] == b))
    cmin = coords[rows][:, [3, 2, 1]] * vs + lo
    cells = shapely.box(cmin[:, 0], cmin[:, 1], cmin[:, 0] + vs[0], cmin[:, 1] + vs[1])
    tree = shapely.STRtree(cells)
    for j, poly in enumerate(polys):
      z0, z1 = bx[j, 2] - bx[j, 5] / 2 - grow, bx[j, 2] + bx[j, 5] / 2 + grow
      for i in tree.query(poly, predicate="intersects"):
        r = rows[i]
        if out[r]:
          continue
        if shapely.intersection(cells[i], poly).area > 0 and cmin[i, 2] < z1 and z0 < cmin[i, 2] + vs[2]:
          out[r] = True
  return out


def _check_against_naive(coords, mask, boxes, box_mask, voxel_size, pc_range, got):
  """got must contain every voxel of the EPS-shrunk boxes and none outside the EPS-grown ones."""
  sure = naive_in_boxes(coords, mask, boxes, box_mask, voxel_size, pc_range, grow=-EPS)
  maybe = naive_in_boxes(coords, mask, boxes, box_mask, voxel_size, pc_range, grow=EPS)
  assert not np.any(sure & ~got), np.flatnonzero(sure & ~got)
  assert not np.any(got & ~maybe), np.flatnonzero(got & ~maybe)
  assert (maybe & ~sure).sum() <= max(2, 0.002 * mask.sum())   # near-ties are rare
  return sure, maybe


def _select(coords, mask, shape, boxes, box_mask, voxel_size, pc_range):
  vox = SparseVoxels(jnp.zeros((len(coords), 1)), jnp.asarray(coords, jnp.int32), jnp.asarray(mask),
                     tuple(shape), boxes.shape[0])
  f = jax.jit(lambda v, b, m: losses.voxels_in_boxes(v, b, m, voxel_size, pc_range))
  return np.asarray(f(vox, jnp.asarray(boxes, jnp.float32), jnp.asarray(box_mask)))


def _random_scene(rng, shape, voxel_size, pc_range, batch=2, m=8, n=1500):
  """Random boxes (small cones .. long buses, any yaw, z around the ground) and voxels mostly near them."""
  vs, lo = np.asarray(voxel_size), np.asarray(pc_range[:3])
  hi = lo + np.asarray(shape[::-1]) * vs
  boxes = np.zeros((batch, m, 9), np.float32)
  boxes[..., 3:6] = np.stack([rng.uniform(0.3, 12.0, (batch, m)), rng.uniform(0.3, 3.0, (batch, m)),
                              rng.uniform(0.3, 4.0, (batch, m))], -1)
  boxes[..., :2] = rng.uniform(lo[:2] + 2, np.minimum(hi[:2] - 2, lo[:2] + 40), (batch, m, 2))
  boxes[..., 2] = rng.uniform(lo[2] + 0.5, hi[2] - 0.5, (batch, m))
  boxes[..., 6] = rng.uniform(-np.pi, np.pi, (batch, m))
  box_mask = rng.random((batch, m)) < 0.8
  seen, rows = set(), []
  while len(rows) < n:
    b = int(rng.integers(batch))
    if rng.random() < 0.8:   # near a box: within its half-length + 1.5 m
      bx = boxes[b, rng.integers(m)]
      r = bx[3] / 2 + 1.5
      xyz = np.array([bx[0] + rng.uniform(-r, r), bx[1] + rng.uniform(-r, r), rng.uniform(lo[2], hi[2])])
    else:
      xyz = rng.uniform(lo, hi)
    idx = np.clip(np.floor((xyz - lo) / vs).astype(int), 0, np.asarray(shape[::-1]) - 1)
    key = (b, idx[2], idx[1], idx[0])
    if key not in seen:
      seen.add(key)
      rows.append(key)
  coords = np.array(rows, np.int32)
  mask = rng.random(n) < 0.9
  coords[~mask] = 0
  return coords, mask, boxes, box_mask


@pytest.mark.parametrize("seed, scale, want_shape, want_cell", [
    (0, "tiny", (2, 64, 64), (0.4, 0.4, 2.0)),
    (1, "demo", (1, 128, 128), (0.4, 0.4, 4.0)),
    (2, "nuscenes", (2, 360, 360), (0.3, 0.3, 4.0)),
])
def test_final_level_matches_shapely(seed, scale, want_shape, want_cell):
  _, shape, cell, pcr = _final_level(scale)
  assert tuple(shape) == want_shape and cell == pytest.approx(want_cell)
  rng = np.random.default_rng(seed)
  coords, mask, boxes, box_mask = _random_scene(rng, shape, cell, pcr)
  got = _select(coords, mask, shape, boxes, box_mask, cell, pcr)
  sure, _ = _check_against_naive(coords, mask, boxes, box_mask, cell, pcr, got)
  assert sure.sum() > 50 and (mask & ~sure).sum() > 50   # both outcomes are exercised


def test_hand_made_geometry():
  pcr = (-2.0, -2.0, -2.0, 2.0, 2.0, 2.0)
  vs = (0.5, 0.5, 4.0)
  shape = (1, 8, 8)
  allc = np.array([(0, 0, y, x) for y in range(8) for x in range(8)], np.int32)
  sel = lambda boxes: _select(allc, np.ones(64, bool), shape, np.asarray(boxes, np.float32)[None],
                              np.ones((1, len(boxes)), bool), vs, pcr).reshape(8, 8)
  # Axis-aligned box x in [0, 1], y in [-0.5, 0.5]: 2 x 2 cells; touching neighbours are not selected.
  got = sel([[0.5, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
  assert np.argwhere(got).tolist() == [[3, 4], [3, 5], [4, 4], [4, 5]]
  # 2 x 2 box turned by 45 degrees (the diamond |x| + |y| < sqrt 2): the cells [1, 1.5] x [0.5, 1] and
  # [1, 1.5] x [1, 1.5] lie in its axis-aligned bounding box but not in the box; the two cells beside the
  # vertex (sqrt 2, 0) overlap it. A first-quadrant cell [a, a + .5] x [b, b + .5] overlaps iff a + b < sqrt 2:
  # 6 cells per quadrant.
  got = sel([[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, math.pi / 4]])
  assert not got[5, 6] and not got[6, 6] and got[4, 6] and got[3, 6]
  assert got.sum() == 24
  ref = naive_in_boxes(allc, np.ones(64, bool), np.array([[[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, math.pi / 4]]]),
                       np.ones((1, 1), bool), vs, pcr).reshape(8, 8)
  np.testing.assert_array_equal(got, ref)
  # z: a box above the cells' z range selects nothing; one that only touches the top does not either.
  assert not sel([[0.5, 0.0, 3.0, 1.0, 1.0, 1.0, 0.0]]).any()
  assert not sel([[0.5, 0.0, 2.5, 1.0, 1.0, 1.0, 0.0]]).any()


def test_car_between_coarse_z_centres_is_selected():
  """nuScenes final level: 4 m z cells centred at -3 m and +1 m; a car spanning z -1.8 .. -0.2 m."""
  _, shape, cell, pcr = _final_level("nuscenes")
  car = np.array([[[10.0, 5.0, -1.0, 4.5, 1.9, 1.6, 0.3, 0.0, 0.0]]], np.float32)
  ix = np.arange(int((6.0 - pcr[0]) / cell[0]), int((14.0 - pcr[0]) / cell[0]))
  iy = np.arange(int((1.0 - pcr[1]) / cell[1]), int((9.0 - pcr[1]) / cell[1]))
  coords = np.array([(0, z, y, x) for z in range(2) for y in iy for x in ix], np.int32)
  mask = np.ones(len(coords), bool)
  got = _select(coords, mask, shape, car, np.ones((1, 1), bool), cell, pcr)
  centres = np.asarray(losses.voxel_centres(jnp.asarray(coords), cell, pcr))
  assert not (np.abs(centres[:, 2] - -1.0) <= 0.8).any()          # no cell centre lies in the car
  sure, _ = _check_against_naive(coords, mask, car, np.ones((1, 1), bool), cell, pcr, got)
  per_z = [got[coords[:, 1] == z].sum() for z in range(2)]
  assert per_z[0] == per_z[1] > 4.5 * 1.9 / (cell[0] * cell[1])   # both z cells, the whole footprint


def _real_frame(scale):
  pts = np.fromfile(NUS_FRAME, np.float32).reshape(-1, 5)
  with open(os.path.join(NUS_DIR, "gt_boxes_lidar.json")) as f:
    boxes = np.array([b["bbox_3d"] for b in json.load(f)["boxes"]], np.float32)
  base, shape, cell, pcr = _final_level(scale)
  lo, hi = np.asarray(pcr[:3]), np.asarray(pcr[3:])
  pts = pts[np.all((pts[:, :3] >= lo) & (pts[:, :3] < hi), 1)]
  idx = np.floor((pts[:, :3] - lo) / ((hi - lo) / np.asarray(base[::-1]))).astype(np.int64)   # base grid
  stride_z = base[0] // shape[0]
  c = np.unique(np.stack([idx[:, 2] // stride_z, idx[:, 1], idx[:, 0]], 1), axis=0)
  coords = np.concatenate([np.zeros((len(c), 1), np.int64), c], 1).astype(np.int32)
  # Boxes that hold a LiDAR point of the grid (closed boxes, numpy).
  d = pts[:, None, :3] - boxes[None, :, :3]
  cs, sn = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
  has = ((np.abs(cs * d[..., 0] + sn * d[..., 1]) <= boxes[:, 3] / 2)
         & (np.abs(-sn * d[..., 0] + cs * d[..., 1]) <= boxes[:, 4] / 2)
         & (np.abs(d[..., 2]) <= boxes[:, 5] / 2)).any(0)
  return coords, boxes, has, shape, cell, pcr


@pytest.mark.parametrize("scale", ["nuscenes", "demo"])
def test_real_frame_final_level_covers_boxes(scale):
  coords, boxes, has, shape, cell, pcr = _real_frame(scale)
  n, m = len(coords), len(boxes)
  mask = np.ones(n, bool)
  vox = SparseVoxels(jnp.zeros((n, 1)), jnp.asarray(coords), jnp.asarray(mask), tuple(shape), 1)
  # Row j: the voxels selected by box j alone.
  per_box = np.asarray(jax.jit(jax.vmap(lambda bm: losses.voxels_in_boxes(
      vox, jnp.asarray(boxes)[None], bm[None], cell, pcr)))(jnp.eye(m, dtype=bool)))
  owned = per_box.any(1)
  assert has.sum() >= 20
  assert owned[has].mean() >= 0.9, f"{owned[has].sum()} / {has.sum()} boxes with points own a voxel"
  got = per_box.any(0)
  _check_against_naive(coords, mask, boxes[None], np.ones((1, m), bool), cell, pcr, got)
