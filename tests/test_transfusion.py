"""TransFusion head: targets, Hungarian matching, losses, decoding, and a tiny overfit run."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mambakd_jax.config import make_config
from mambakd_jax.models.heads import TransFusionHead, build_head
from mambakd_jax.models.heads import common
from mambakd_jax.models.heads import targets as tg
from mambakd_jax.models.heads.transfusion import LocalDecoderLayer
from mambakd_jax.models.outputs import HeadOutput
from mambakd_jax.ops.assign import hungarian_assign

PCR = (-6.4, -6.4, -3.0, 6.4, 6.4, 1.0)
VOX = (0.4, 0.4, 0.5)   # stride 2 -> 0.8 m cells, 16 x 16 grid


def _head(**kw):
  cfg = make_config("tiny")
  h = TransFusionHead.from_config(cfg.model.head, cfg.data.class_names, PCR, VOX)
  return h.clone(**kw) if kw else h


HEAD = _head()
BEV = jnp.asarray(np.random.default_rng(0).normal(size=(2, 16, 16, 16)), jnp.float32)
# Shared compiles for the tests below.
_init = jax.jit(lambda k, x: HEAD.init(k, x, train=False))
_forward = jax.jit(lambda v, x: HEAD.apply(v, x, train=True, mutable=["batch_stats"])[0])
_decode = jax.jit(HEAD.decode)


# ----------------------------------------------------------------------------- targets
def test_gaussian_radius_hand_values():
  # h = w = 4, overlap 0.1: a3 = 0.4, b3 = -1.6, c3 = -14.4 -> (-1.6 + sqrt(2.56 + 23.04)) / 2.
  np.testing.assert_allclose(float(tg.gaussian_radius(4.0, 4.0, 0.1)), (-1.6 + np.sqrt(25.6)) / 2, rtol=1e-6)
  # h = w = 20: (-8 + sqrt(640)) / 2.
  np.testing.assert_allclose(float(tg.gaussian_radius(20.0, 20.0, 0.1)), (-8 + np.sqrt(640.0)) / 2, rtol=1e-6)
  # h=2, w=30: r1 = (32 + sqrt(32^2 - 4*60*0.9/1.1)) / 2 and r3 = (-6.4 + sqrt(6.4^2 + 1.6*54)) / 2.
  r3 = (-6.4 + np.sqrt(6.4 ** 2 + 1.6 * 54.0)) / 2
  np.testing.assert_allclose(float(tg.gaussian_radius(2.0, 30.0, 0.1)), r3, rtol=1e-6)
  r = tg.heatmap_radius(jnp.array([4.0, 20.0]), jnp.array([4.0, 20.0]), 0.1, 2)
  np.testing.assert_array_equal(np.asarray(r), [2, 8])


def _naive_heatmap(centres, radii, labels, mask, h, w, k):
  hm = np.zeros((h, w, k))
  for (cx, cy), r, lab, m in zip(centres, radii, labels, mask):
    if not m:
      continue
    sigma = (2 * r + 1) / 6
    for y in range(max(0, cy - r), min(h, cy + r + 1)):
      for x in range(max(0, cx - r), min(w, cx + r + 1)):
        g = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma ** 2))
        if g >= np.finfo(np.float32).eps:
          hm[y, x, lab] = max(hm[y, x, lab], g)
  return hm


def test_draw_heatmap_vs_naive():
  centres = np.array([[3, 4], [5, 5], [0, 11], [9, 2], [7, 7]], np.int32)
  radii = np.array([2, 3, 2, 4, 2], np.int32)
  labels = np.array([1, 1, 0, 2, 0], np.int32)
  mask = np.array([1, 1, 1, 1, 0], bool)
  got = np.asarray(tg.draw_heatmap(centres, radii, labels, mask, (12, 10), 3))
  np.testing.assert_allclose(got, _naive_heatmap(centres, radii, labels, mask, 12, 10, 3), atol=1e-6)
  assert got[4, 3, 1] == 1.0 and got[7, 7, 0] == 0.0


def test_encode_decode_hand_and_roundtrip():
  box = np.array([[-6.4 + 0.8 * 3.25, -6.4 + 0.8 * 7.5, -1.0, 4.0, 2.0, 1.6, 0.4, 1.5, -0.5]], np.float32)
  code = np.asarray(tg.encode_boxes(box, PCR, VOX, 2.0))[0]
  np.testing.assert_allclose(code[:3], [3.25, 7.5, -1.0 + 0.8], atol=1e-5)
  np.testing.assert_allclose(code[3:6], np.log([4.0, 2.0, 1.6]), atol=1e-6)
  np.testing.assert_allclose(code[6:], [np.sin(0.4), np.cos(0.4), 1.5, -0.5], atol=1e-6)
  np.testing.assert_allclose(np.asarray(tg.decode_boxes(code[None], PCR, VOX, 2.0)), box, atol=1e-5)


def test_focal_losses_vs_formula():
  rng = np.random.default_rng(0)
  x = rng.normal(size=50).astype(np.float32) * 3
  t = (rng.uniform(size=50) > 0.5).astype(np.float32)
  p = 1 / (1 + np.exp(-x.astype(np.float64)))
  ref = -(0.25 * t * (1 - p) ** 2 * np.log(p) + 0.75 * (1 - t) * p ** 2 * np.log(1 - p))
  np.testing.assert_allclose(np.asarray(common.sigmoid_focal_loss(x, t)), ref, rtol=1e-4, atol=1e-6)
  tg_ = rng.uniform(size=50).astype(np.float32)
  tg_[:5] = 1.0
  pc = np.clip(p, 1e-4, 1 - 1e-4)
  ref2 = -np.where(tg_ == 1, (1 - pc) ** 2 * np.log(pc), (1 - tg_) ** 4 * pc ** 2 * np.log(1 - pc))
  np.testing.assert_allclose(np.asarray(common.gaussian_focal_loss(x, tg_)), ref2, rtol=1e-4, atol=1e-6)


# ----------------------------------------------------------------------------- Hungarian
def _brute_force(cost, col_mask):
  cols = [j for j in range(cost.shape[1]) if col_mask[j]]
  p = cost.shape[0]
  best, best_assign = np.inf, None
  k = min(p, len(cols))
  for rows in itertools.permutations(range(p), k):
    for cs in itertools.permutations(cols, k):
      c = sum(cost[r, cc] for r, cc in zip(rows, cs))
      if c < best - 1e-12:
        best, best_assign = c, dict(zip(rows, cs))
  out = np.full(p, -1)
  for r, cc in (best_assign or {}).items():
    out[r] = cc
  return out


@pytest.mark.parametrize("p,g", [(5, 3), (3, 4), (4, 4)])
def test_hungarian_vs_brute_force(p, g):
  rng = np.random.default_rng(p * 10 + g)
  cost = rng.normal(size=(3, p, g)).astype(np.float32)
  col_mask = rng.uniform(size=(3, g)) > 0.25
  col_mask[:, 0] = True
  got = np.asarray(jax.jit(jax.vmap(lambda c, m: hungarian_assign(c, None, m)))(cost, col_mask))
  for b in range(3):
    np.testing.assert_array_equal(got[b], _brute_force(cost[b].astype(np.float64), col_mask[b]))


def test_hungarian_no_columns():
  got = hungarian_assign(jnp.ones((3, 2)), None, jnp.zeros((2,), bool))
  np.testing.assert_array_equal(np.asarray(got), [-1, -1, -1])


# ----------------------------------------------------------------------------- forward
def test_forward_shapes_and_query_invariants():
  head, bev = HEAD, BEV
  v = _init(jax.random.PRNGKey(0), bev)
  out = _forward(v, bev)
  q, k = head.num_proposals, head.num_classes
  assert out.heatmap.shape == (2, 16, 16, k) and out.query_logits.shape == (2, q, k)
  assert out.query_boxes.shape == (2, q, 10) and out.query_iou.shape == (2, q)
  hm = jax.nn.sigmoid(np.asarray(out.heatmap, np.float64)).reshape(2, 256, k)
  idx, lab = np.asarray(out.query_index), np.asarray(out.query_label)
  for b in range(2):
    np.testing.assert_allclose(np.asarray(out.query_score)[b], hm[b, idx[b], lab[b]], rtol=1e-5)
    for i, c in zip(idx[b], lab[b]):
      y, x = divmod(int(i), 16)
      if c in head.no_suppress_classes:
        continue
      assert 1 <= y <= 14 and 1 <= x <= 14           # the border is never a peak
      win = hm[b].reshape(16, 16, k)[y - 1:y + 2, x - 1:x + 2, c]
      assert hm[b, i, c] >= win.max() - 1e-7        # a 3x3 local maximum
  assert head.no_suppress_classes == (8, 9) and head.nms_classes == (8, 9)
  # Focal-loss prior: the untrained heatmap says "background" (median cell probability ~0.1, not 0.5).
  assert 0.05 < float(np.median(hm)) < 0.2


def test_local_cross_attention_ignores_cells_outside_the_window():
  layer = LocalDecoderLayer(8, 2, 16)
  rng = np.random.default_rng(0)
  h = w = 6
  q = jnp.asarray(rng.normal(size=(1, 2, 8)), jnp.float32)
  keys = rng.normal(size=(1, h * w, 8)).astype(np.float32)
  kpos = jnp.asarray(rng.normal(size=(1, h * w, 8)), jnp.float32)
  cells = np.array([[7, 28]])  # (y, x) = (1, 1) and (4, 4), radius 1
  off = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
  wy, wx = cells[..., None] // w + off[:, 0], cells[..., None] % w + off[:, 1]
  win_index = jnp.asarray(wy * w + wx, jnp.int32)
  win_mask = jnp.ones(win_index.shape, bool).at[0, 1, 8].set(False)  # drop one key of query 1
  v = layer.init(jax.random.PRNGKey(0), q, q, keys, kpos, win_index, win_mask)
  apply = jax.jit(layer.apply)
  base = np.asarray(apply(v, q, q, keys, kpos, win_index, win_mask))
  changed = keys.copy()
  outside = np.setdiff1d(np.arange(h * w), np.asarray(win_index).ravel())
  changed[0, outside] += 10.0
  changed[0, int(win_index[0, 1, 8])] -= 7.0  # the masked key
  np.testing.assert_allclose(np.asarray(apply(v, q, q, changed, kpos, win_index, win_mask)), base, atol=1e-5)
  changed[0, int(win_index[0, 0, 4])] += 1.0  # a key inside query 0's window changes only query 0
  moved = np.asarray(apply(v, q, q, changed, kpos, win_index, win_mask))
  assert np.abs(moved[0, 0] - base[0, 0]).max() > 1e-4
  np.testing.assert_allclose(moved[0, 1], base[0, 1], atol=1e-5)


# ----------------------------------------------------------------------------- assignment + loss
def _fake_output(head, gt, lab, q=6):
  """A HeadOutput whose query 2 / 4 reproduce GT 0 / 1 exactly; other queries are far away."""
  k = head.num_classes
  codes = np.tile(np.asarray(head.encode_boxes(np.array([[5.5, 5.5, 0.0, 0.5, 0.5, 0.5, 0, 0, 0]], np.float32))), (q, 1))
  codes[:, 0] -= np.arange(q)  # distinct far boxes
  codes[2] = np.asarray(head.encode_boxes(gt[0:1]))[0]
  codes[4] = np.asarray(head.encode_boxes(gt[1:2]))[0]
  logits = np.full((q, k), -4.0, np.float32)
  logits[2, lab[0]] = 4.0
  logits[4, lab[1]] = 4.0
  iou = np.zeros(q, np.float32)
  iou[[2, 4]] = 1.0
  return HeadOutput(heatmap=jnp.full((1, 16, 16, k), -8.0), query_logits=jnp.asarray(logits[None]),
                    query_boxes=jnp.asarray(codes[None]), query_iou=jnp.asarray(iou[None]),
                    query_index=jnp.arange(q, dtype=jnp.int32)[None],
                    query_label=jnp.asarray([[1, 1, lab[0], 1, lab[1], 1]], jnp.int32),
                    query_score=jnp.full((1, q), 0.9))


def test_assignment_and_loss_terms_hand_case():
  head = _head()
  gt = np.zeros((3, 9), np.float32)
  gt[0] = [1.3, 2.1, -1, 4, 1.8, 1.5, 0.3, 1.0, 0]
  gt[1] = [-3.1, -2.2, -0.8, 0.8, 0.7, 1.7, -1.0, 0, 0]
  gt[2] = [5.5, 5.5, 0.0, 0.5, 0.5, 0.5, 0, 0, 0]   # padding row that coincides with a query
  lab = np.array([0, 8, 2], np.int32)
  mask = np.array([True, True, False])
  out = _fake_output(head, gt, lab)
  idx = np.asarray(jax.jit(head.assign_targets)(out.query_logits[0], out.query_boxes[0], gt, lab, mask))
  np.testing.assert_array_equal(idx, [-1, -1, 0, -1, 1, -1])
  batch = {"gt_boxes": gt[None], "gt_labels": lab[None], "gt_mask": mask[None]}
  total, m = jax.jit(head.loss)(out, batch)
  assert float(m["num_pos"]) == 2.0
  assert abs(float(m["loss_bbox"])) < 1e-5 and abs(float(m["loss_iou"])) < 1e-4
  np.testing.assert_allclose(float(m["matched_iou"]), 1.0, atol=1e-4)
  # Class focal: positives at logit +4 on their class, everything else a negative at -4 / +4.
  logits = np.asarray(out.query_logits[0], np.float64)
  t = np.zeros_like(logits)
  t[2, lab[0]] = t[4, lab[1]] = 1
  p = 1 / (1 + np.exp(-logits))
  ref = -(0.25 * t * (1 - p) ** 2 * np.log(p) + 0.75 * (1 - t) * p ** 2 * np.log(1 - p)).sum() / 2
  np.testing.assert_allclose(float(m["loss_cls"]), ref, rtol=1e-4)
  # Heatmap: target has exactly two peaks (padding row draws nothing).
  hm_t = np.asarray(head.heatmap_targets(jnp.asarray(gt), jnp.asarray(lab), jnp.asarray(mask), (16, 16)))
  assert (hm_t == 1).sum() == 2 and hm_t[..., 2].max() == 0
  cx, cy = int((1.3 + 6.4) / 0.8), int((2.1 + 6.4) / 0.8)
  assert hm_t[cy, cx, 0] == 1.0
  np.testing.assert_allclose(float(total), sum(float(m[k]) for k in ("loss_hm", "loss_cls", "loss_bbox", "loss_iou")),
                             rtol=1e-5)


def test_unlabelled_frame_adds_no_loss():
  """A batch of (frame A, any frame X with labelled=False and no boxes) has frame A's one-frame loss:
  X's negatives are unknown, so it must not count as background."""
  head = _head()
  gt = np.zeros((3, 9), np.float32)
  gt[0] = [1.3, 2.1, -1, 4, 1.8, 1.5, 0.3, 1.0, 0]
  gt[1] = [-3.1, -2.2, -0.8, 0.8, 0.7, 1.7, -1.0, 0, 0]
  lab = np.array([0, 8, -1], np.int32)
  mask = np.array([True, True, False])
  a = _fake_output(head, gt, lab)
  rng = np.random.default_rng(3)
  a = a.replace(heatmap=jnp.asarray(rng.normal(size=a.heatmap.shape), jnp.float32))
  x = jax.tree.map(lambda v: jnp.asarray(rng.normal(size=v.shape), v.dtype) if v.dtype == jnp.float32 else v, a)
  both = jax.tree.map(lambda u, v: jnp.concatenate([u, v]), a, x)
  one = {"gt_boxes": gt[None], "gt_labels": lab[None], "gt_mask": mask[None]}
  two = {"gt_boxes": np.stack([gt, np.zeros_like(gt)]), "gt_labels": np.stack([lab, np.full(3, -1, np.int32)]),
         "gt_mask": np.stack([mask, np.zeros(3, bool)]), "labelled": np.array([True, False])}
  ref_total, ref = jax.jit(head.loss)(a, one)
  total, m = jax.jit(head.loss)(both, two)
  for k in ("loss_hm", "loss_cls", "loss_bbox", "loss_iou", "num_pos"):
    np.testing.assert_allclose(float(m[k]), float(ref[k]), rtol=1e-5, atol=1e-7, err_msg=k)
  np.testing.assert_allclose(float(total), float(ref_total), rtol=1e-5)
  # Marked labelled, the same empty frame is background and raises the loss.
  two["labelled"] = np.array([True, True])
  assert float(jax.jit(head.loss)(both, two)[0]) > float(ref_total) + 1e-3


