"""KD losses against naive numpy computations of the paper's formulas."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st

from mambakd_jax.distill import losses
from mambakd_jax.ops.voxels import SparseVoxels

SHAPE = (4, 8, 8)                      # (Z, Y, X)
VS = (0.5, 0.5, 1.0)                   # x, y, z metres
PCR = (-2.0, -2.0, -2.0, 2.0, 2.0, 2.0)


def _overlaps_np(lo, box):
  """Cell [lo, lo + VS) and box (7,) overlap: shapely BEV intersection area > 0 and open z intervals meet."""
  c, s = math.cos(box[6]), math.sin(box[6])
  hx, hy = box[3] / 2, box[4] / 2
  foot = shapely.Polygon([(box[0] + c * u - s * v, box[1] + s * u + c * v)
                          for u, v in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))])
  cell = shapely.box(lo[0], lo[1], lo[0] + VS[0], lo[1] + VS[1])
  return (cell.intersection(foot).area > 0 and lo[2] < box[2] + box[5] / 2
          and box[2] - box[5] / 2 < lo[2] + VS[2])


def naive_kd(t_coords, t_mask, t_feat, s_coords, s_mask, s_feat, boxes, box_mask, box_aware=True, reduce="sum"):
  """Literal transcription: I_T, I_S as coordinate sets whose cells overlap the union of boxes, mean ||.||^2."""
  def selected(coords, mask):
    out = {}
    for i, (c, m) in enumerate(zip(coords, mask)):
      if not m:
        continue
      b, z, y, x = (int(v) for v in c)
      lo = np.array([x * VS[0] + PCR[0], y * VS[1] + PCR[1], z * VS[2] + PCR[2]])
      if box_aware and not any(box_mask[b, j] and _overlaps_np(lo, boxes[b, j].astype(np.float64))
                               for j in range(boxes.shape[1])):
        continue
      out[(b, z, y, x)] = i
    return out
  it, is_ = selected(t_coords, t_mask), selected(s_coords, s_mask)
  common = sorted(set(it) & set(is_))
  if not common:
    return 0.0, 0
  total = 0.0
  for k in common:
    per_voxel = 0.0
    for ch in range(t_feat.shape[1]):
      per_voxel += (float(t_feat[it[k], ch]) - float(s_feat[is_[k], ch])) ** 2
    total += per_voxel / (t_feat.shape[1] if reduce == "mean" else 1)
  return total / len(common), len(common)


def _voxels(coords, mask, feat, batch=2):
  return SparseVoxels(jnp.asarray(feat, jnp.float32), jnp.asarray(coords, jnp.int32), jnp.asarray(mask),
                      SHAPE, batch)


def _random_set(rng, n, c, batch=2, fill=0.7):
  """n rows of unique random coords (some padded)."""
  allc = np.array([(b, z, y, x) for b in range(batch) for z in range(SHAPE[0]) for y in range(SHAPE[1])
                   for x in range(SHAPE[2])])
  coords = allc[rng.choice(len(allc), size=n, replace=False)]
  mask = rng.random(n) < fill
  coords = np.where(mask[:, None], coords, 0)
  feat = np.where(mask[:, None], rng.normal(size=(n, c)), 0.0)
  return coords.astype(np.int32), mask, feat.astype(np.float32)


def _boxes(rng, batch=2, m=3):
  boxes = np.zeros((batch, m, 9), np.float32)
  boxes[..., :2] = rng.uniform(-1.5, 1.5, size=(batch, m, 2))
  boxes[..., 2] = rng.uniform(-1, 1, size=(batch, m))
  boxes[..., 3:6] = rng.uniform(0.5, 2.5, size=(batch, m, 3))
  boxes[..., 6] = rng.uniform(-np.pi, np.pi, size=(batch, m))
  mask = rng.random((batch, m)) < 0.8
  return boxes, mask


@functools.partial(jax.jit, static_argnames=("box_aware", "reduce"))
def _kd(t, s, boxes, bmask, box_aware, reduce):
  return losses.box_aware_feature_kd(t, s, boxes, bmask, VS, PCR, box_aware=box_aware, reduce=reduce)


def _run(t, s, boxes, bmask, box_aware=True, reduce="sum"):
  loss, n = _kd(_voxels(*t), _voxels(*s), jnp.asarray(boxes), jnp.asarray(bmask), box_aware, reduce)
  return float(loss), int(n)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), box_aware=st.booleans(), reduce=st.sampled_from(["sum", "mean"]))
def test_matches_naive_random(seed, box_aware, reduce):
  rng = np.random.default_rng(seed)
  t = _random_set(rng, 60, 4)
  # Student shares part of the teacher coords (like diffusion producing different sets) + its own.
  s_coords, s_mask, s_feat = _random_set(rng, 50, 4)
  k = 25
  shared = {tuple(c) for c in t[0][:k]}
  own = [i for i in range(50) if tuple(s_coords[i]) not in shared][:50 - k]
  s_coords = np.concatenate([t[0][:k], s_coords[own]])
  s_mask = np.concatenate([t[1][:k], s_mask[own]])
  s_feat = np.concatenate([s_feat[:k], s_feat[own]])
  perm = rng.permutation(len(s_coords))
  s = (s_coords[perm], s_mask[perm], s_feat[perm])
  boxes, bmask = _boxes(rng)
  got = _run(t, s, boxes, bmask, box_aware, reduce)
  ref = naive_kd(*t, *s, boxes, bmask, box_aware, reduce)
  assert got[1] == ref[1]
  np.testing.assert_allclose(got[0], ref[0], rtol=1e-5, atol=1e-6)


def test_hand_made_sets():
  # Teacher: 3 voxels in sample 0, one in sample 1. Student: overlaps 2 of them, one only its own.
  t_coords = np.array([[0, 1, 3, 3], [0, 1, 3, 4], [0, 2, 0, 0], [1, 1, 3, 3], [0, 0, 0, 0]])
  t_mask = np.array([True, True, True, True, False])
  t_feat = np.arange(10, dtype=np.float32).reshape(5, 2)
  s_coords = np.array([[0, 1, 3, 4], [1, 1, 3, 3], [0, 1, 3, 3], [0, 3, 7, 7], [0, 0, 0, 0]])
  s_mask = np.array([True, True, True, True, False])
  s_feat = np.ones((5, 2), np.float32)
  # A big box around the grid centre in sample 0 only; sample 1 has a padded box there.
  boxes = np.zeros((2, 1, 9), np.float32)
  boxes[:, 0, 3:6] = 1.2, 1.2, 4.0
  bmask = np.array([[True], [False]])
  t, s = (t_coords, t_mask, t_feat), (s_coords, s_mask, s_feat)
  # The box covers x, y in [-0.6, 0.6]: cells (0,1,3,3) [-0.5,0]^2 and (0,1,3,4) overlap it, (0,2,0,0)
  # [-2,-1.5]^2 and the student's (0,3,7,7) do not.
  expect = ((0 - 1) ** 2 + (1 - 1) ** 2 + (2 - 1) ** 2 + (3 - 1) ** 2) / 2
  assert _run(t, s, boxes, bmask) == (pytest.approx(expect), 2)
  assert naive_kd(*t, *s, boxes, bmask)[0] == pytest.approx(expect)
  # Not box-aware: the sample-1 voxel matches too.
  expect_all = (expect * 2 + (6 - 1) ** 2 + (7 - 1) ** 2) / 3
  assert _run(t, s, boxes, bmask, box_aware=False) == (pytest.approx(expect_all), 3)


def test_disjoint_empty_and_padding_give_zero_not_nan():
  rng = np.random.default_rng(1)
  t = _random_set(rng, 30, 3, fill=1.0)
  boxes, _ = _boxes(rng)
  big = boxes.copy()
  big[..., 3:6] = 100.0
  # Disjoint sets: student coords shifted to a different batch index range -> no common voxel.
  s_coords = t[0].copy()
  s_coords[:, 0] = 1 - s_coords[:, 0]
  s_coords[:, 1] = (s_coords[:, 1] + 1) % SHAPE[0]
  common = {tuple(c) for c in t[0]} & {tuple(c) for c in s_coords}
  keep = np.array([tuple(c) not in common for c in s_coords])
  s = (s_coords, keep, t[2])
  loss, n = _run(t, s, big, np.ones((2, 3), bool), box_aware=True)
  assert n == 0 and loss == 0.0
  # Empty boxes (all padded).
  loss, n = _run(t, t, boxes, np.zeros((2, 3), bool))
  assert n == 0 and loss == 0.0 and not math.isnan(loss)
  # All-padding voxels, and its gradient is finite (zero).
  pad = (np.zeros_like(t[0]), np.zeros(30, bool), np.zeros_like(t[2]))
  loss, n = _run(pad, pad, big, np.ones((2, 3), bool))
  assert n == 0 and loss == 0.0
  g = jax.grad(lambda f: losses.box_aware_feature_kd(
      _voxels(*pad), _voxels(pad[0], pad[1], f), jnp.asarray(big), jnp.ones((2, 3), bool), VS, PCR)[0])(
          jnp.zeros((30, 3)))
  assert np.all(np.isfinite(np.asarray(g))) and float(jnp.abs(g).sum()) == 0.0


def test_gradient_only_to_student():
  rng = np.random.default_rng(2)
  t = _random_set(rng, 40, 3, fill=1.0)
  boxes, bmask = _boxes(rng)
  f = lambda tf, sf: losses.box_aware_feature_kd(_voxels(t[0], t[1], tf), _voxels(t[0], t[1], sf),
                                                 jnp.asarray(boxes), jnp.asarray(bmask), VS, PCR,
                                                 box_aware=False)[0]
  gt, gs = jax.grad(f, argnums=(0, 1))(jnp.asarray(t[2]), jnp.asarray(t[2]) + 1.0)
  assert float(jnp.abs(gt).sum()) == 0.0 and float(jnp.abs(gs).sum()) > 0.0


@pytest.mark.parametrize("box_aware", [True, False])
def test_feature_reduce_sum_and_mean(box_aware):
  rng = np.random.default_rng(7)
  t = _random_set(rng, 60, 5)
  s = (t[0], t[1], t[2] + rng.normal(size=t[2].shape).astype(np.float32))
  boxes, bmask = _boxes(rng)
  got = {r: _run(t, s, boxes, bmask, box_aware, r) for r in ("sum", "mean")}
  for r in ("sum", "mean"):
    ref = naive_kd(*t, *s, boxes, bmask, box_aware, r)
    assert got[r][1] == ref[1] > 0
    np.testing.assert_allclose(got[r][0], ref[0], rtol=1e-5)
  np.testing.assert_allclose(got["mean"][0] * 5, got["sum"][0], rtol=1e-5)   # C = 5 channels
  with pytest.raises(ValueError, match="reduce"):
    _run(t, s, boxes, bmask, box_aware, "max")


def test_feature_reduce_from_config():
  from mambakd_jax.config import make_config
  from mambakd_jax.distill.step import DistillSpec
  cfg = make_config("tiny")
  assert cfg.distill.feature_reduce == "mean" and DistillSpec.from_config(cfg).feature_reduce == "mean"
  cfg.distill.feature_reduce = "sum"
  assert DistillSpec.from_config(cfg).feature_reduce == "sum"


def test_bad_inputs():
  rng = np.random.default_rng(3)
  t = _random_set(rng, 10, 3)
  s = _random_set(rng, 10, 2)
  boxes, bmask = _boxes(rng)
  with pytest.raises(ValueError, match="width"):
    _run(t, s, boxes, bmask)
  with pytest.raises(ValueError, match="gt_boxes"):
    losses.box_aware_feature_kd(_voxels(*t), _voxels(*t), jnp.zeros((2, 3)), jnp.zeros((2,), bool), VS, PCR)


def test_level_voxel_size():
  assert losses.level_voxel_size((0.4, 0.4, 0.25), (16, 128, 128), (8, 128, 128)) == (0.4, 0.4, 0.5)
  assert losses.level_voxel_size((0.3, 0.3, 0.25), (41, 360, 360), (21, 180, 180)) == (0.6, 0.6, 0.5)


def test_heatmap_kd_dense():
  rng = np.random.default_rng(4)
  t = rng.normal(size=(2, 5, 6, 3)).astype(np.float32)
  s = rng.normal(size=(2, 5, 6, 3)).astype(np.float32)
  sig = lambda x: 1 / (1 + np.exp(-x.astype(np.float64)))
  np.testing.assert_allclose(float(losses.heatmap_kd(t, s)), np.mean((sig(s) - sig(t)) ** 2), rtol=1e-5)


def _bev_iou_shapely(a, b):
  from shapely.geometry import Polygon
  def poly(x):
    c, s = math.cos(x[6]), math.sin(x[6])
    pts = [(sx * x[3] / 2, sy * x[4] / 2) for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return Polygon([(x[0] + c * px - s * py, x[1] + s * px + c * py) for px, py in pts])
  pa, pb = poly(a), poly(b)
  inter = pa.intersection(pb).area
  return inter / (pa.area + pb.area - inter)


def test_query_kd_highest_iou_matching():
  rng = np.random.default_rng(5)
  b, qt, qs, k, d = 2, 6, 5, 3, 10
  tb = np.zeros((b, qt, 7), np.float32)
  tb[..., :2] = rng.uniform(-6, 6, size=(b, qt, 2))
  tb[..., 3:6] = rng.uniform(1, 3, size=(b, qt, 3))
  tb[..., 6] = rng.uniform(-3, 3, size=(b, qt))
  sb = tb[:, rng.permutation(qt)[:qs]] + rng.normal(scale=0.3, size=(b, qs, 7)).astype(np.float32)
  sb[..., 3:6] = np.abs(sb[..., 3:6]) + 0.5
  sb[1, 0, :2] = 100.0                                   # far away: IoU 0 -> unmatched
  tl, sl = rng.normal(size=(b, qt, k)), rng.normal(size=(b, qs, k))
  tc, sc = rng.normal(size=(b, qt, d)), rng.normal(size=(b, qs, d))
  idx, matched, _ = losses.match_by_iou(jnp.asarray(tb), jnp.asarray(sb))
  out = losses.query_kd(jnp.asarray(tl), jnp.asarray(tc), jnp.asarray(sl), jnp.asarray(sc), idx, matched)
  sig = lambda x: 1 / (1 + np.exp(-x))
  cls_sum = reg_sum = 0.0
  n = 0
  for bi in range(b):
    for j in range(qs):
      ious = [_bev_iou_shapely(sb[bi, j], tb[bi, i]) for i in range(qt)]
      best = int(np.argmax(ious))
      if ious[best] <= 0:
        assert not bool(matched[bi, j])
        continue
      assert bool(matched[bi, j]) and int(idx[bi, j]) == best
      n += 1
      cls_sum += np.mean((sig(sl[bi, j]) - sig(tl[bi, best])) ** 2)
      reg_sum += np.mean((sc[bi, j] - tc[bi, best]) ** 2)
  assert int(out["num_matched"]) == n
  np.testing.assert_allclose(float(out["cls"]), cls_sum / n, rtol=1e-4)
  np.testing.assert_allclose(float(out["reg"]), reg_sum / n, rtol=1e-4)
  none = losses.query_kd(jnp.asarray(tl), jnp.asarray(tc), jnp.asarray(sl), jnp.asarray(sc), idx,
                         jnp.zeros_like(matched))
  assert float(none["cls"]) == 0.0 and float(none["reg"]) == 0.0


def test_center_kd_at_gt_cells():
  rng = np.random.default_rng(6)
  b, h, w, k, d, m = 2, 6, 7, 3, 10, 4
  th, sh = rng.normal(size=(b, h, w, k)), rng.normal(size=(b, h, w, k))
  td, sd = rng.normal(size=(b, h, w, d)), rng.normal(size=(b, h, w, d))
  pcr = (-3.5, -3.0, -2.0, 3.5, 3.0, 2.0)     # a 7 x 6 map of 1 m cells
  boxes = np.zeros((b, m, 9), np.float32)
  boxes[..., 0] = rng.uniform(-4.5, 4.5, size=(b, m))     # some centres fall outside the grid
  boxes[..., 1] = rng.uniform(-3.5, 3.5, size=(b, m))
  gmask = rng.random((b, m)) < 0.8
  cx, cy, valid = losses.gt_centre_cells(jnp.asarray(boxes), jnp.asarray(gmask), h, w, pcr)
  cells = cy * w + cx
  out = losses.center_kd(jnp.asarray(th), jnp.asarray(td), jnp.asarray(sh), jnp.asarray(sd), cells, valid)
  sig = lambda x: 1 / (1 + np.exp(-x))
  cls = reg = 0.0
  n = 0
  for bi in range(b):
    for j in range(m):
      ix, iy = int(math.floor(boxes[bi, j, 0] + 3.5)), int(math.floor(boxes[bi, j, 1] + 3.0))
      if not gmask[bi, j] or not (0 <= ix < w and 0 <= iy < h):
        continue
      n += 1
      cls += np.mean((sig(sh[bi, iy, ix]) - sig(th[bi, iy, ix])) ** 2)
      reg += np.mean((sd[bi, iy, ix] - td[bi, iy, ix]) ** 2)
  assert int(out["num_matched"]) == n and n > 0
  np.testing.assert_allclose(float(out["cls"]), cls / n, rtol=1e-4)
  np.testing.assert_allclose(float(out["reg"]), reg / n, rtol=1e-4)
