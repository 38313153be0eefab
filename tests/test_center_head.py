"""CenterHead: targets vs a numpy reimplementation, loss, decode/NMS, and a tiny overfit run."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mambakd_jax.config import make_config
from mambakd_jax.models.heads import CenterHead, build_head
from mambakd_jax.models.heads.center import raw_to_code
from mambakd_jax.models.outputs import HeadOutput

PCR = (-6.4, -6.4, -3.0, 6.4, 6.4, 1.0)
VOX = (0.4, 0.4, 0.5)   # stride 2 -> 0.8 m cells, 16 x 16 grid


def _head():
  cfg = make_config("tiny")
  return CenterHead.from_config(cfg.model.head, cfg.data.class_names, PCR, VOX)


HEAD = _head()
BEV = jnp.asarray(np.random.default_rng(1).normal(size=(2, 16, 16, 8)), jnp.float32)
# Shared compiles.
_init = jax.jit(lambda k, x: HEAD.init(k, x, train=False))
_forward = jax.jit(lambda v, x: HEAD.apply(v, x, train=True, mutable=["batch_stats"])[0])


def _gt():
  gt = np.zeros((4, 9), np.float32)
  gt[0] = [1.3, 2.1, -1, 4, 1.8, 1.5, 0.3, 1.0, 0.5]
  gt[1] = [-3.1, -2.2, -0.8, 0.8, 0.7, 1.7, -1.0, 0, 0]
  gt[2] = [7.0, -9.0, -0.5, 2.0, 2.0, 1.0, 0.0, 0, 0]   # outside the grid: clamped to the border
  lab = np.array([0, 8, 3, -1], np.int32)
  return gt, lab, lab >= 0


def _naive_targets(gt, lab, mask, h, w, k):
  """Independent numpy version of OpenPCDet's assign_target_of_single_head."""
  hm = np.zeros((h, w, k))
  inds, regs = [], []
  for g, c, m in zip(gt, lab, mask):
    if not m:
      inds.append(0)
      regs.append(np.zeros(10))
      continue
    cx = min(max((g[0] - PCR[0]) / 0.8, 0), w - 0.5)
    cy = min(max((g[1] - PCR[1]) / 0.8, 0), h - 0.5)
    ix, iy = int(cx), int(cy)
    ww, hh = g[3] / 0.8, g[4] / 0.8
    o = 0.1
    roots = []
    for a, b, cc in ((1, hh + ww, ww * hh * (1 - o) / (1 + o)), (4, 2 * (hh + ww), (1 - o) * ww * hh),
                     (4 * o, -2 * o * (hh + ww), (o - 1) * ww * hh)):
      roots.append((b + np.sqrt(b * b - 4 * a * cc)) / 2)
    r = max(int(min(roots)), 2)
    sigma = (2 * r + 1) / 6
    for y in range(max(0, iy - r), min(h, iy + r + 1)):
      for x in range(max(0, ix - r), min(w, ix + r + 1)):
        hm[y, x, c] = max(hm[y, x, c], np.exp(-((x - ix) ** 2 + (y - iy) ** 2) / (2 * sigma ** 2)))
    inds.append(iy * w + ix)
    regs.append([cx - ix, cy - iy, g[2], *np.log(g[3:6]), np.cos(g[6]), np.sin(g[6]), g[7], g[8]])
  return hm, np.array(inds), np.array(regs)


def test_targets_vs_numpy_reference():
  head = _head()
  gt, lab, mask = _gt()
  hm, ind, reg, valid = jax.jit(lambda a, b, c: head.targets(a, b, c, (16, 16)))(gt, lab, mask)
  r_hm, r_ind, r_reg = _naive_targets(gt, lab, mask, 16, 16, head.num_classes)
  np.testing.assert_allclose(np.asarray(hm), r_hm, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(ind)[mask], r_ind[mask])
  np.testing.assert_allclose(np.asarray(reg)[mask], r_reg[mask], atol=1e-5)
  np.testing.assert_array_equal(np.asarray(valid), mask)
  assert np.asarray(hm)[..., 3].max() == 1.0   # the clamped out-of-grid box is still drawn


def test_raw_to_code_then_decode_recovers_gt():
  head = _head()
  gt, lab, mask = _gt()
  _, ind, reg, _ = head.targets(jnp.asarray(gt), jnp.asarray(lab), jnp.asarray(mask), (16, 16))
  boxes = np.asarray(jax.jit(lambda r, i: head.decode_boxes(raw_to_code(r, i, 16)))(reg, ind))
  np.testing.assert_allclose(boxes[:2], gt[:2], atol=1e-5)


