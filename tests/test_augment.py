"""Augmentation invariants against independent references (shapely, corner geometry, displacements)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from shapely.geometry import Point, Polygon

from mambakd_jax.data import augment as aug


def _random_scene(seed, n_boxes=4, pts_per_box=20):
  rng = np.random.default_rng(seed)
  boxes = np.concatenate([rng.uniform(-20, 20, (n_boxes, 2)), rng.uniform(-1, 1, (n_boxes, 1)),
                          rng.uniform(0.5, 5, (n_boxes, 3)), rng.uniform(-np.pi, np.pi, (n_boxes, 1)),
                          rng.uniform(-5, 5, (n_boxes, 2))], 1).astype(np.float64)
  pts = []
  for b in boxes:  # points strictly inside each box (in the box frame, then rotated)
    loc = rng.uniform(-0.45, 0.45, (pts_per_box, 3)) * b[3:6]
    c, s = np.cos(b[6]), np.sin(b[6])
    xy = np.stack([loc[:, 0] * c - loc[:, 1] * s, loc[:, 0] * s + loc[:, 1] * c], 1) + b[:2]
    pts.append(np.concatenate([xy, loc[:, 2:3] + b[2], rng.uniform(0, 255, (pts_per_box, 1)),
                               np.zeros((pts_per_box, 1))], 1))
  return np.concatenate(pts).astype(np.float64), boxes


def _corners3d(b):
  """8 corners of box b (9,) by explicit geometry."""
  out = []
  for sx in (-1, 1):
    for sy in (-1, 1):
      for sz in (-1, 1):
        lx, ly, lz = sx * b[3] / 2, sy * b[4] / 2, sz * b[5] / 2
        c, s = np.cos(b[6]), np.sin(b[6])
        out.append([b[0] + lx * c - ly * s, b[1] + lx * s + ly * c, b[2] + lz])
  return np.array(out)


def _inside_shapely(p, b):
  poly = Polygon(aug.bev_corners(b[None])[0])
  return poly.buffer(1e-6).contains(Point(p[0], p[1])) and abs(p[2] - b[2]) <= b[5] / 2 + 1e-6


def _apply(kind, pts, boxes, param):
  if kind == "flip_x":
    return aug.random_flip(pts, boxes, "x", True)
  if kind == "flip_y":
    return aug.random_flip(pts, boxes, "y", True)
  if kind == "rot":
    return aug.rotate_z(pts, boxes, param)
  if kind == "scale":
    return aug.scale(pts, boxes, 0.9 + 0.2 * (param + np.pi) / (2 * np.pi))
  return aug.translate(pts, boxes, [param, -param / 2, param / 3])


KINDS = ("flip_x", "flip_y", "rot", "scale", "trans")


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(KINDS), param=st.floats(-np.pi, np.pi))
def test_points_stay_inside_and_velocity_follows(seed, kind, param):
  pts, boxes = _random_scene(seed, 3, 8)
  p2, b2 = _apply(kind, pts, boxes, param)
  owner = np.repeat(np.arange(len(boxes)), 8)
  for p, o in zip(p2, owner):
    assert _inside_shapely(p, b2[o])
  # The transformed corner set equals the corners of the transformed box (yaw/size consistent).
  for b, bb in zip(boxes, b2):
    c1 = _apply(kind, np.concatenate([_corners3d(b), np.zeros((8, 2))], 1), b[None].copy(), param)[0][:, :3]
    c2 = _corners3d(bb)
    d = np.linalg.norm(c1[:, None] - c2[None], axis=-1)
    assert np.all(d.min(1) < 1e-6)
  # Velocity: transform(c + v dt) - transform(c) == v' dt.
  dt = 0.5
  moved = boxes.copy()
  moved[:, :2] += boxes[:, 7:9] * dt
  fake = np.concatenate([moved[:, :3], np.zeros((len(boxes), 2))], 1)
  p_moved, _ = _apply(kind, fake, boxes.copy(), param)
  np.testing.assert_allclose((p_moved[:, :2] - b2[:, :2]) / dt, b2[:, 7:9], atol=1e-6)
  assert np.all(np.abs(b2[:, 6]) <= np.pi + 1e-9)


def test_global_augment_composed_keeps_points_inside():
  pts, boxes = _random_scene(7, 5, 15)
  owner = np.repeat(np.arange(5), 15)
  for s in range(10):
    p2, b2 = aug.global_augment(pts, boxes, np.random.default_rng(s))
    assert all(_inside_shapely(p, b2[o]) for p, o in zip(p2, owner))
  a = aug.global_augment(pts, boxes, np.random.default_rng(3))
  b = aug.global_augment(pts, boxes, np.random.default_rng(3))
  np.testing.assert_array_equal(a[0], b[0])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_bev_overlap_matches_shapely(seed):
  rng = np.random.default_rng(seed)
  a = np.concatenate([rng.uniform(-4, 4, (5, 2)), np.zeros((5, 1)), rng.uniform(0.3, 4, (5, 3)),
                      rng.uniform(-np.pi, np.pi, (5, 1))], 1)
  b = np.concatenate([rng.uniform(-4, 4, (6, 2)), np.zeros((6, 1)), rng.uniform(0.3, 4, (6, 3)),
                      rng.uniform(-np.pi, np.pi, (6, 1))], 1)
  ours = aug.bev_overlap(a, b)
  pa = [Polygon(c) for c in aug.bev_corners(a)]
  pb = [Polygon(c) for c in aug.bev_corners(b)]
  for i in range(5):
    for j in range(6):
      area = pa[i].intersection(pb[j]).area
      if area > 1e-6:
        assert ours[i, j]
      elif pa[i].distance(pb[j]) > 1e-6:
        assert not ours[i, j]


def test_points_in_boxes_matches_shapely():
  pts, boxes = _random_scene(11, 4, 10)
  rng = np.random.default_rng(1)
  extra = np.concatenate([rng.uniform(-25, 25, (200, 2)), rng.uniform(-3, 3, (200, 1)),
                          np.zeros((200, 2))], 1)
  allp = np.concatenate([pts, extra])
  m = aug.points_in_boxes(allp, boxes)
  for n in range(0, len(allp), 3):
    for k in range(len(boxes)):
      assert m[n, k] == _inside_shapely(allp[n], boxes[k])


def _db(rng, name_boxes):
  db = {}
  for name, boxes in name_boxes.items():
    pts, offs = [], [0]
    for b in boxes:
      loc = rng.uniform(-0.4, 0.4, (12, 3)) * b[3:6]
      c, s = np.cos(b[6]), np.sin(b[6])
      rel = np.stack([loc[:, 0] * c - loc[:, 1] * s, loc[:, 0] * s + loc[:, 1] * c, loc[:, 2]], 1)
      pts.append(np.concatenate([rel, np.full((12, 1), 7.0), np.zeros((12, 1))], 1))
      offs.append(offs[-1] + 12)
    db[name] = {"boxes": np.asarray(boxes, np.float32), "points": np.concatenate(pts).astype(np.float32),
                "offsets": np.asarray(offs), "num_points": np.full(len(boxes), 12)}
  return db


def test_gt_sampler_no_collisions_and_points():
  rng = np.random.default_rng(0)
  classes = ["car", "pedestrian"]
  cars = [[rng.uniform(-15, 15), rng.uniform(-15, 15), 0, 4.5, 2, 1.6, rng.uniform(-3, 3), 1, 0]
          for _ in range(30)]
  peds = [[rng.uniform(-15, 15), rng.uniform(-15, 15), 0, 0.7, 0.7, 1.8, 0, 0, 0] for _ in range(30)]
  db = _db(rng, {"car": cars, "pedestrian": peds})
  sampler = aug.GTSampler(db, {"car": 6, "pedestrian": 5}, classes, min_points=5)
  scene_pts, scene_boxes = _random_scene(2, 2, 10)
  scene_pts = np.concatenate([scene_pts, np.concatenate(
      [rng.uniform(-20, 20, (400, 2)), rng.uniform(-1, 1, (400, 1)), np.zeros((400, 2))], 1)])
  labels = np.array([0, 1], np.int32)
  p2, b2, l2 = sampler(scene_pts.astype(np.float32), scene_boxes.astype(np.float32), labels,
                       np.random.default_rng(5))
  assert len(b2) > 2 and np.sum(l2 == 0) <= 6 and np.sum(l2 == 1) <= 5
  np.testing.assert_array_equal(b2[:2], scene_boxes.astype(np.float32))
  polys = [Polygon(c) for c in aug.bev_corners(b2)]
  for i in range(len(polys)):
    for j in range(i + 1, len(polys)):
      if i >= 2 or j >= 2:
        assert polys[i].intersection(polys[j]).area < 1e-9
  # every new box holds exactly its 12 pasted points (scene points inside it were removed)
  for k in range(2, len(b2)):
    inside = [_inside_shapely(p, b2[k].astype(np.float64)) for p in p2]
    assert sum(inside) == 12
  again = sampler(scene_pts.astype(np.float32), scene_boxes.astype(np.float32), labels,
                  np.random.default_rng(5))
  np.testing.assert_array_equal(again[1], b2)


def test_fade_and_bad_axis():
  assert aug.gt_sampling_enabled(0, 6, 1) and aug.gt_sampling_enabled(4, 6, 1)
  assert not aug.gt_sampling_enabled(5, 6, 1)
  assert not aug.gt_sampling_enabled(0, 1, 1)
  with pytest.raises(ValueError, match="flip axis"):
    aug.random_flip(np.zeros((1, 5)), np.zeros((1, 9)), "z", True)
