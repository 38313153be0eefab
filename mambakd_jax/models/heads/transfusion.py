"""TransFusion-L head (OpenPCDet / DSVT / LION variant), channel-last, static shapes.

Forward: shared 3x3 conv -> dense class heatmap -> top-Q proposals after 3x3 local-max
suppression (classes in `no_suppress_classes` are not suppressed; the 1-cell border is never a
peak) -> one post-norm transformer decoder layer (self-attention over a single token per query, as
DSVT's variant; cross-attention on a local (2R+1)^2 BEV window) -> separate 2-layer heads
(center, height, dim, rot, vel, class logits, iou).

Deviations from the PyTorch file, on purpose:
- the local cross-attention window masks cells outside the grid in x and y (the original only
  masks flat indices outside [0, H*W), so windows wrap around rows);
- key/value projections are applied once on the full grid and then gathered (mathematically the
  same attention, much less memory);
- the IoU cost / IoU loss use the true 3D IoU with z = box centre (the original evaluates both
  boxes at their encoded "height" z + dz/2);
- the dense heatmap's last conv starts with bias `common.HEATMAP_PRIOR_BIAS` = -2.19 (sigmoid 0.1, the
  focal-loss prior of CenterPoint's heatmap head); OpenPCDet leaves PyTorch's default there, so every
  cell starts near p = 0.5 and the first ~40 demo steps only learn that almost every cell is background
  (the initial heatmap loss is ~10^3 instead of ~10).

Box code: see `targets.py` (cx, cy in feature-grid units, height = z + 0.5 dz, log dims, sin, cos,
vx, vy). Labels are 0-based.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mambakd_jax.models.heads import common
from mambakd_jax.models.heads import targets as tg
from mambakd_jax.models.heads.common import Detections
from mambakd_jax.models.outputs import HeadOutput
from mambakd_jax.ops import assign
from mambakd_jax.ops import boxes as box_ops

_xavier = nn.initializers.xavier_uniform()
# PyTorch's default Linear/Conv init (kaiming_uniform, a=sqrt(5)) == uniform(+-1/sqrt(fan_in)).
_torch_default = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
_HEADS = (("center", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2))


def _bn(train: bool, name: str) -> nn.BatchNorm:
  # PyTorch momentum 0.1 == flax 0.9, eps 1e-5.
  return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name=name)


class PositionEmbeddingLearned(nn.Module):
  """(..., 2) positions -> (..., C): Dense, BN, ReLU, Dense (Conv1d k1 in the original)."""

  features: int

  @nn.compact
  def __call__(self, pos: jax.Array, train: bool) -> jax.Array:
    x = nn.Dense(self.features, kernel_init=_xavier, name="fc1")(pos)
    x = nn.relu(_bn(train, "bn")(x))
    return nn.Dense(self.features, kernel_init=_xavier, name="fc2")(x)


def _split_heads(x: jax.Array, n: int) -> jax.Array:
  return x.reshape(x.shape[:-1] + (n, x.shape[-1] // n))


class LocalDecoderLayer(nn.Module):
  """Post-norm decoder layer: self-attn (1 token/query) -> LN -> local cross-attn -> LN -> FFN -> LN."""

  hidden: int
  num_heads: int
  ffn: int

  @nn.compact
  def __call__(self, query: jax.Array, query_pos: jax.Array, key_grid: jax.Array, key_pos_grid: jax.Array,
               win_index: jax.Array, win_mask: jax.Array) -> jax.Array:
    """query, query_pos (B, Q, C); key_grid, key_pos_grid (B, HW, C); win_index/win_mask (B, Q, L).

    Returns updated queries (B, Q, C).
    """
    c, nh = self.hidden, self.num_heads
    if c % nh:
      raise ValueError(f"hidden_channel {c} must be divisible by num_heads {nh}")
    dense = lambda name: nn.Dense(c, kernel_init=_xavier, name=name)
    # Self-attention: every query is its own sequence of length 1, so softmax == 1 and the output
    # is out(v(query + pos)); the q/k projections exist (as in the original) but cannot matter.
    x = query + query_pos
    sa_q, sa_k = dense("self_q"), dense("self_k")
    logits = jnp.sum(_split_heads(sa_q(x), nh) * _split_heads(sa_k(x), nh), -1)  # (B, Q, nh)
    w = jax.nn.softmax(logits[..., None], axis=-1)  # one key -> all ones
    sa = dense("self_out")((w * _split_heads(dense("self_v")(x), nh)).reshape(x.shape))
    query = nn.LayerNorm(epsilon=1e-5, name="norm1")(query + sa)
    # Local cross-attention; position embedding added to q, k and v.
    q = _split_heads(dense("cross_q")(query + query_pos), nh)  # (B, Q, nh, D)
    kv_in = key_grid + key_pos_grid
    k_full = dense("cross_k")(kv_in)
    v_full = dense("cross_v")(kv_in)
    gather = jax.vmap(lambda f, i: f[i])
    k = _split_heads(gather(k_full, win_index), nh)  # (B, Q, L, nh, D)
    v = _split_heads(gather(v_full, win_index), nh)
    att = jnp.einsum("bqhd,bqlhd->bqhl", q, k) / jnp.sqrt(float(c // nh))
    att = jnp.where(win_mask[:, :, None, :], att, -1e9)
    att = jax.nn.softmax(att, axis=-1)
    ca = jnp.einsum("bqhl,bqlhd->bqhd", att, v).reshape(query.shape)
    ca = dense("cross_out")(ca)
    query = nn.LayerNorm(epsilon=1e-5, name="norm2")(query + ca)
    f = nn.Dense(self.ffn, kernel_init=_xavier, name="ffn1")(query)
    f = nn.Dense(c, kernel_init=_xavier, name="ffn2")(nn.relu(f))
    return nn.LayerNorm(epsilon=1e-5, name="norm3")(query + f)


class TransFusionHead(nn.Module):
  """TransFusion-L head. `__call__(bev (B, H, W, C), train) -> HeadOutput`; `loss`, `decode` methods."""

  num_classes: int
  point_cloud_range: Sequence[float]
  voxel_size: Sequence[float]
  num_proposals: int = 200
  hidden_channel: int = 128
  num_heads: int = 8
  ffn_channel: int = 256
  head_conv: int = 64
  feature_map_stride: float = 2.0
  query_radius: int = 20
  nms_kernel_size: int = 3
  no_suppress_classes: Tuple[int, ...] = ()
  gaussian_overlap: float = 0.1
  min_radius: int = 2
  code_weights: Tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
  loss_weights: Tuple[Tuple[str, float], ...] = (("cls", 1.0), ("bbox", 0.25), ("hm", 1.0), ("iou", 0.5))
  hungarian_costs: Tuple[Tuple[str, float], ...] = (("cls", 0.15), ("reg", 0.25), ("iou", 0.25))
  score_thresh: float = 0.0
  post_center_range: Tuple[float, ...] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
  iou_rectifier: float = 0.5
  nms_classes: Tuple[int, ...] = ()
  class_nms_thresh: float = 0.175
  max_detections: int = 200

  @classmethod
  def from_config(cls, head_cfg: Any, class_names: Sequence[str], point_cloud_range: Sequence[float],
                  voxel_size: Sequence[float]) -> "TransFusionHead":
    """Builds the head from `config.model.head` and the data geometry."""
    h = head_cfg
    return cls(
        num_classes=len(class_names), point_cloud_range=tuple(float(v) for v in point_cloud_range),
        voxel_size=tuple(float(v) for v in voxel_size), num_proposals=int(h.num_proposals),
        hidden_channel=int(h.hidden_channel), num_heads=int(h.num_heads), ffn_channel=int(h.ffn_channel),
        head_conv=int(h.shared_conv_channel), feature_map_stride=float(h.feature_map_stride),
        query_radius=int(h.query_radius), nms_kernel_size=int(h.nms_kernel_size),
        no_suppress_classes=common.class_indices(class_names, h.no_suppress_class_names),
        gaussian_overlap=float(h.gaussian_overlap), min_radius=int(h.min_radius),
        code_weights=tuple(float(v) for v in h.code_weights),
        loss_weights=tuple((str(k), float(v)) for k, v in dict(h.loss_weights).items()),
        hungarian_costs=tuple((str(k), float(v)) for k, v in dict(h.hungarian_costs).items()),
        score_thresh=float(h.score_thresh), post_center_range=tuple(float(v) for v in h.post_center_range),
        iou_rectifier=float(h.iou_rectifier),
        nms_classes=common.class_indices(class_names, h.nms_class_names),
        class_nms_thresh=float(h.class_nms_thresh), max_detections=int(h.max_detections))

  # ------------------------------------------------------------------ forward
  @nn.compact
  def __call__(self, bev: jax.Array, train: bool) -> HeadOutput:
    """bev (B, H, W, C_in) -> HeadOutput with Q = num_proposals."""
    if bev.ndim != 4:
      raise ValueError(f"TransFusionHead expects bev (B, H, W, C), got shape {bev.shape}")
    b, h, w, _ = bev.shape
    tg.check_grid((h, w), self.point_cloud_range, self.voxel_size, self.feature_map_stride, "TransFusionHead")
    k_cls, q_num, c = self.num_classes, self.num_proposals, self.hidden_channel
    if q_num > h * w * k_cls:
      raise ValueError(f"num_proposals={q_num} exceeds H*W*K={h * w * k_cls}")
    kinit = nn.initializers.kaiming_normal()
    feat = nn.Conv(c, (3, 3), padding=((1, 1), (1, 1)), kernel_init=kinit, name="shared_conv")(bev)
    y = nn.Conv(c, (3, 3), padding=((1, 1), (1, 1)), kernel_init=kinit, name="hm_conv1")(feat)
    y = nn.relu(_bn(train, "hm_bn")(y))
    heatmap = nn.Conv(k_cls, (3, 3), padding=((1, 1), (1, 1)), kernel_init=kinit,
                      bias_init=nn.initializers.constant(common.HEATMAP_PRIOR_BIAS), name="hm_conv2")(y)

    # Query initialisation: local maxima of the (detached) sigmoid heatmap, top-Q over cells x classes.
    hm = jax.nn.sigmoid(jax.lax.stop_gradient(heatmap))
    pad = self.nms_kernel_size // 2
    if self.nms_kernel_size > 1 and h > 2 * pad and w > 2 * pad:
      lm = nn.max_pool(hm, (self.nms_kernel_size,) * 2, strides=(1, 1), padding="VALID")
      local_max = jnp.zeros_like(hm).at[:, pad:h - pad, pad:w - pad, :].set(lm)
    else:
      local_max = hm
    if self.no_suppress_classes:
      cls_ids = jnp.asarray(self.no_suppress_classes, jnp.int32)
      local_max = local_max.at[..., cls_ids].set(hm[..., cls_ids])
    hm_peak = hm * (hm == local_max)
    flat = hm_peak.reshape(b, h * w * k_cls)
    _, top = jax.lax.top_k(flat, q_num)  # (B, Q), index = cell * K + class
    q_index = (top // k_cls).astype(jnp.int32)
    q_label = (top % k_cls).astype(jnp.int32)
    q_score = jnp.take_along_axis(flat, top, axis=1)

    feat_flat = feat.reshape(b, h * w, c)
    q_feat = jnp.take_along_axis(feat_flat, q_index[..., None], axis=1)
    q_feat = q_feat + nn.Dense(c, kernel_init=_torch_default, name="class_encoding")(
        jax.nn.one_hot(q_label, k_cls, dtype=feat.dtype))
    qx = (q_index % w).astype(jnp.float32)
    qy = (q_index // w).astype(jnp.float32)
    q_pos = jnp.stack([qx + 0.5, qy + 0.5], -1)  # (B, Q, 2) (x, y) in grid units
    gy, gx = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    grid_pos = jnp.stack([gx + 0.5, gy + 0.5], -1).reshape(1, h * w, 2)

    # Local window of each query.
    r = self.query_radius
    off = jnp.arange(-r, r + 1)
    oy, ox = jnp.meshgrid(off, off, indexing="ij")
    wx = (q_index % w)[..., None] + ox.reshape(-1)  # (B, Q, L)
    wy = (q_index // w)[..., None] + oy.reshape(-1)
    win_mask = (wx >= 0) & (wx < w) & (wy >= 0) & (wy < h)
    win_index = jnp.where(win_mask, wy * w + wx, 0).astype(jnp.int32)

    qpe = PositionEmbeddingLearned(c, name="query_pos")(q_pos, train)
    kpe = PositionEmbeddingLearned(c, name="key_pos")(grid_pos, train)
    kpe = jnp.broadcast_to(kpe, (b, h * w, c))
    q_feat = LocalDecoderLayer(c, self.num_heads, self.ffn_channel, name="decoder")(
        q_feat, qpe, feat_flat, kpe, win_index, win_mask)

    outs = {}
    for name, ch in _HEADS + (("heatmap", k_cls), ("iou", 1)):
      z = nn.Dense(self.head_conv, kernel_init=_torch_default, name=f"{name}_fc1")(q_feat)
      z = nn.relu(_bn(train, f"{name}_bn")(z))
      binit = nn.initializers.constant(common.HEATMAP_PRIOR_BIAS) if name == "heatmap" else nn.initializers.zeros
      outs[name] = nn.Dense(ch, kernel_init=_torch_default, bias_init=binit, name=f"{name}_fc2")(z)
    center = outs["center"] + q_pos
    boxes = jnp.concatenate([center, outs["height"], outs["dim"], outs["rot"], outs["vel"]], -1)
    return HeadOutput(heatmap=heatmap, query_logits=outs["heatmap"], query_boxes=boxes,
                      query_iou=outs["iou"][..., 0], query_index=q_index, query_label=q_label,
                      query_score=q_score)

  # ------------------------------------------------------------------ codes
  def encode_boxes(self, boxes: jax.Array) -> jax.Array:
    """Metric (..., 9) -> codes (..., 10)."""
    return tg.encode_boxes(boxes, self.point_cloud_range, self.voxel_size, self.feature_map_stride)

  def decode_boxes(self, codes: jax.Array) -> jax.Array:
    """Codes (..., 10) -> metric (..., 9)."""
    return tg.decode_boxes(codes, self.point_cloud_range, self.voxel_size, self.feature_map_stride)

  # ------------------------------------------------------------------ targets / loss
  def heatmap_targets(self, gt_boxes: jax.Array, gt_labels: jax.Array, gt_mask: jax.Array,
                      grid_hw: Tuple[int, int]) -> jax.Array:
    """Single sample: (H, W, K) Gaussian heatmap target (GT centres outside the grid draw nothing)."""
    h, w = grid_hw
    valid = tg.valid_gt(gt_boxes, gt_labels, gt_mask)
    c, dxc, dyc = tg.gt_grid_centres(gt_boxes, self.point_cloud_range, self.voxel_size, self.feature_map_stride)
    radius = tg.heatmap_radius(dxc, dyc, self.gaussian_overlap, self.min_radius)
    ci = jnp.floor(c).astype(jnp.int32)
    inside = (c[:, 0] >= 0) & (c[:, 1] >= 0) & (ci[:, 0] < w) & (ci[:, 1] < h)
    return tg.draw_heatmap(ci, radius, gt_labels, valid & inside, (h, w), self.num_classes)

  def assign_targets(self, query_logits: jax.Array, query_boxes: jax.Array, gt_boxes: jax.Array,
                     gt_labels: jax.Array, gt_mask: jax.Array) -> jax.Array:
    """Single sample Hungarian matching -> (Q,) int32 GT index per proposal (-1 = background).

    cost = w_cls * focal_cost(logit at GT class) + w_reg * L1(xy / pc range) + w_iou * (-IoU3D).
    """
    wc = dict(self.hungarian_costs)
    valid = tg.valid_gt(gt_boxes, gt_labels, gt_mask)
    logits = jax.lax.stop_gradient(query_logits)
    pred = self.decode_boxes(jax.lax.stop_gradient(query_boxes))
    lab = jnp.clip(gt_labels, 0, self.num_classes - 1)
    cls_cost = common.focal_cost(logits)[:, lab]  # (Q, M)
    pcr = jnp.asarray(self.point_cloud_range, jnp.float32)
    size = pcr[3:5] - pcr[0:2]
    pn = (pred[:, :2] - pcr[:2]) / size
    gn = (gt_boxes[:, :2] - pcr[:2]) / size
    reg_cost = jnp.sum(jnp.abs(pn[:, None, :] - gn[None, :, :]), -1)
    gt_safe = jnp.where(valid[:, None], gt_boxes[:, :7], jnp.array([0, 0, 0, 1, 1, 1, 0], jnp.float32))
    iou = box_ops.iou3d(pred[:, :7], gt_safe)
    cost = wc.get("cls", 0.15) * cls_cost + wc.get("reg", 0.25) * reg_cost - wc.get("iou", 0.25) * iou
    return assign.hungarian_assign(cost, None, valid)

  def loss(self, head_out: HeadOutput, batch: Mapping[str, jax.Array]) -> Tuple[jax.Array, Dict[str, jax.Array]]:
    """Total loss and a dict of every (weighted) term; jittable.

    A frame with `batch["labelled"]` False has no GT boxes and no term (`common.frame_weights`).
    Terms: loss_hm (Gaussian focal / #peaks), loss_cls (sigmoid focal / #pos), loss_bbox (L1 on codes
    x code_weights / #pos), loss_iou (L1 of iou pred vs 2 IoU3D - 1 over positives with IoU > 0).
    """
    gt_boxes = jnp.asarray(batch["gt_boxes"], jnp.float32)
    gt_labels = jnp.asarray(batch["gt_labels"], jnp.int32)
    gt_mask = jnp.asarray(batch["gt_mask"], bool)
    lw = dict(self.loss_weights)
    b, h, w, k_cls = head_out.heatmap.shape
    # Dense heatmap.
    hm_t = jax.vmap(lambda gb, gl, gm: self.heatmap_targets(gb, gl, gm, (h, w)))(gt_boxes, gt_labels, gt_mask)
    fw = common.frame_weights(batch, b)
    hm_l = common.gaussian_focal_loss(head_out.heatmap.astype(jnp.float32), hm_t) * fw[:, None, None, None]
    n_peaks = jnp.maximum(jnp.sum((hm_t >= 1.0).astype(jnp.float32)), 1.0)
    loss_hm = jnp.sum(hm_l) / n_peaks
    # Matching.
    logits = head_out.query_logits.astype(jnp.float32)
    codes = head_out.query_boxes.astype(jnp.float32)
    idx = jax.vmap(self.assign_targets)(logits, codes, gt_boxes, gt_labels, gt_mask)  # (B, Q)
    pos = idx >= 0
    safe = jnp.maximum(idx, 0)
    m_boxes = jnp.take_along_axis(gt_boxes, safe[..., None], axis=1)  # (B, Q, 9)
    m_labels = jnp.take_along_axis(gt_labels, safe, axis=1)
    posf = pos.astype(jnp.float32)
    n_pos = jnp.maximum(jnp.sum(posf), 1.0)
    cls_t = jax.nn.one_hot(jnp.where(pos, m_labels, -1), k_cls, dtype=jnp.float32)
    loss_cls = jnp.sum(common.sigmoid_focal_loss(logits, cls_t) * fw[:, None, None]) / n_pos
    tgt = self.encode_boxes(m_boxes)
    cw = jnp.asarray(self.code_weights, jnp.float32)
    loss_bbox = jnp.sum(jnp.abs(codes - tgt) * cw * posf[..., None]) / n_pos
    pred = self.decode_boxes(jax.lax.stop_gradient(codes))
    iou = box_ops.aligned_iou3d(pred.reshape(-1, 9)[:, :7], m_boxes.reshape(-1, 9)[:, :7]).reshape(b, -1)
    iou_ok = pos & (iou > 0)
    loss_iou = (jnp.sum(jnp.abs(head_out.query_iou.astype(jnp.float32) - (2 * iou - 1)) * iou_ok)
                / jnp.maximum(jnp.sum(iou_ok.astype(jnp.float32)), 1.0))
    terms = {"loss_hm": lw.get("hm", 1.0) * loss_hm, "loss_cls": lw.get("cls", 1.0) * loss_cls,
             "loss_bbox": lw.get("bbox", 0.25) * loss_bbox, "loss_iou": lw.get("iou", 0.5) * loss_iou}
    total = sum(terms.values())
    metrics = dict(terms)
    metrics["num_pos"] = jnp.sum(posf)
    metrics["matched_iou"] = jnp.sum(iou * posf) / n_pos
    return total, metrics

  # ------------------------------------------------------------------ decode
  def decode(self, head_out: HeadOutput, max_detections: Optional[int] = None) -> Detections:
    """Post-processing: score = sigmoid(logit[label]) * peak score, IoU-rectified, range filter,
    per-class rotated NMS for `nms_classes` only, top-`max_detections` by score."""
    k_out = int(max_detections or self.max_detections)
    logits = head_out.query_logits.astype(jnp.float32)
    k_cls = logits.shape[-1]
    onehot = jax.nn.one_hot(head_out.query_label, k_cls, dtype=jnp.float32)
    sc = jax.nn.sigmoid(logits) * head_out.query_score[..., None] * onehot
    labels = jnp.argmax(sc, -1).astype(jnp.int32)
    scores = jnp.max(sc, -1)
    iou = jnp.clip((head_out.query_iou.astype(jnp.float32) + 1.0) / 2.0, 0.0, 1.0)
    a = self.iou_rectifier
    scores = jnp.power(scores, 1.0 - a) * jnp.power(iou, a)
    boxes = self.decode_boxes(head_out.query_boxes.astype(jnp.float32))
    mask = (scores > self.score_thresh) & common.in_range_mask(boxes, self.post_center_range)

    def one(bx, s, lab, m):
      keep = common.class_nms_keep(bx, s, lab, m, self.nms_classes, self.class_nms_thresh)
      return common.select_topk(bx, s, lab, keep, k_out)

    return jax.vmap(one)(boxes, scores, labels, mask)


def encode_boxes(boxes: jax.Array, point_cloud_range, voxel_size, stride: float = 2.0) -> jax.Array:
  """Module-level alias of the TransFusion code: metric (..., 9) -> (..., 10)."""
  return tg.encode_boxes(boxes, point_cloud_range, voxel_size, stride)


def decode_boxes(codes: jax.Array, point_cloud_range, voxel_size, stride: float = 2.0) -> jax.Array:
  """Module-level alias: codes (..., 10) -> metric (..., 9)."""
  return tg.decode_boxes(codes, point_cloud_range, voxel_size, stride)


def loss(head: TransFusionHead, head_out: HeadOutput, batch) -> Tuple[jax.Array, Dict[str, jax.Array]]:
  """Function form of `TransFusionHead.loss`."""
  return head.loss(head_out, batch)


def decode(head: TransFusionHead, head_out: HeadOutput, max_detections: Optional[int] = None) -> Detections:
  """Function form of `TransFusionHead.decode`."""
  return head.decode(head_out, max_detections)