def test_loss_hand_case():
  head = _head()
  gt, lab, mask = _gt()
  k = head.num_classes
  _, ind, reg, _ = head.targets(jnp.asarray(gt), jnp.asarray(lab), jnp.asarray(mask), (16, 16))
  delta = np.zeros(10, np.float32)
  delta[[0, 6, 9]] = [0.5, 1.0, -2.0]
  dense = np.zeros((1, 256, 10), np.float32)
  dense[0, np.asarray(ind)[mask]] = np.asarray(reg)[mask] + delta
  logits = np.random.default_rng(0).normal(size=(1, 16, 16, k)).astype(np.float32)
  out = HeadOutput(heatmap=jnp.asarray(logits), query_logits=jnp.zeros((1, 4, k)), query_boxes=jnp.zeros((1, 4, 10)),
                   query_iou=jnp.zeros((1, 4)), query_index=jnp.zeros((1, 4), jnp.int32),
                   query_label=jnp.zeros((1, 4), jnp.int32), query_score=jnp.zeros((1, 4)),
                   dense_boxes=jnp.asarray(dense.reshape(1, 16, 16, 10)))
  total, m = jax.jit(head.loss)(out, {"gt_boxes": gt[None], "gt_labels": lab[None], "gt_mask": mask[None]})
  cw = np.asarray(head.code_weights)
  np.testing.assert_allclose(float(m["loss_loc"]), 0.25 * np.sum(cw * np.abs(delta)) * 3 / (3 + 1e-4), rtol=1e-5)
  r_hm, _, _ = _naive_targets(gt, lab, mask, 16, 16, k)
  p = np.clip(1 / (1 + np.exp(-logits[0].astype(np.float64))), 1e-4, 1 - 1e-4)
  pos = r_hm == 1
  ref = -(np.log(p) * (1 - p) ** 2 * pos + np.log(1 - p) * p ** 2 * (1 - r_hm) ** 4 * ~pos).sum() / pos.sum()
  np.testing.assert_allclose(float(m["loss_hm"]), ref, rtol=1e-4)
  np.testing.assert_allclose(float(total), float(m["loss_hm"] + m["loss_loc"]), rtol=1e-6)


def test_unlabelled_frame_adds_no_loss():
  """(frame A, frame X with labelled=False and no boxes) has frame A's one-frame loss."""
  head = _head()
  gt, lab, mask = _gt()
  k = head.num_classes
  rng = np.random.default_rng(5)

  def out(b):
    return HeadOutput(heatmap=jnp.asarray(rng.normal(size=(b, 16, 16, k)), jnp.float32),
                      query_logits=jnp.zeros((b, 4, k)), query_boxes=jnp.zeros((b, 4, 10)),
                      query_iou=jnp.zeros((b, 4)), query_index=jnp.zeros((b, 4), jnp.int32),
                      query_label=jnp.zeros((b, 4), jnp.int32), query_score=jnp.zeros((b, 4)),
                      dense_boxes=jnp.asarray(rng.normal(size=(b, 16, 16, 10)), jnp.float32))
  a, x = out(1), out(1)
  both = jax.tree.map(lambda u, v: jnp.concatenate([u, v]), a, x)
  one = {"gt_boxes": gt[None], "gt_labels": lab[None], "gt_mask": mask[None]}
  two = {"gt_boxes": np.stack([gt, np.zeros_like(gt)]), "gt_labels": np.stack([lab, np.full(len(lab), -1, np.int32)]),
         "gt_mask": np.stack([mask, np.zeros_like(mask)]), "labelled": np.array([True, False])}
  ref_total, ref = jax.jit(head.loss)(a, one)
  total, m = jax.jit(head.loss)(both, two)
  for key in ("loss_hm", "loss_loc", "num_pos"):
    np.testing.assert_allclose(float(m[key]), float(ref[key]), rtol=1e-5, err_msg=key)
  np.testing.assert_allclose(float(total), float(ref_total), rtol=1e-5)
  two["labelled"] = np.array([True, True])
  assert float(jax.jit(head.loss)(both, two)[0]) > float(ref_total) + 1e-3