def test_decode_scores_range_and_class_nms():
  head = _head()
  k = head.num_classes
  base = [0.0, 0.0, -1.0, 0.8, 0.8, 1.7, 0.0, 0.0, 0.0]
  boxes = np.array([base, base, base, base, base], np.float32)
  boxes[1, 0] += 0.1           # overlaps box 0 (both pedestrians -> NMS)
  boxes[2:4, 3:5] = [4.0, 1.8]  # two overlapping cars: no NMS for class 0
  boxes[3, 0] += 0.1
  boxes[4, 0] = 40.0           # outside post_center_range (+-30 m in the tiny config)
  labels = np.array([8, 8, 0, 0, 0], np.int32)
  codes = np.asarray(head.encode_boxes(boxes))
  logits = np.full((5, k), -3.0, np.float32)
  logits[np.arange(5), labels] = [2.0, 1.0, 1.5, 0.5, 3.0]
  qs = np.array([0.9, 0.8, 0.7, 0.6, 0.9], np.float32)
  iou_pred = np.array([0.6, 0.2, 0.0, -0.4, 0.9], np.float32)
  out = HeadOutput(heatmap=jnp.zeros((1, 16, 16, k)), query_logits=jnp.asarray(logits[None]),
                   query_boxes=jnp.asarray(codes[None]), query_iou=jnp.asarray(iou_pred[None]),
                   query_index=jnp.zeros((1, 5), jnp.int32), query_label=jnp.asarray(labels[None]),
                   query_score=jnp.asarray(qs[None]))
  det = jax.jit(lambda o: head.decode(o, 6))(out)
  sig = 1 / (1 + np.exp(-logits[np.arange(5), labels].astype(np.float64)))
  score = np.sqrt(sig * qs) * np.sqrt(np.clip((iou_pred + 1) / 2, 0, 1))
  keep = [0, 2, 3]  # box 1 suppressed by box 0 (same class 8), box 4 out of range
  order = sorted(keep, key=lambda i: -score[i])
  m = np.asarray(det.mask[0])
  assert m.sum() == 3 and m[:3].all()
  np.testing.assert_allclose(np.asarray(det.scores[0, :3]), score[order], rtol=1e-5)
  np.testing.assert_array_equal(np.asarray(det.labels[0, :3]), labels[order])
  np.testing.assert_allclose(np.asarray(det.boxes[0, :3]), boxes[order], atol=1e-4)
  assert det.boxes.shape == (1, 6, 9) and np.asarray(det.labels[0, 3:]).tolist() == [-1, -1, -1]


