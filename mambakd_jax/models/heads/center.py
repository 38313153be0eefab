"""CenterHead (OpenPCDet CenterPoint head), channel-last, with a single task over all classes.

Simplification (documented): OpenPCDet's nuScenes config uses 6 task heads with class groups and
class-agnostic NMS per task; here one task head predicts all K classes and NMS is run per class
(boxes of different classes never suppress each other).

Layers: shared Conv3x3 (bias) + BN + ReLU; per output (hm K, center 2, center_z 1, dim 3,
rot 2 as (cos, sin), vel 2): Conv3x3 + BN + ReLU, Conv3x3 (bias). hm bias -2.19, other convs
kaiming-normal with zero bias. BN eps 1e-5, PyTorch momentum 0.1.

`HeadOutput` fields: `heatmap` the dense class logits; Q = max_detections proposals = top-Q
(cell, class) of sigmoid(heatmap); `query_logits` the heatmap logits of all classes at those cells;
`query_boxes` the regression at those cells converted to the shared 10-d TransFusion code of
`targets.py` (cx = ix + x offset, height = z + 0.5 dz, log dims, sin, cos, vx, vy); `query_iou`
zeros; `dense_boxes` the raw per-cell maps in CenterHead order
(x offset, y offset, z, log dx, log dy, log dz, cos, sin, vx, vy).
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

_HEADS = (("center", 2), ("center_z", 1), ("dim", 3), ("rot", 2), ("vel", 2))


def _bn(train: bool, name: str) -> nn.BatchNorm:
  return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name=name)


class CenterHead(nn.Module):
  """CenterPoint head. `__call__(bev (B, H, W, C), train) -> HeadOutput`; `loss`, `decode` methods."""

  num_classes: int
  point_cloud_range: Sequence[float]
  voxel_size: Sequence[float]
  shared_conv_channel: int = 64
  num_hm_conv: int = 2
  feature_map_stride: float = 2.0
  gaussian_overlap: float = 0.1
  min_radius: int = 2
  code_weights: Tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2, 1.0, 1.0)
  loss_weights: Tuple[Tuple[str, float], ...] = (("cls", 1.0), ("loc", 0.25))
  score_thresh: float = 0.1
  post_center_range: Tuple[float, ...] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
  nms_thresh: float = 0.2
  max_detections: int = 200

  @classmethod
  def from_config(cls, head_cfg: Any, class_names: Sequence[str], point_cloud_range: Sequence[float],
                  voxel_size: Sequence[float]) -> "CenterHead":
    """Builds the head from `config.model.head` and the data geometry."""
    h = head_cfg
    return cls(
        num_classes=len(class_names), point_cloud_range=tuple(float(v) for v in point_cloud_range),
        voxel_size=tuple(float(v) for v in voxel_size), shared_conv_channel=int(h.shared_conv_channel),
        feature_map_stride=float(h.feature_map_stride), gaussian_overlap=float(h.gaussian_overlap),
        min_radius=int(h.min_radius), code_weights=tuple(float(v) for v in h.center_code_weights),
        loss_weights=tuple((str(k), float(v)) for k, v in dict(h.center_loss_weights).items()),
        score_thresh=float(h.center_score_thresh),
        post_center_range=tuple(float(v) for v in h.post_center_range),
        nms_thresh=float(h.nms_thresh), max_detections=int(h.max_detections))

  @nn.compact
  def __call__(self, bev: jax.Array, train: bool) -> HeadOutput:
    """bev (B, H, W, C_in) -> HeadOutput with Q = max_detections."""
    if bev.ndim != 4:
      raise ValueError(f"CenterHead expects bev (B, H, W, C), got shape {bev.shape}")
    b, h, w, _ = bev.shape
    tg.check_grid((h, w), self.point_cloud_range, self.voxel_size, self.feature_map_stride, "CenterHead")
    k_cls, c, q_num = self.num_classes, self.shared_conv_channel, self.max_detections
    if q_num > h * w * k_cls:
      raise ValueError(f"max_detections={q_num} exceeds H*W*K={h * w * k_cls}")
    p = ((1, 1), (1, 1))
    kinit = nn.initializers.kaiming_normal()
    x = nn.Conv(c, (3, 3), padding=p, kernel_init=kinit, name="shared_conv")(bev)
    x = nn.relu(_bn(train, "shared_bn")(x))
    outs = {}
    for name, ch in (("hm", k_cls),) + _HEADS:
      y = x
      for i in range(self.num_hm_conv - 1):
        y = nn.Conv(c, (3, 3), padding=p, kernel_init=kinit, name=f"{name}_conv{i}")(y)
        y = nn.relu(_bn(train, f"{name}_bn{i}")(y))
      binit = nn.initializers.constant(common.HEATMAP_PRIOR_BIAS) if name == "hm" else nn.initializers.zeros
      outs[name] = nn.Conv(ch, (3, 3), padding=p, kernel_init=kinit, bias_init=binit, name=f"{name}_out")(y)
    heatmap = outs["hm"]
    dense = jnp.concatenate([outs[n] for n, _ in _HEADS], -1)  # (B, H, W, 10) raw CenterHead code

    flat = jax.nn.sigmoid(heatmap).reshape(b, h * w * k_cls)
    q_score, top = jax.lax.top_k(jax.lax.stop_gradient(flat), q_num)
    q_index = (top // k_cls).astype(jnp.int32)
    q_label = (top % k_cls).astype(jnp.int32)
    q_logits = jnp.take_along_axis(heatmap.reshape(b, h * w, k_cls), q_index[..., None], axis=1)
    q_raw = jnp.take_along_axis(dense.reshape(b, h * w, 10), q_index[..., None], axis=1)
    q_boxes = raw_to_code(q_raw, q_index, w)
    return HeadOutput(heatmap=heatmap, query_logits=q_logits, query_boxes=q_boxes,
                      query_iou=jnp.zeros((b, q_num), heatmap.dtype), query_index=q_index,
                      query_label=q_label, query_score=q_score, dense_boxes=dense)

  def encode_boxes(self, boxes: jax.Array) -> jax.Array:
    """Metric (..., 9) -> shared 10-d codes (..., 10)."""
    return tg.encode_boxes(boxes, self.point_cloud_range, self.voxel_size, self.feature_map_stride)

  def decode_boxes(self, codes: jax.Array) -> jax.Array:
    """Shared 10-d codes (..., 10) -> metric (..., 9)."""
    return tg.decode_boxes(codes, self.point_cloud_range, self.voxel_size, self.feature_map_stride)

  def targets(self, gt_boxes: jax.Array, gt_labels: jax.Array, gt_mask: jax.Array,
              grid_hw: Tuple[int, int]) -> Tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Single sample -> heatmap (H, W, K), flat cell index (M,), raw regression target (M, 10), mask (M,).

    Centres are clamped to [0, W - 0.5] x [0, H - 0.5] (OpenPCDet), so every valid GT is drawn.
    """
    h, w = grid_hw
    valid = tg.valid_gt(gt_boxes, gt_labels, gt_mask)
    c, dxc, dyc = tg.gt_grid_centres(gt_boxes, self.point_cloud_range, self.voxel_size, self.feature_map_stride)
    c = jnp.stack([jnp.clip(c[:, 0], 0.0, w - 0.5), jnp.clip(c[:, 1], 0.0, h - 0.5)], -1)
    ci = jnp.floor(c).astype(jnp.int32)
    radius = tg.heatmap_radius(dxc, dyc, self.gaussian_overlap, self.min_radius)
    hm = tg.draw_heatmap(ci, radius, gt_labels, valid, (h, w), self.num_classes)
    ind = ci[:, 1] * w + ci[:, 0]
    yaw = gt_boxes[:, 6]
    reg = jnp.concatenate([c - ci.astype(c.dtype), gt_boxes[:, 2:3], jnp.log(jnp.maximum(gt_boxes[:, 3:6], 1e-6)),
                           jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None], gt_boxes[:, 7:9]], -1)
    reg = jnp.where(valid[:, None], reg, 0.0)
    return hm, jnp.where(valid, ind, 0).astype(jnp.int32), reg, valid

  def loss(self, head_out: HeadOutput, batch: Mapping[str, jax.Array]) -> Tuple[jax.Array, Dict[str, jax.Array]]:
    """Total loss and its terms: loss_hm (CornerNet focal / #peaks), loss_loc (masked L1 at GT centres,
    per-channel mean over objects, x code_weights, summed, x loc weight). A frame with
    `batch["labelled"]` False has no GT boxes and no term (`common.frame_weights`)."""
    if head_out.dense_boxes is None:
      raise ValueError("CenterHead.loss needs head_out.dense_boxes (the dense regression maps)")
    gt_boxes = jnp.asarray(batch["gt_boxes"], jnp.float32)
    gt_labels = jnp.asarray(batch["gt_labels"], jnp.int32)
    gt_mask = jnp.asarray(batch["gt_mask"], bool)
    lw = dict(self.loss_weights)
    b, h, w, _ = head_out.heatmap.shape
    hm_t, ind, reg_t, valid = jax.vmap(lambda gb, gl, gm: self.targets(gb, gl, gm, (h, w)))(
        gt_boxes, gt_labels, gt_mask)
    hm_l = common.gaussian_focal_loss(head_out.heatmap.astype(jnp.float32), hm_t)
    hm_l = hm_l * common.frame_weights(batch, b)[:, None, None, None]
    n_peaks = jnp.maximum(jnp.sum((hm_t >= 1.0).astype(jnp.float32)), 1.0)
    loss_hm = jnp.sum(hm_l) / n_peaks
    dense = head_out.dense_boxes.astype(jnp.float32).reshape(b, h * w, 10)
    pred = jnp.take_along_axis(dense, ind[..., None], axis=1)  # (B, M, 10)
    vf = valid.astype(jnp.float32)[..., None]
    l1 = jnp.abs(pred - reg_t) * vf
    l1 = jnp.where(jnp.isfinite(reg_t), l1, 0.0)
    per_ch = jnp.sum(l1, axis=(0, 1)) / (jnp.sum(vf) + 1e-4)
    loss_loc = jnp.sum(per_ch * jnp.asarray(self.code_weights, jnp.float32))
    terms = {"loss_hm": lw.get("cls", 1.0) * loss_hm, "loss_loc": lw.get("loc", 0.25) * loss_loc}
    metrics = dict(terms)
    metrics["num_pos"] = jnp.sum(vf)
    return terms["loss_hm"] + terms["loss_loc"], metrics

  def decode(self, head_out: HeadOutput, max_detections: Optional[int] = None) -> Detections:
    """Top-Q cells -> boxes; score > score_thresh, centre in range, per-class rotated NMS (nms_thresh)."""
    k_out = int(max_detections or self.max_detections)
    boxes = self.decode_boxes(head_out.query_boxes.astype(jnp.float32))
    scores = head_out.query_score.astype(jnp.float32)
    labels = head_out.query_label
    mask = (scores > self.score_thresh) & common.in_range_mask(boxes, self.post_center_range)
    n = scores.shape[1]

    def one(bx, s, lab, m):
      keep = common.classwise_nms_keep(bx, s, lab, m, self.nms_thresh, n)
      return common.select_topk(bx, s, lab, keep, k_out)

    return jax.vmap(one)(boxes, scores, labels, mask)