def test_forward_shapes_and_topk():
  cfg = make_config("tiny")
  cfg.model.head.type = "center"
  assert isinstance(build_head(cfg), CenterHead)
  head, bev = HEAD, BEV
  v = _init(jax.random.PRNGKey(0), bev)
  out = _forward(v, bev)
  q, k = head.max_detections, head.num_classes
  assert out.heatmap.shape == (2, 16, 16, k) and out.dense_boxes.shape == (2, 16, 16, 10)
  assert out.query_boxes.shape == (2, q, 10) and out.query_logits.shape == (2, q, k)
  # Bias init -2.19 of the heatmap output.
  np.testing.assert_allclose(np.asarray(v["params"]["hm_out"]["bias"]), -2.19)
  s = 1 / (1 + np.exp(-np.asarray(out.heatmap, np.float64))).reshape(2, -1)
  ref = -np.sort(-s, axis=1)[:, :q]
  np.testing.assert_allclose(np.asarray(out.query_score), ref, rtol=1e-5)
  idx, lab = np.asarray(out.query_index), np.asarray(out.query_label)
  flat_logits = np.asarray(out.heatmap).reshape(2, 256, k)
  np.testing.assert_allclose(np.asarray(out.query_logits), np.take_along_axis(flat_logits, idx[..., None], 1))
  np.testing.assert_allclose(np.asarray(out.query_score), s.reshape(2, 256, k)[np.arange(2)[:, None], idx, lab],
                             rtol=1e-5)


def test_decode_per_class_nms_and_threshold():
  head = _head()
  k = head.num_classes
  car = [0.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0, 0.0, 0.0]
  boxes = np.array([car, car, car, car], np.float32)
  boxes[1, 0] += 0.3                     # overlapping car: suppressed
  boxes[2, 3:6] = [0.8, 0.8, 1.7]        # a pedestrian inside the car: other class, kept
  boxes[3, 0] += 2.0                     # car below score threshold
  labels = np.array([0, 0, 8, 0], np.int32)
  scores = np.array([0.9, 0.8, 0.5, 0.05], np.float32)
  codes = np.asarray(head.encode_boxes(boxes))
  out = HeadOutput(heatmap=jnp.zeros((1, 16, 16, k)), query_logits=jnp.zeros((1, 4, k)),
                   query_boxes=jnp.asarray(codes[None]), query_iou=jnp.zeros((1, 4)),
                   query_index=jnp.zeros((1, 4), jnp.int32), query_label=jnp.asarray(labels[None]),
                   query_score=jnp.asarray(scores[None]))
  det = jax.jit(lambda o: head.decode(o, 5))(out)
  m = np.asarray(det.mask[0])
  assert m.tolist() == [True, True, False, False, False]
  np.testing.assert_allclose(np.asarray(det.scores[0, :2]), [0.9, 0.5])
  np.testing.assert_array_equal(np.asarray(det.labels[0, :2]), [0, 8])
  np.testing.assert_allclose(np.asarray(det.boxes[0, :2]), boxes[[0, 2]], atol=1e-4)


def test_tiny_center_head_overfits():
  # Sample 0 holds a car and a pedestrian; sample 1 has no GT.
  head, bev = HEAD, BEV
  gt, lab, mask = _gt()
  gt, lab, mask = gt[:2], lab[:2], mask[:2]
  gtb = np.stack([gt, np.zeros_like(gt)])
  labb = np.stack([lab, np.full_like(lab, -1)])
  batch = {"gt_boxes": jnp.asarray(gtb), "gt_labels": jnp.asarray(labb), "gt_mask": jnp.asarray(labb >= 0)}
  v = _init(jax.random.PRNGKey(0), bev)
  opt = optax.adam(1e-2)

  def loss_fn(p, s):
    out, upd = head.apply({"params": p, "batch_stats": s}, bev, train=True, mutable=["batch_stats"])
    return head.loss(out, batch)[0], upd["batch_stats"]

  @jax.jit
  def step(p, s, o):
    (l, s), g = jax.value_and_grad(loss_fn, has_aux=True)(p, s)
    u, o = opt.update(g, o, p)
    return optax.apply_updates(p, u), s, o, l

  params, stats, state = v["params"], v["batch_stats"], opt.init(v["params"])
  losses = []
  for _ in range(250):
    params, stats, state, l = step(params, stats, state)
    losses.append(float(l))
  assert np.isfinite(losses).all() and np.mean(losses[-10:]) < losses[0] / 10
  det = jax.jit(head.decode)(_forward({"params": params, "batch_stats": stats}, bev))
  for g, c in zip(gt, lab):
    sel = np.nonzero(np.asarray(det.mask[0]) & (np.asarray(det.labels[0]) == c))[0]
    best = sel[np.argmax(np.asarray(det.scores[0])[sel])]
    bx = np.asarray(det.boxes[0, best])
    assert np.linalg.norm(bx[:2] - g[:2]) < 0.3, (bx, g)
    np.testing.assert_allclose(bx[3:6], g[3:6], rtol=0.15)