# ----------------------------------------------------------------------------- overfit
def test_tiny_head_overfits_two_boxes():
  # Sample 0 holds a car and a pedestrian; sample 1 has no GT at all (padding only).
  head, bev = HEAD, BEV
  gt = np.zeros((2, 4, 9), np.float32)
  gt[0, 0] = [1.3, 2.1, -1, 4, 1.8, 1.5, 0.3, 1.0, 0]
  gt[0, 1] = [-3.1, -2.2, -0.8, 0.8, 0.7, 1.7, 0.0, 0, 0]
  lab = np.array([[0, 8, -1, -1], [-1, -1, -1, -1]], np.int32)
  batch = {"gt_boxes": jnp.asarray(gt), "gt_labels": jnp.asarray(lab), "gt_mask": jnp.asarray(lab >= 0)}
  v = _init(jax.random.PRNGKey(0), bev)
  opt = optax.adam(3e-3)

  def loss_fn(p, stats):
    out, upd = head.apply({"params": p, "batch_stats": stats}, bev, train=True, mutable=["batch_stats"])
    return head.loss(out, batch)[0], upd["batch_stats"]

  @jax.jit
  def step(p, s, o):
    (l, s), g = jax.value_and_grad(loss_fn, has_aux=True)(p, s)
    u, o = opt.update(g, o, p)
    return optax.apply_updates(p, u), s, o, l

  params, stats, state = v["params"], v["batch_stats"], opt.init(v["params"])
  losses = []
  for _ in range(600):   # the pedestrian's box needs ~600 Adam steps from the focal-loss prior init
    params, stats, state, l = step(params, stats, state)
    losses.append(float(l))
  losses = np.asarray(losses)
  assert np.isfinite(losses).all() and losses[-10:].mean() < losses[0] / 10
  det = _decode(_forward({"params": params, "batch_stats": stats}, bev))
  for g, c in zip(gt[0, :2], lab[0, :2]):
    sel = np.nonzero(np.asarray(det.mask[0]) & (np.asarray(det.labels[0]) == c))[0]
    best = sel[np.argmax(np.asarray(det.scores[0])[sel])]
    bx = np.asarray(det.boxes[0, best])
    assert np.linalg.norm(bx[:2] - g[:2]) < 0.4, (bx, g)
    np.testing.assert_allclose(bx[3:6], g[3:6], rtol=0.2)


def test_build_head_and_bad_input():
  cfg = make_config("tiny")
  assert isinstance(build_head(cfg), TransFusionHead)
  cfg.model.head.type = "nope"
  with pytest.raises(ValueError, match="head.type"):
    build_head(cfg)
  with pytest.raises(ValueError, match="B, H, W, C"):
    _head().init(jax.random.PRNGKey(0), jnp.zeros((16, 16, 4)), False)



def test_head_checks_its_geometry():
  with pytest.raises(ValueError, match="geometry"):
    HEAD.init(jax.random.PRNGKey(0), jnp.zeros((1, 8, 8, 4)), False)