def raw_to_code(raw: jax.Array, cell_index: jax.Array, width: int) -> jax.Array:
  """CenterHead raw code (..., 10) at flat cells (...,) -> shared 10-d TransFusion code (..., 10)."""
  ix = (cell_index % width).astype(raw.dtype)
  iy = (cell_index // width).astype(raw.dtype)
  cx = ix + raw[..., 0]
  cy = iy + raw[..., 1]
  dz = jnp.exp(jnp.clip(raw[..., 5], -10.0, 10.0))
  hgt = raw[..., 2] + 0.5 * dz
  return jnp.concatenate([cx[..., None], cy[..., None], hgt[..., None], raw[..., 3:6],
                          raw[..., 7:8], raw[..., 6:7], raw[..., 8:10]], -1)


def encode_boxes(boxes: jax.Array, point_cloud_range, voxel_size, stride: float = 2.0) -> jax.Array:
  """Shared 10-d code (same as TransFusion's): metric (..., 9) -> (..., 10)."""
  return tg.encode_boxes(boxes, point_cloud_range, voxel_size, stride)


def decode_boxes(codes: jax.Array, point_cloud_range, voxel_size, stride: float = 2.0) -> jax.Array:
  """Shared 10-d code -> metric (..., 9)."""
  return tg.decode_boxes(codes, point_cloud_range, voxel_size, stride)


def loss(head: CenterHead, head_out: HeadOutput, batch) -> Tuple[jax.Array, Dict[str, jax.Array]]:
  """Function form of `CenterHead.loss`."""
  return head.loss(head_out, batch)


def decode(head: CenterHead, head_out: HeadOutput, max_detections: Optional[int] = None) -> Detections:
  """Function form of `CenterHead.decode`."""
  return head.decode(head_out, max_detections)
