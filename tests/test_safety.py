"""Corridor check (deploy/safety.py) against shapely polygons."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon, box as sbox
from shapely import affinity

from mambakd_jax.deploy import safety

NAMES = ("car", "pedestrian", "bicycle")


def _shapely_box(b, margin=0.0):
  p = sbox(-b[3] / 2 - margin, -b[4] / 2 - margin, b[3] / 2 + margin, b[4] / 2 + margin)
  p = affinity.rotate(p, b[6], origin=(0, 0), use_radians=True)
  return affinity.translate(p, b[0], b[1])


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 31 - 1))
def test_overlap_matches_shapely(seed):
  rng = np.random.default_rng(seed)
  n = 30
  boxes = np.zeros((n, 7))
  boxes[:, 0] = rng.uniform(-3, 12, n)
  boxes[:, 1] = rng.uniform(-4, 4, n)
  boxes[:, 3:6] = rng.uniform(0.2, 4.0, (n, 3))
  boxes[:, 6] = rng.uniform(-math.pi, math.pi, n)
  cor = safety.Corridor(width=rng.uniform(0.5, 3), length=rng.uniform(1, 8), start=rng.uniform(-1, 2))
  margin = float(rng.uniform(0, 0.5))
  got = safety.quads_overlap(safety.box_corners_bev(boxes, margin), cor.corners())
  poly = Polygon(cor.corners())
  ref = np.array([_shapely_box(b, margin).intersects(poly) for b in boxes])
  np.testing.assert_array_equal(got, ref)


def test_check_corridor_classes_scores_and_transform():
  boxes = np.array([
      [3.0, 0.2, 0, 0.6, 0.6, 1.7, 0.3, 0, 0],     # pedestrian in the path
      [3.0, 0.0, 0, 4.0, 1.8, 1.5, 0.0, 0, 0],     # car in the path (not a chosen class)
      [3.0, 5.0, 0, 0.6, 0.6, 1.7, 0.0, 0, 0],     # pedestrian beside the path
      [1.5, -0.1, 0, 0.6, 0.6, 1.7, 0.0, 0, 0],    # pedestrian in the path but low score
      [2.0, 0.0, 0, 0.6, 0.6, 1.7, 0.0, 0, 0],     # padded row
  ])
  labels = np.array([1, 0, 1, 1, 1])
  scores = np.array([0.9, 0.9, 0.9, 0.1, 0.9])
  mask = np.array([True, True, True, True, False])
  cor = safety.Corridor(width=1.0, length=6.0)
  r = safety.check_corridor(boxes, labels, NAMES, cor, scores, mask, classes=("Pedestrian",))
  assert r.in_path and r.hit_indices.tolist() == [0] and r.hit_classes == ["pedestrian"]
  assert r.num_considered == 2
  corners = safety.box_corners_bev(boxes[:1])
  assert r.nearest_distance == pytest.approx(corners[0, :, 0].min())
  r_all = safety.check_corridor(boxes, labels, NAMES, cor, scores, mask, classes=())
  assert r_all.hit_indices.tolist() == [0, 1]
  # A sensor with y forward (nuScenes LIDAR_TOP): the same scene rotated by +90 deg.
  rot = boxes.copy()
  rot[:, 0], rot[:, 1] = -boxes[:, 1], boxes[:, 0]
  rot[:, 6] += math.pi / 2
  r_rot = safety.check_corridor(rot, labels, NAMES, cor, scores, mask,
                                sensor_to_robot=safety.yaw_transform(-math.pi / 2))
  assert r_rot.hit_indices.tolist() == [0]
  assert r_rot.nearest_distance == pytest.approx(r.nearest_distance)
  none = safety.check_corridor(np.zeros((0, 9)), np.zeros((0,), int), NAMES, cor)
  assert not none.in_path and none.nearest_distance == float("inf")


def test_bad_input():
  cor = safety.Corridor(1.0, 2.0)
  with pytest.raises(ValueError, match="width"):
    safety.Corridor(0.0, 2.0)
  with pytest.raises(ValueError, match="not in the detector"):
    safety.check_corridor(np.zeros((1, 7)), np.zeros(1, int), NAMES, cor, classes=("dog",))
  with pytest.raises(ValueError, match="boxes"):
    safety.check_corridor(np.zeros((1, 5)), np.zeros(1, int), NAMES, cor)
  with pytest.raises(ValueError, match="4x4 or 3x3"):
    safety.check_corridor(np.ones((1, 7)), np.ones(1, int), NAMES, cor, sensor_to_robot=np.eye(2))
