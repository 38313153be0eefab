"""ops/boxes.py against shapely polygons and naive numpy loops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from mambakd_jax.ops import boxes as B


def _rand_boxes(rng, n, spread=3.0):
  return np.concatenate([
      rng.uniform(-spread, spread, (n, 2)), rng.uniform(-1, 1, (n, 1)),
      rng.uniform(0.3, 4.0, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1)), rng.normal(size=(n, 2))],
      1).astype(np.float32)


def _poly(box):
  """Independent corner construction (numpy rotation matrix)."""
  x, y, _, dx, dy, _, yaw = [float(v) for v in box[:7]]
  rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
  local = np.array([[dx, dy], [-dx, dy], [-dx, -dy], [dx, -dy]]) / 2
  return Polygon(local @ rot.T + [x, y])


def _ref_iou_bev(a, b):
  out = np.zeros((len(a), len(b)))
  for i in range(len(a)):
    for j in range(len(b)):
      pa, pb = _poly(a[i]), _poly(b[j])
      out[i, j] = pa.intersection(pb).area / pa.union(pb).area
  return out


def _ref_iou3d(a, b):
  out = np.zeros((len(a), len(b)))
  for i in range(len(a)):
    for j in range(len(b)):
      inter = _poly(a[i]).intersection(_poly(b[j])).area
      top = min(a[i, 2] + a[i, 5] / 2, b[j, 2] + b[j, 5] / 2)
      bot = max(a[i, 2] - a[i, 5] / 2, b[j, 2] - b[j, 5] / 2)
      vi = inter * max(top - bot, 0.0)
      va, vb = np.prod(a[i, 3:6]), np.prod(b[j, 3:6])
      out[i, j] = vi / (va + vb - vi)
  return out


def test_corners_match_independent_rotation():
  rng = np.random.default_rng(0)
  bx = _rand_boxes(rng, 5)
  c = np.asarray(B.boxes_bev_corners(bx))
  for i in range(5):
    np.testing.assert_allclose(c[i], np.asarray(_poly(bx[i]).exterior.coords)[:4], atol=1e-5)


def test_rotated_iou_bev_vs_shapely_random():
  rng = np.random.default_rng(1)
  a, b = _rand_boxes(rng, 12), _rand_boxes(rng, 17)
  got = np.asarray(jax.jit(B.rotated_iou_bev)(a, b))
  ref = _ref_iou_bev(a, b)
  assert (ref > 0).mean() > 0.2  # the case mix really overlaps
  np.testing.assert_allclose(got, ref, atol=2e-5)


def test_rotated_iou_special_cases():
  base = np.array([0, 0, 0, 4, 2, 1, 0.0], np.float32)
  cases = np.stack([
      base,                                          # identical -> 1
      base + [10, 0, 0, 0, 0, 0, 0],                  # disjoint -> 0
      base + [0, 0, 0, 0, 0, 0, np.pi],               # same rectangle rotated by pi -> 1
      base + [0, 0, 0, 0, 0, 0, np.pi / 4],           # 45 degrees
      base + [4, 0, 0, 0, 0, 0, 0],                   # touching along an edge -> 0
      base + [2, 0, 0, 0, 0, 0, 0],                   # half overlap sharing collinear edges
      np.array([0.3, 0.1, 0, 1, 0.5, 1, 0.7], np.float32),  # fully contained
      base + [0, 0, 0, 0, 0, 0, np.pi / 2],           # cross shape
  ]).astype(np.float32)
  got = np.asarray(B.rotated_iou_bev(base[None], cases))[0]
  ref = _ref_iou_bev(base[None], cases)[0]
  np.testing.assert_allclose(got, ref, atol=2e-5)
  np.testing.assert_allclose(got[[0, 1, 2, 4, 5]], [1, 0, 1, 0, 1 / 3], atol=2e-5)


@settings(max_examples=25, deadline=None)
@given(st.floats(-2, 2), st.floats(-2, 2), st.floats(-3.2, 3.2), st.floats(0.2, 5), st.floats(0.2, 5),
       st.floats(-3.2, 3.2))
def test_rotated_iou_hypothesis(x, y, yaw, dx, dy, yaw0):
  a = np.array([[0, 0, 0, 2.5, 1.2, 1, yaw0]], np.float32)
  b = np.array([[x, y, 0, dx, dy, 1, yaw]], np.float32)
  np.testing.assert_allclose(np.asarray(B.rotated_iou_bev(a, b)), _ref_iou_bev(a, b), atol=5e-5)


def test_iou3d_and_aligned_vs_shapely():
  rng = np.random.default_rng(2)
  a, b = _rand_boxes(rng, 9), _rand_boxes(rng, 9)
  ref = _ref_iou3d(a, b)
  np.testing.assert_allclose(np.asarray(B.iou3d(a, b)), ref, atol=2e-5)
  np.testing.assert_allclose(np.asarray(B.aligned_iou3d(a, b)), np.diag(ref), atol=2e-5)
  np.testing.assert_allclose(np.asarray(B.aligned_iou_bev(a, b)), np.diag(_ref_iou_bev(a, b)), atol=2e-5)


def test_iou_far_from_origin_float32():
  rng = np.random.default_rng(3)
  a, b = _rand_boxes(rng, 6, spread=1.0), _rand_boxes(rng, 6, spread=1.0)
  a[:, :2] += 50.0
  b[:, :2] += 50.0
  np.testing.assert_allclose(np.asarray(B.rotated_iou_bev(a, b)), _ref_iou_bev(a, b), atol=2e-4)


def _naive_nms(boxes, scores, mask, thresh, max_out):
  order = sorted([i for i in range(len(scores)) if mask[i]], key=lambda i: (-scores[i], i))
  kept = []
  for i in order:
    if all(_ref_iou_bev(boxes[i:i + 1], boxes[k:k + 1])[0, 0] <= thresh for k in kept):
      kept.append(i)
  return kept[:max_out]


@pytest.mark.parametrize("seed,thresh,max_out", [(0, 0.2, 30), (1, 0.1, 5), (2, 0.5, 30)])
def test_nms_vs_naive_greedy(seed, thresh, max_out):
  rng = np.random.default_rng(seed)
  bx = _rand_boxes(rng, 30, spread=4.0)
  sc = rng.uniform(size=30).astype(np.float32)
  mask = rng.uniform(size=30) > 0.2
  idx, km = jax.jit(B.nms_rotated, static_argnums=(3, 4))(bx, sc, mask, thresh, max_out)
  got = np.asarray(idx)[np.asarray(km)].tolist()
  assert got == _naive_nms(bx, sc, mask, thresh, max_out)
  assert not np.asarray(km)[len(got):].any()


def test_nms_all_masked():
  bx = _rand_boxes(np.random.default_rng(0), 4)
  idx, km = B.nms_rotated(bx, np.ones(4, np.float32), np.zeros(4, bool), 0.2, 3)
  assert idx.shape == (3,) and not np.asarray(km).any()


def _naive_points_in_boxes(pts, boxes, bmask):
  out = np.zeros((len(pts), len(boxes)), bool)
  for n, p in enumerate(pts):
    for m, b in enumerate(boxes):
      if not bmask[m]:
        continue
      d = p[:2] - b[:2]
      c, s = np.cos(-b[6]), np.sin(-b[6])
      lx, ly = c * d[0] - s * d[1], s * d[0] + c * d[1]
      out[n, m] = (abs(lx) <= b[3] / 2 + 1e-9 and abs(ly) <= b[4] / 2 + 1e-9
                   and abs(p[2] - b[2]) <= b[5] / 2 + 1e-9)
  return out


def test_points_in_boxes_vs_loop():
  rng = np.random.default_rng(4)
  bx = _rand_boxes(rng, 6)
  pts = rng.uniform(-5, 5, (400, 3)).astype(np.float32)
  pts[:, 2] = rng.uniform(-2, 2, 400)
  bmask = np.array([1, 1, 0, 1, 1, 1], bool)
  got = np.asarray(B.points_in_boxes(pts, bx, bmask))
  ref = _naive_points_in_boxes(pts.astype(np.float64), bx.astype(np.float64), bmask)
  assert got.sum() > 10
  # Allow disagreement only for points within float32 rounding of a face.
  assert (got != ref).sum() <= 1
  np.testing.assert_array_equal(np.asarray(B.points_in_any_box(pts, bx, bmask)), got.any(1))


def test_points_in_boxes_boundary_is_inside():
  box = np.array([[0, 0, 0, 2, 4, 2, 0]], np.float32)
  pts = np.array([[1, 0, 0], [0, 2, 0], [0, 0, 1], [1.001, 0, 0], [0, 0, -1.001]], np.float32)
  np.testing.assert_array_equal(np.asarray(B.points_in_boxes(pts, box))[:, 0], [True, True, True, False, False])


def test_bad_shapes_raise():
  with pytest.raises(ValueError, match="7 columns"):
    B.rotated_iou_bev(jnp.zeros((3, 5)), jnp.zeros((2, 7)))
  with pytest.raises(ValueError, match="points"):
    B.points_in_boxes(jnp.zeros((3, 2)), jnp.zeros((2, 7)))
  with pytest.raises(ValueError, match="same number"):
    B.aligned_iou3d(jnp.zeros((3, 7)), jnp.zeros((2, 7)))
