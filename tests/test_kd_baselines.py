"""KD baselines (distill/baselines.py) against naive numpy loops on small hand-made inputs."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util
from scipy import ndimage

from mambakd_jax.distill import baselines as bl
from mambakd_jax.models.outputs import DetectorOutput, HeadOutput
from mambakd_jax.ops.voxels import SparseVoxels

PC = (-4.0, -4.0, -1.0, 4.0, 4.0, 1.0)     # 8 m x 8 m; an 8 x 8 map has 1 m cells
B, H, W, K, Q = 2, 8, 8, 3, 6


def _gt():
  boxes = np.zeros((B, 4, 9), np.float32)
  boxes[0, 0] = [0.3, 0.2, 0, 2.0, 1.0, 1.5, 0.4, 0, 0]
  boxes[0, 1] = [-2.6, 1.7, 0, 1.0, 0.8, 1.7, -1.0, 0, 0]
  boxes[1, 0] = [2.2, -2.9, 0, 4.0, 2.0, 1.5, 1.2, 0, 0]
  boxes[1, 2] = [9.0, 9.0, 0, 1.0, 1.0, 1.0, 0.0, 0, 0]       # off the map
  mask = np.array([[True, True, False, False], [True, False, True, False]])
  labels = np.where(mask, 0, -1).astype(np.int32)
  return {"gt_boxes": boxes, "gt_mask": mask, "gt_labels": labels}


def _voxels(rng, n, c, drop=()):
  coords = np.zeros((n, 4), np.int32)
  uniq = rng.choice(2 * 2 * 4 * 4, size=n - 3, replace=False)
  coords[: n - 3, 0], rem = np.divmod(uniq, 32)
  coords[: n - 3, 1], rem = np.divmod(rem, 16)
  coords[: n - 3, 2], coords[: n - 3, 3] = np.divmod(rem, 4)
  mask = np.arange(n) < n - 3
  mask[list(drop)] = False
  feats = rng.normal(size=(n, c)).astype(np.float32) * mask[:, None]
  return SparseVoxels(jnp.asarray(feats), jnp.asarray(coords), jnp.asarray(mask), (2, 4, 4), 2)


def _output(seed, c_bev, c_vox, perm=None, drop=()):
  rng = np.random.default_rng(seed)
  vox = _voxels(np.random.default_rng(7), 24, 1, drop)
  feats = rng.normal(size=(24, c_vox)).astype(np.float32)
  if perm is not None:
    vox = vox.replace(coords=vox.coords[perm], mask=vox.mask[perm])
  vox = vox.replace(features=jnp.asarray(feats) * vox.mask[:, None])
  qi = np.stack([rng.choice(H * W, Q, replace=False) for _ in range(B)]).astype(np.int32)
  head = HeadOutput(
      heatmap=jnp.asarray(rng.normal(size=(B, H, W, K)), jnp.float32),
      query_logits=jnp.asarray(rng.normal(size=(B, Q, K)), jnp.float32),
      query_boxes=jnp.asarray(rng.normal(size=(B, Q, 10)), jnp.float32),
      query_iou=jnp.zeros((B, Q)), query_index=jnp.asarray(qi),
      query_label=jnp.zeros((B, Q), jnp.int32), query_score=jnp.zeros((B, Q)))
  bev = jnp.asarray(rng.normal(size=(B, H, W, c_bev)), jnp.float32)
  return DetectorOutput(head=head, voxels=vox, block_voxels=(vox,), bev=bev)


# ------------------------------------------------------------------ naive references


def _np_radius(h, w, o):
  r = []
  for a, b, c in ((1, h + w, w * h * (1 - o) / (1 + o)), (4, 2 * (h + w), (1 - o) * w * h),
                  (4 * o, -2 * o * (h + w), (o - 1) * w * h)):
    r.append((b + math.sqrt(b * b - 4 * a * c)) / 2)
  return min(r)


def _np_gaussian(boxes, mask, h, w, pc, overlap=0.1, min_radius=2):
  cx_size, cy_size = (pc[3] - pc[0]) / w, (pc[4] - pc[1]) / h
  out = np.zeros((boxes.shape[0], h, w))
  for b in range(boxes.shape[0]):
    for m in range(boxes.shape[1]):
      if not mask[b, m]:
        continue
      x, y = boxes[b, m, 0], boxes[b, m, 1]
      ix, iy = int(math.floor((x - pc[0]) / cx_size)), int(math.floor((y - pc[1]) / cy_size))
      if not (0 <= ix < w and 0 <= iy < h):
        continue
      r = max(min_radius, int(_np_radius(boxes[b, m, 3] / cx_size, boxes[b, m, 4] / cy_size, overlap)))
      sigma = (2 * r + 1) / 6
      for yy in range(h):
        for xx in range(w):
          if abs(xx - ix) <= r and abs(yy - iy) <= r:
            g = math.exp(-((xx - ix) ** 2 + (yy - iy) ** 2) / (2 * sigma ** 2))
            out[b, yy, xx] = max(out[b, yy, xx], g)
  return out


def _np_conv3(x, kern, bias):
  """SAME 3x3 cross-correlation of (B, H, W, C) by (3, 3, C, O)."""
  pad = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
  out = np.zeros(x.shape[:3] + (kern.shape[-1],))
  for i in range(3):
    for j in range(3):
      out += pad[:, i:i + x.shape[1], j:j + x.shape[2]] @ kern[i, j]
  return out + bias


def _np_roi(feat, box, g, pc):
  """Rotated RoI grid by explicit loops; sampling by scipy (bilinear, zero outside)."""
  h, w, c = feat.shape
  cs_x, cs_y = (pc[3] - pc[0]) / w, (pc[4] - pc[1]) / h
  out = np.zeros((g, g, c))
  for i in range(g):
    for j in range(g):
      u = ((j + 0.5) / g - 0.5) * box[3]
      v = ((i + 0.5) / g - 0.5) * box[4]
      wx = box[0] + u * math.cos(box[6]) - v * math.sin(box[6])
      wy = box[1] + u * math.sin(box[6]) + v * math.cos(box[6])
      px, py = (wx - pc[0]) / cs_x - 0.5, (wy - pc[1]) / cs_y - 0.5
      for ch in range(c):
        out[i, j, ch] = ndimage.map_coordinates(feat[..., ch].astype(np.float64), [[py], [px]],
                                                order=1, mode="grid-constant", cval=0.0)[0]
  return out


def _np_match_queries(query_index, boxes, mask, h, w, pc, radius):
  q = np.zeros(mask.shape, int)
  ok = np.zeros(mask.shape, bool)
  for b in range(mask.shape[0]):
    for m in range(mask.shape[1]):
      ix = math.floor((boxes[b, m, 0] - pc[0]) / ((pc[3] - pc[0]) / w))
      iy = math.floor((boxes[b, m, 1] - pc[1]) / ((pc[4] - pc[1]) / h))
      if not (mask[b, m] and 0 <= ix < w and 0 <= iy < h):
        continue
      d = [(qq % w - ix) ** 2 + (qq // w - iy) ** 2 for qq in query_index[b]]
      q[b, m] = int(np.argmin(d))
      ok[b, m] = d[q[b, m]] <= radius ** 2
  return q, ok


def _np_abs_codes(head, q, w):
  del w
  return np.asarray(head.query_boxes)[np.arange(q.shape[0])[:, None], q]


def _sig(x):
  return 1 / (1 + np.exp(-x))


def _np_layernorm(x, p):
  mu = x.mean(-1, keepdims=True)
  var = ((x - mu) ** 2).mean(-1, keepdims=True)
  return (x - mu) / np.sqrt(var + 1e-6) * p["scale"] + p["bias"]


def _np_dense(x, p):
  return x @ np.asarray(p["kernel"]) + np.asarray(p["bias"])


# ------------------------------------------------------------------ helpers


def test_gaussian_map_matches_naive():
  g = _gt()
  got = bl.gt_gaussian_map(jnp.asarray(g["gt_boxes"]), jnp.asarray(g["gt_mask"]), H, W, PC, 0.1, 2)
  np.testing.assert_allclose(np.asarray(got), _np_gaussian(g["gt_boxes"], g["gt_mask"], H, W, PC),
                             atol=1e-6)


def test_bilinear_sample_matches_scipy():
  rng = np.random.default_rng(0)
  f = rng.normal(size=(5, 7, 2)).astype(np.float32)
  px = rng.uniform(-1.5, 7.5, size=40).astype(np.float32)
  py = rng.uniform(-1.5, 5.5, size=40).astype(np.float32)
  got = np.asarray(bl.bilinear_sample(jnp.asarray(f), jnp.asarray(px), jnp.asarray(py)))
  for c in range(2):
    ref = ndimage.map_coordinates(f[..., c].astype(np.float64), [py, px], order=1,
                                  mode="grid-constant", cval=0.0)
    np.testing.assert_allclose(got[:, c], ref, atol=1e-5)


def test_match_voxels_against_dict():
  rng = np.random.default_rng(3)
  t = _voxels(rng, 24, 2)
  perm = rng.permutation(24)
  s = t.replace(coords=t.coords[perm], mask=t.mask[perm].at[0].set(False))
  row, found = bl.match_voxels(t, s)
  lut = {tuple(np.asarray(s.coords[i])): i for i in range(24) if bool(s.mask[i])}
  for i in range(24):
    key = tuple(np.asarray(t.coords[i]))
    expect = bool(t.mask[i]) and key in lut
    assert bool(found[i]) == expect
    if expect:
      assert int(row[i]) == lut[key]
  with pytest.raises(ValueError, match="spatial_shape"):
    bl.match_voxels(t, s.replace(spatial_shape=(2, 4, 8)))


def _np_bev_iou(a, b):
  """Rotated BEV IoU of two (>=7,) boxes with shapely (independent of ops/boxes.py)."""
  from shapely.geometry import Polygon

  def poly(x):
    c, s = math.cos(x[6]), math.sin(x[6])
    pts = [(x[0] + c * u - s * v, x[1] + s * u + c * v)
           for u, v in ((x[3] / 2, x[4] / 2), (-x[3] / 2, x[4] / 2), (-x[3] / 2, -x[4] / 2), (x[3] / 2, -x[4] / 2))]
    return Polygon(pts)

  pa, pb = poly(a), poly(b)
  union = pa.area + pb.area - pa.intersection(pb).area
  return pa.intersection(pb).area / union if union > 0 else 0.0


def _np_merge(gb, gl, gm, tb, ts, tl, tm, thr, iou_thr=None):
  """Naive label-KD merge: per sample, filter, sort by score, fill free slots in order."""
  thr = np.atleast_1d(np.asarray(thr, np.float64))       # a scalar applies to every class
  boxes, labels, mask = gb.copy(), gl.copy(), gm.copy()
  for b in range(gb.shape[0]):
    cand = []
    for j in range(tb.shape[1]):
      if not (tm[b, j] and tl[b, j] >= 0 and ts[b, j] > thr[min(tl[b, j], len(thr) - 1)]):
        continue
      if iou_thr is not None and any(gm[b, m] and gl[b, m] == tl[b, j] and _np_bev_iou(tb[b, j], gb[b, m]) > iou_thr
                                     for m in range(gb.shape[1])):
        continue
      cand.append(j)
    cand = sorted(cand, key=lambda j: -ts[b, j])          # stable: ties keep index order
    free = [m for m in range(gb.shape[1]) if not gm[b, m]]
    for slot, j in zip(free, cand):
      boxes[b, slot], labels[b, slot], mask[b, slot] = tb[b, j], tl[b, j], True
    for slot in free[len(cand):]:
      labels[b, slot] = -1
  return boxes, labels, mask


def _merge_case(seed, k=5):
  g = _gt()
  g["gt_labels"] = np.where(g["gt_mask"], np.array([[0, 1, 0, 0], [1, 0, 0, 0]]), -1).astype(np.int32)
  rng = np.random.default_rng(seed)
  tb = rng.normal(size=(B, k, 9)).astype(np.float32)
  tb[..., 3:6] = rng.uniform(0.5, 3.0, size=(B, k, 3))
  ts = rng.uniform(size=(B, k)).astype(np.float32)
  tl = rng.integers(0, 2, size=(B, k)).astype(np.int32)
  tm = np.ones((B, k), bool)
  tm[1, 0] = False
  return g, tb, ts, tl, tm


def _check_merge(g, tb, ts, tl, tm, thr, iou_thr=None):
  got = bl.merge_teacher_labels(*(jnp.asarray(v) for v in (
      g["gt_boxes"], g["gt_labels"], g["gt_mask"], tb, ts, tl, tm)), thr, iou_thr)
  ref = _np_merge(g["gt_boxes"], g["gt_labels"], g["gt_mask"], tb, ts, tl, tm, thr, iou_thr)
  np.testing.assert_allclose(np.asarray(got[0]), ref[0], atol=1e-6)
  np.testing.assert_array_equal(np.asarray(got[1]), ref[1])
  np.testing.assert_array_equal(np.asarray(got[2]), ref[2])
  real = g["gt_mask"]                                     # real GT never moves
  np.testing.assert_array_equal(np.asarray(got[0])[real], g["gt_boxes"][real])
  np.testing.assert_array_equal(np.asarray(got[1])[real], g["gt_labels"][real])
  return ref


@pytest.mark.parametrize("thr", [[0.5, 0.3], 0.4, 0.0])
def test_merge_teacher_labels_naive(thr):
  g, tb, ts, tl, tm = _merge_case(1)
  _, _, mask = _check_merge(g, tb, ts, tl, tm, thr)
  if thr == 0.0:                                          # 4 / 5 candidates, 2 free slots each: full
    assert mask.all()


def test_merge_teacher_labels_no_free_slot_and_all_below():
  g, tb, ts, tl, tm = _merge_case(2)
  full = dict(g, gt_mask=np.ones_like(g["gt_mask"]))
  full["gt_labels"] = np.where(full["gt_mask"], np.maximum(g["gt_labels"], 0), -1).astype(np.int32)
  boxes, labels, mask = _check_merge(full, tb, ts, tl, tm, 0.0)
  np.testing.assert_array_equal(boxes, full["gt_boxes"])
  np.testing.assert_array_equal(mask, full["gt_mask"])
  boxes, labels, mask = _check_merge(g, tb, ts, tl, tm, 1.01)           # nothing is confident
  np.testing.assert_array_equal(mask, g["gt_mask"])
  np.testing.assert_array_equal(boxes, g["gt_boxes"])
  # more candidates than free slots: the highest-scored fill them, the rest are dropped
  g1, tb1, ts1, tl1, tm1 = _merge_case(3, k=8)
  _, _, mask = _check_merge(g1, tb1, ts1, tl1, tm1, 0.0)
  assert mask.all()


def test_merge_teacher_labels_skips_same_class_gt_duplicates():
  g, tb, ts, tl, tm = _merge_case(4)
  gt = g["gt_boxes"]
  tb[0, 0] = gt[0, 0] + np.array([0.1, 0, 0, 0, 0, 0, 0.05, 0, 0], np.float32)   # dup of GT 0 (class 0)
  tl[0, 0], ts[0, 0] = 0, 0.99
  tb[0, 1] = gt[0, 0]                                                               # same box, other class
  tl[0, 1], ts[0, 1] = 1, 0.98
  tb[1, 1] = gt[1, 0] + np.array([1.5, 0.8, 0, 0, 0, 0, 0.3, 0, 0], np.float32)   # small overlap, class 1
  tl[1, 1], ts[1, 1] = 1, 0.97
  tb[1, 2] = gt[1, 0]                                                               # dup of GT (1, 0)
  tl[1, 2], ts[1, 2] = g["gt_labels"][1, 0], 0.96
  assert _np_bev_iou(tb[0, 0], gt[0, 0]) > 0.5 and 0 < _np_bev_iou(tb[1, 1], gt[1, 0]) < 0.3
  boxes, labels, _ = _check_merge(g, tb, ts, tl, tm, 0.0, 0.3)
  assert not np.any(np.all(boxes[0][~g["gt_mask"][0]] == tb[0, 0], axis=-1))      # skipped
  assert np.any(np.all(boxes[0][~g["gt_mask"][0]] == tb[0, 1], axis=-1))          # other class kept
  assert np.any(np.all(boxes[1][~g["gt_mask"][1]] == tb[1, 1], axis=-1))          # low IoU kept
  assert not np.any(np.all(boxes[1][~g["gt_mask"][1]] == tb[1, 2], axis=-1))
  _check_merge(g, tb, ts, tl, tm, [0.5, 0.3], 0.3)


def test_teacher_guided_init_narrowing():
  rng = np.random.default_rng(2)
  t = {"enc": {"kernel": rng.normal(size=(6, 8)), "bias": rng.normal(size=(8,))},
       "head": {"kernel": rng.normal(size=(3, 3, 12, 5))}, "only_teacher": {"w": np.ones(3)}}
  s = {"enc": {"kernel": np.zeros((4, 3)), "bias": np.zeros((3,))},
       "head": {"kernel": np.zeros((3, 3, 6, 5))}, "only_student": {"w": np.zeros(2)}}
  segs = [((4, 4, 4), (2, 2, 2))]         # head input = concat of three 4-ch maps (student 2-ch)
  new, counts = bl.teacher_guided_init(t, s, segs)
  np.testing.assert_allclose(new["enc"]["kernel"], t["enc"]["kernel"][:4, :3])
  np.testing.assert_allclose(new["enc"]["bias"], t["enc"]["bias"][:3])
  keep = [0, 1, 4, 5, 8, 9]
  np.testing.assert_allclose(new["head"]["kernel"], t["head"]["kernel"][:, :, keep, :])
  np.testing.assert_allclose(new["only_student"]["w"], np.zeros(2))
  assert counts == {"narrowed": 3, "copied": 0, "kept": 1}
  with pytest.raises(ValueError, match="wider"):
    bl.narrow_array(np.ones((2, 3)), (3, 3))


# ------------------------------------------------------------------ losses


def _run(module, s_out, t_out, batch, seed=0):
  variables = module.init(jax.random.PRNGKey(seed), s_out, t_out, batch)
  loss, metrics = module.apply(variables, s_out, t_out, batch)
  return variables, float(loss), metrics


def test_fitnet_naive():
  s_out, t_out, g = _output(0, 3, 2), _output(1, 5, 2), _gt()
  v, loss, _ = _run(bl.FitNetKD(PC, weight=0.5), s_out, t_out, g)
  p = v["params"]["regressor"]
  fs = _np_conv3(np.asarray(s_out.bev), np.asarray(p["kernel"]), np.asarray(p["bias"]))
  ref = 0.5 * np.mean((fs - np.asarray(t_out.bev)) ** 2)
  np.testing.assert_allclose(loss, ref, rtol=1e-4)


def test_mimic_naive():
  s_out, t_out, g = _output(0, 3, 2), _output(1, 4, 2), _gt()
  v, loss, _ = _run(bl.MimicKD(PC, weight=1.0, grid_size=3), s_out, t_out, g)
  p = v["params"]["transform"]
  fs = np.asarray(s_out.bev) @ np.asarray(p["kernel"])[0, 0] + np.asarray(p["bias"])
  ft = np.asarray(t_out.bev)
  tot, n = 0.0, 0
  for b in range(B):
    for m in range(4):
      if g["gt_mask"][b, m]:
        d = _np_roi(fs[b], g["gt_boxes"][b, m], 3, PC) - _np_roi(ft[b], g["gt_boxes"][b, m], 3, PC)
        tot += np.sum(d ** 2)
        n += 1
  np.testing.assert_allclose(loss, tot / (n * 9 * 4), rtol=1e-4)


@pytest.mark.parametrize("soft", [False, True])
def test_fg_naive(soft):
  s_out, t_out, g = _output(0, 3, 2), _output(1, 4, 2), _gt()
  v, loss, _ = _run(bl.FGKD(PC, weight=2.0, soft=soft), s_out, t_out, g)
  p = v["params"]["adapter"]
  assert np.std(np.asarray(p["kernel"])) < 1e-3          # FG's std 1e-4 init
  fs = np.maximum(_np_conv3(np.asarray(s_out.bev), np.asarray(p["kernel"]), np.asarray(p["bias"])), 0)
  hm = _np_gaussian(g["gt_boxes"], g["gt_mask"], H, W, PC)
  mask = hm if soft else (hm > 0).astype(float)
  d = np.sum((fs - np.asarray(t_out.bev)) ** 2, -1)
  ref = 2.0 * np.sum(mask * d) / (2 * np.sum(mask))
  np.testing.assert_allclose(loss, ref, rtol=1e-4)


def test_sparsekd_naive():
  s_out, t_out, g = _output(0, 3, 2), _output(1, 4, 2), _gt()
  mod = bl.SparseKDLoss(PC, hm_weight=3.0, reg_weight=0.7, match_radius=3.0)
  _, loss, metrics = _run(mod, s_out, t_out, g)
  ps = np.clip(_sig(np.asarray(s_out.head.heatmap, np.float64)), 1e-4, 1 - 1e-4)
  pt = np.clip(_sig(np.asarray(t_out.head.heatmap, np.float64)), 1e-4, 1 - 1e-4)
  hm = _np_gaussian(g["gt_boxes"], g["gt_mask"], H, W, PC)
  num = den = 0.0
  for b in range(B):
    for y in range(H):
      for x in range(W):
        wgt = pt[b, y, x].max() * hm[b, y, x]
        num += wgt * np.sum((ps[b, y, x] - pt[b, y, x]) ** 2)
        den += wgt
  hm_ref = num / (den + 1e-6)
  qs, vs = _np_match_queries(np.asarray(s_out.head.query_index), g["gt_boxes"], g["gt_mask"], H, W, PC, 3.0)
  qt, vt = _np_match_queries(np.asarray(t_out.head.query_index), g["gt_boxes"], g["gt_mask"], H, W, PC, 3.0)
  cs, ct = _np_abs_codes(s_out.head, qs, W), _np_abs_codes(t_out.head, qt, W)
  ok = vs & vt
  assert ok.sum() >= 1
  reg_ref = np.sum(np.abs(cs - ct)[ok]) / (ok.sum() + 1e-4)
  np.testing.assert_allclose(float(metrics["kd_sparsekd_hm"]), hm_ref, rtol=1e-4)
  np.testing.assert_allclose(float(metrics["kd_sparsekd_reg"]), reg_ref, rtol=1e-4)
  np.testing.assert_allclose(loss, 3.0 * hm_ref + 0.7 * reg_ref, rtol=1e-4)


def test_pointdistiller_naive():
  perm = np.random.default_rng(5).permutation(24)
  t_out = _output(1, 4, 5)
  s_out = _output(0, 3, 3, perm=perm, drop=(int(perm[2]),))
  n_sel, k, tau = 6, 4, 0.5
  mod = bl.PointDistillerKD(weight=1.0, num_voxels=n_sel, k=k, temperature=tau, dim=4)
  v, loss, _ = _run(mod, s_out, t_out, {})
  tv, sv = t_out.voxels, s_out.voxels
  lut = {tuple(np.asarray(sv.coords[i])): i for i in range(24) if bool(sv.mask[i])}
  ft, fs_all = np.asarray(tv.features, np.float64), np.asarray(sv.features, np.float64)
  rows = [i for i in range(24) if bool(tv.mask[i]) and tuple(np.asarray(tv.coords[i])) in lut]
  imp = {i: ft[i].max() for i in rows}
  sel = sorted(rows, key=lambda i: -imp[i])[:n_sel]
  w = np.exp(np.array([imp[i] for i in sel]) / tau)
  w = w / w.sum() * len(sel)
  pt, ps = v["params"]["teacher_graph"], v["params"]["student_graph"]

  def adapter(x, p):
    return np.maximum(_np_layernorm(_np_dense(x, p["Dense_0"]), p["LayerNorm_0"]), 0)

  tot = 0.0
  for n, i in enumerate(sel):
    nbr = sorted(rows, key=lambda j: np.sum((ft[i] - ft[j]) ** 2))[:k]
    fs_i = fs_all[lut[tuple(np.asarray(tv.coords[i]))]]
    for j in nbr:
      fs_j = fs_all[lut[tuple(np.asarray(tv.coords[j]))]]
      gt = adapter(np.concatenate([ft[j], ft[i]]), pt)
      gs = adapter(np.concatenate([fs_j, fs_i]), ps)
      tot += w[n] * np.sum((gt - gs) ** 2)
  ref = 2 * tot / (len(sel) * k * 4)
  np.testing.assert_allclose(loss, ref, rtol=1e-4)


def test_itkd_naive():
  s_out, t_out, g = _output(0, 3, 2), _output(1, 24, 2), _gt()
  mod = bl.ITKD(PC, lam=0.5, match_radius=3.0)
  v, loss, metrics = _run(mod, s_out, t_out, g)
  p = v["params"]
  ft, fs = np.asarray(t_out.bev, np.float64), np.asarray(s_out.bev, np.float64)

  def mlp(x, names):
    for i, nm in enumerate(names):
      x = _np_dense(x, p[nm])
      x = np.maximum(x, 0) if i < len(names) - 1 else x
    return x

  z_t = mlp(ft, ["enc0", "enc1", "enc2"])
  z_s = mlp(_np_dense(fs, p["lift"]), ["enc0", "enc1", "enc2"])
  d_t = mlp(z_t, ["dec0", "dec1", "dec2"])
  s_o = _np_dense(mlp(z_s, ["dec0", "dec1", "dec2"]), p["lift"])
  cells = []
  for b in range(B):
    for m in range(4):
      ix = math.floor(g["gt_boxes"][b, m, 0] + 4)
      iy = math.floor(g["gt_boxes"][b, m, 1] + 4)
      if g["gt_mask"][b, m] and 0 <= ix < W and 0 <= iy < H:
        cells.append((b, m, iy, ix))

  def cmse(a, c):
    return np.mean([np.mean((a[b, y, x] - c[b, y, x]) ** 2) for b, _, y, x in cells])

  ae = (np.mean(np.abs(s_o - ft)) + cmse(s_o, ft) + np.mean(np.abs(d_t - fs)) + cmse(d_t, fs)
        + np.mean(np.abs(z_s - z_t)))
  np.testing.assert_allclose(float(metrics["kd_itkd_ae"]), ae, rtol=1e-4)

  qs, vs = _np_match_queries(np.asarray(s_out.head.query_index), g["gt_boxes"], g["gt_mask"], H, W, PC, 3.0)
  qt, vt = _np_match_queries(np.asarray(t_out.head.query_index), g["gt_boxes"], g["gt_mask"], H, W, PC, 3.0)
  cs, ct = _np_abs_codes(s_out.head, qs, W), _np_abs_codes(t_out.head, qt, W)
  groups = [K, 2, 1, 3, 2, 2]

  def attn(x):                       # x (M, D), zero rows for invalid objects
    gram = x.T @ x / math.sqrt(x.shape[0])
    a = np.exp(gram - gram.max(0, keepdims=True))
    a = a / a.sum(0, keepdims=True)
    return x @ a

  def feats(out, codes, valid_b, b):
    x = np.zeros((4, K + 10))
    for (bb, m, y, xx) in cells:
      if bb == b and valid_b[m]:
        x[m] = np.concatenate([_sig(np.asarray(out.head.heatmap[b, y, xx], np.float64)), codes[b, m]])
    parts, st = [attn(x)], 0
    for gsz in groups:
      parts.append(attn(x[:, st:st + gsz]))
      st += gsz
    return _np_dense(np.concatenate(parts, -1), p["relation_fuse"])

  tot, nobj = 0.0, 0
  for b in range(B):
    valid_b = vs[b] & vt[b]
    o_s, o_t = feats(s_out, cs, valid_b, b), feats(t_out, ct, valid_b, b)
    for (bb, m, _, _) in cells:
      if bb == b and valid_b[m]:
        tot += np.sum(np.abs(o_s[m] - o_t[m]))
        nobj += 1
  attn_ref = tot / max(nobj, 1)
  np.testing.assert_allclose(float(metrics["kd_itkd_attn"]), attn_ref, rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(loss, 0.5 * (ae + attn_ref), rtol=1e-4)


@pytest.mark.parametrize("name", sorted(bl.BASELINES))
def test_registry_gradients_reach_student_only(name, tiny_config):
  cfg = tiny_config
  cfg.data.point_cloud_range = list(PC)
  cfg.distill.baseline.pd_num_voxels = 5
  cfg.distill.baseline.pd_k = 3
  perm = np.random.default_rng(5).permutation(24)
  s_out, t_out, g = _output(0, 3, 3, perm=perm), _output(1, 6, 5), _gt()
  kd = bl.make_baseline(cfg, name)
  assert kd.det_loss_weight == (0.5 if name == "itkd" else 1.0)
  variables = kd.init(jax.random.PRNGKey(0), s_out, t_out, g)

  def f(s, t):
    return kd.loss(variables, s, t, g)[0]

  loss, (gs, gt) = jax.jit(jax.value_and_grad(f, argnums=(0, 1), allow_int=True))(s_out, t_out)
  assert np.isfinite(float(loss)) and float(loss) > 0
  s_norm = sum(float(jnp.sum(jnp.abs(x))) for x in jax.tree_util.tree_leaves(gs)
               if jnp.issubdtype(x.dtype, jnp.floating))
  t_norm = sum(float(jnp.sum(jnp.abs(x))) for x in jax.tree_util.tree_leaves(gt)
               if jnp.issubdtype(x.dtype, jnp.floating))
  assert s_norm > 0 and t_norm == 0
  if name != "sparsekd":
    flat = traverse_util.flatten_dict(variables["params"])
    assert len(flat) > 0


def test_unknown_baseline(tiny_config):
  with pytest.raises(ValueError, match="unknown KD baseline"):
    bl.make_baseline(tiny_config, "nope")


def test_sparsekd_dense_regression_maps():
  rng = np.random.default_rng(9)
  s_out, t_out, g = _output(0, 3, 2), _output(1, 4, 2), _gt()
  ds = rng.normal(size=(B, H, W, 10)).astype(np.float32)
  dt = rng.normal(size=(B, H, W, 10)).astype(np.float32)
  s_out = s_out.replace(head=s_out.head.replace(dense_boxes=jnp.asarray(ds)))
  t_out = t_out.replace(head=t_out.head.replace(dense_boxes=jnp.asarray(dt)))
  _, _, metrics = _run(bl.SparseKDLoss(PC), s_out, t_out, g)
  tot, n = 0.0, 0
  for b in range(B):
    for m in range(4):
      ix, iy = math.floor(g["gt_boxes"][b, m, 0] + 4), math.floor(g["gt_boxes"][b, m, 1] + 4)
      if g["gt_mask"][b, m] and 0 <= ix < W and 0 <= iy < H:
        tot += np.sum(np.abs(ds[b, iy, ix] - dt[b, iy, ix]))
        n += 1
  np.testing.assert_allclose(float(metrics["kd_sparsekd_reg"]), tot / (n + 1e-4), rtol=1e-5)


class _TinyDet(__import__("flax").linen.Module):
  """Stand-in detector: learned BEV map -> heatmap / queries; voxel features from the batch."""
  width: int

  @__import__("flax").linen.compact
  def __call__(self, batch, train):
    import flax.linen as nn
    b = batch["points"].shape[0]
    base = self.param("bev", nn.initializers.normal(1.0), (H, W, self.width))
    bev = jnp.broadcast_to(base, (b, H, W, self.width)) * (1 + jnp.mean(batch["points"]))
    hm = nn.Dense(K)(bev)
    qi = jnp.tile(jnp.arange(Q, dtype=jnp.int32)[None] * 9, (b, 1))
    qb = nn.Dense(10)(bev.reshape(b, H * W, -1))[:, :Q * 9:9]
    head = HeadOutput(heatmap=hm, query_logits=hm.reshape(b, H * W, K)[:, :Q * 9:9], query_boxes=qb,
                      query_iou=jnp.zeros((b, Q)), query_index=qi,
                      query_label=jnp.zeros((b, Q), jnp.int32), query_score=jnp.ones((b, Q)))
    vox = _voxels(np.random.default_rng(7), 24, 1)
    vox = vox.with_features(nn.Dense(self.width)(jnp.ones((24, 1)) * jnp.arange(24.0)[:, None] / 24))
    return DetectorOutput(head=head, voxels=vox, block_voxels=(vox,), bev=bev)


def _fns(width):
  import types
  from mambakd_jax.models.heads.common import Detections
  mod = _TinyDet(width)
  apply = lambda v, batch, train, rng: (mod.apply(v, batch, train), v.get("batch_stats", {}))
  loss = lambda out, batch: (jnp.mean(out.head.heatmap ** 2) + 0.01 * jnp.sum(batch["gt_mask"]), {})
  decode = lambda out: Detections(boxes=jnp.ones((B, 3, 9)), scores=jnp.full((B, 3), 0.9),
                                  labels=jnp.zeros((B, 3), jnp.int32), mask=jnp.ones((B, 3), bool))
  return types.SimpleNamespace(apply=apply, loss=loss, decode=decode), mod


@pytest.mark.parametrize("name,label_kd", [("fitnet", [0.5, 0.5, 0.5])])
def test_baseline_distill_step(name, label_kd, tiny_config):
  import optax
  from mambakd_jax.train.state import TrainState
  cfg = tiny_config
  cfg.data.point_cloud_range = list(PC)
  batch = dict(_gt(), points=jnp.ones((B, 4, 5)))
  batch = {k: jnp.asarray(v) for k, v in batch.items()}
  s_fns, s_mod = _fns(3)
  t_fns, t_mod = _fns(6)
  s_vars = s_mod.init(jax.random.PRNGKey(0), batch, False)
  t_vars = t_mod.init(jax.random.PRNGKey(1), batch, False)
  from mambakd_jax.train.step import init_kd_params, make_step
  kd = bl.make_baseline(cfg, name)
  kd = dataclasses.replace(kd, batch_transform=bl.label_kd_transform(t_fns.decode, label_kd))
  kd_vars = init_kd_params(kd, s_fns, s_vars, t_fns, t_vars, batch, jax.random.PRNGKey(2))
  state = TrainState.create({"detector": s_vars["params"], "kd": kd_vars}, optax.adam(1e-2),
                            jax.random.PRNGKey(3))
  step = jax.jit(make_step(s_fns, kd=kd, teacher_fns=t_fns))
  new, m = step(state, t_vars, batch)
  np.testing.assert_allclose(float(m["loss"]), kd.det_loss_weight * float(m["loss_gt"]) + float(m["loss_kd"]),
                             rtol=1e-5)
  changed = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), new.params["kd"], state.params["kd"])
  assert any(jax.tree.leaves(changed))
  if label_kd is not None:
    assert int(m["kd_label_boxes"]) == 2 + 2      # 3 confident teacher boxes fill the 2 free slots per sample


def test_sparsekd_init_uses_segments(tiny_config):
  from mambakd_jax.config import make_config
  t_cfg = make_config("tiny")
  s_cfg = make_config("tiny", width_bb=0.5)
  ts = sum(t_cfg.model.bev.num_upsample_filters)
  ss = sum(s_cfg.model.bev.num_upsample_filters)
  rng = np.random.default_rng(0)
  tv = {"params": {"head": {"kernel": rng.normal(size=(ts, 4))}}, "batch_stats": {}}
  sv = {"params": {"head": {"kernel": np.zeros((ss, 4))}}, "batch_stats": {}}
  out, counts = bl.sparsekd_init(tv, sv, t_cfg.model, s_cfg.model)
  seg_t = t_cfg.model.bev.num_upsample_filters
  seg_s = s_cfg.model.bev.num_upsample_filters
  idx = np.concatenate([sum(seg_t[:i]) + np.arange(n) for i, n in enumerate(seg_s)])
  np.testing.assert_allclose(out["params"]["head"]["kernel"], tv["params"]["head"]["kernel"][idx])
  assert counts["narrowed"] == 1


# ------------------------------------------------------------------ SparseKD knobs in training


def test_sparsekd_label_kd_step_threshold(tiny_config):
  """Label KD in the jitted step: threshold 0 adds the confident teacher boxes, 1.01 adds none."""
  import optax
  import types
  from mambakd_jax.models.heads.common import Detections
  from mambakd_jax.train.state import TrainState
  cfg = tiny_config
  cfg.data.point_cloud_range = list(PC)
  batch = {k: jnp.asarray(v) for k, v in dict(_gt(), points=jnp.ones((B, 4, 5))).items()}
  s_fns, s_mod = _fns(3)
  t_fns, t_mod = _fns(6)
  t_boxes = np.tile(np.array([[1.0, 1.0, 0, 1.0, 1.0, 1.0, 0, 0, 0]], np.float32), (B, 3, 1))
  t_boxes[:, :, 0] += np.arange(3)                                    # three distinct boxes
  t_fns = types.SimpleNamespace(
      apply=t_fns.apply, loss=t_fns.loss,
      decode=lambda out: Detections(boxes=jnp.asarray(t_boxes), scores=jnp.tile(jnp.array([0.2, 0.9, 0.6]), (B, 1)),
                                    labels=jnp.zeros((B, 3), jnp.int32), mask=jnp.ones((B, 3), bool)))
  pos = lambda out, b: (jnp.mean(out.head.heatmap ** 2) + 0.01 * jnp.sum(b["gt_mask"]),
                        {"num_pos": jnp.sum(b["gt_mask"])})      # stand-in: one positive per target
  s_fns = types.SimpleNamespace(apply=s_fns.apply, loss=pos, decode=s_fns.decode)
  s_vars = s_mod.init(jax.random.PRNGKey(0), batch, False)
  t_vars = t_mod.init(jax.random.PRNGKey(1), batch, False)
  from mambakd_jax.train.step import make_step
  state = TrainState.create({"detector": s_vars["params"], "kd": {}}, optax.adam(1e-2), jax.random.PRNGKey(3))
  out = {}
  for thr in (0.0, 1.01):
    cfg.distill.baseline.sparsekd_score_thresh = thr
    cfg.distill.baseline.sparsekd_label_gt_iou = 0.1
    kd = bl.make_baseline(cfg, "sparsekd", teacher_decode=t_fns.decode)
    step = jax.jit(make_step(s_fns, kd=kd, teacher_fns=t_fns))
    out[thr] = jax.device_get(step(state, t_vars, batch)[1])
  n_gt = int(np.sum(_gt()["gt_mask"]))
  assert int(out[0.0]["kd_label_boxes"]) == 4 and int(out[0.0]["num_pos"]) == n_gt + 4   # 2 free slots each
  assert int(out[1.01]["kd_label_boxes"]) == 0 and int(out[1.01]["num_pos"]) == n_gt
  np.testing.assert_allclose(float(out[0.0]["loss_gt"]) - float(out[1.01]["loss_gt"]), 0.04, rtol=1e-4)
  np.testing.assert_allclose(float(out[0.0]["loss_kd"]), float(out[1.01]["loss_kd"]), rtol=1e-6)  # KD: real GT


def _cheap_init(fns, cache):
  """ModelFns whose init draws N(0, 1) numpy values of the real variable shapes (no XLA init compile;
  the shapes are traced once per entry of `cache`)."""
  import dataclasses

  def init(rng, batch):
    if "shapes" not in cache:
      cache["shapes"] = jax.eval_shape(fns.init, rng, batch)
    shapes = cache["shapes"]
    r = np.random.default_rng(np.asarray(jax.random.key_data(rng)).tolist())
    return jax.tree.map(lambda x: jnp.asarray(r.normal(size=x.shape).astype(x.dtype)), shapes)

  return dataclasses.replace(fns, init=init)


def _tiny_sparsekd_setup(monkeypatch):
  from mambakd_jax.bench.complexity import make_point_batch
  from mambakd_jax.config import make_config
  from mambakd_jax.train import loop
  cfg = make_config("tiny", name="student", width_bb=0.5, width_dh=0.5)
  cfg.distill.method = "sparsekd"
  t_cfg = make_config("tiny", name="teacher")
  rng = np.random.default_rng(0)
  r = cfg.data.point_cloud_range
  clouds = [np.stack([rng.uniform(r[0], r[3], 300), rng.uniform(r[1], r[4], 300), rng.uniform(-2, 0, 300),
                      np.full(300, 5.0), np.zeros(300)], 1).astype(np.float32) for _ in range(2)]
  boxes = [np.array([[3.0, 2.0, -1.0, 4.0, 1.8, 1.6, 0.3, 0, 0]], np.float32)] * 2
  batch = make_point_batch(clouds, cfg, max_voxels=512, gt_boxes=boxes, gt_labels=[np.array([0])] * 2)

  class _DS:
    def __len__(self):
      return 2

    def get_batch(self, idx, epoch, rng=None):
      return {k: v[:len(idx)].copy() for k, v in batch.items()}

  real_fns = loop.detector_fns
  caches = {}
  monkeypatch.setattr(loop, "detector_fns", lambda c: _cheap_init(
      real_fns(c), caches.setdefault(c.model.to_json_best_effort(), {})))
  t_vars = loop.detector_fns(t_cfg).init(jax.random.PRNGKey(5), _DS().get_batch([0], 0))
  return cfg, t_cfg, t_vars, _DS()


def test_sparsekd_pipeline_knobs(tmp_path, monkeypatch):
  """distill_student("sparsekd"): sparsekd_tgi switches the teacher-guided init, the label-KD knobs
  reach the step. The loop is replaced by one that only builds the initial state (no step compile)
  and the detectors' init by numpy draws of the real shapes (TGI only reads shapes and values)."""
  from mambakd_jax import pipeline
  from mambakd_jax.train import loop
  cfg, t_cfg, t_vars, ds = _tiny_sparsekd_setup(monkeypatch)
  seen = {}
  real_transform = bl.label_kd_transform

  def record_step(*args, **kwargs):
    seen["step_kwargs"] = kwargs
    return real_transform(*args, **kwargs)

  def fake_loop(**kw):
    seen["state"] = kw["make_state"]()
    return loop.LoopResult(state=seen["state"], history=[], steps_run=0, resumed_from=None, last_metrics={})

  from mambakd_jax.train import step as train_step
  monkeypatch.setattr(bl, "label_kd_transform", record_step)
  monkeypatch.setattr(loop, "run_loop", fake_loop)
  monkeypatch.setattr(train_step, "init_kd_params", lambda *a: {})    # SparseKD has no adapter (skips 2 traces)
  # distill_student initialises the student as the student trained alone (pipeline.student_keys)
  p_rng = jax.random.split(jax.random.PRNGKey(int(cfg.train.seed)))[0]
  plain = loop.detector_fns(cfg).init(p_rng, ds.get_batch([0], 0))
  states = {}
  for tgi in (False, True):
    cfg.distill.baseline.sparsekd_tgi = tgi
    pipeline.distill_student(cfg, t_cfg, t_vars, str(tmp_path / f"tgi{tgi}"), ds, ds)
    states[tgi] = seen["state"]
  leaves = lambda tree: jax.tree.leaves(jax.device_get(tree))
  for a, b in zip(leaves(states[False].params["detector"]), leaves(plain["params"])):
    np.testing.assert_array_equal(a, b)
  guided, counts = bl.sparsekd_init(t_vars, plain, t_cfg.model, cfg.model)
  assert counts["narrowed"] > 0
  for a, b in zip(leaves(states[True].params["detector"]), leaves(guided["params"])):
    np.testing.assert_array_equal(a, b)
  assert any(not np.array_equal(a, b) for a, b in zip(leaves(states[True].params["detector"]),
                                                      leaves(plain["params"])))
  n_cls = len(cfg.data.class_names)
  assert seen["step_kwargs"] == {"label_kd_thresh": (0.6,) * n_cls, "label_kd_gt_iou": 0.1}
  monkeypatch.setattr(loop, "run_loop", lambda **kw: loop.LoopResult(None, [], 0, None, {}))
  monkeypatch.setattr(pipeline, "variables_of", lambda state: {})
  cfg.distill.baseline.sparsekd_score_thresh = 0.0
  pipeline.distill_student(cfg, t_cfg, t_vars, str(tmp_path / "thr0"), ds, ds)
  assert seen["step_kwargs"]["label_kd_thresh"] == (0.0,) * n_cls
  cfg.distill.baseline.sparsekd_label_kd = False
  pipeline.distill_student(cfg, t_cfg, t_vars, str(tmp_path / "off"), ds, ds)
  assert seen["step_kwargs"]["label_kd_thresh"] is None
