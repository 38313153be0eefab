"""Shared pieces of the detection heads: the Detections type, focal losses, and post-processing."""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from flax import struct

from mambakd_jax.ops import boxes as box_ops


@struct.dataclass
class Detections:
  """Decoded detections, fixed size K per sample.

  boxes: (B, K, 9) (x, y, z_centre, dx, dy, dz, yaw, vx, vy). scores: (B, K).
  labels: (B, K) int32, 0-based class index (-1 where masked). mask: (B, K) bool.
  Valid rows come first, in descending score order.
  """

  boxes: jax.Array
  scores: jax.Array
  labels: jax.Array
  mask: jax.Array


def clamp_sigmoid(x: jax.Array, eps: float = 1e-4) -> jax.Array:
  """sigmoid(x) clamped to [eps, 1 - eps] (OpenPCDet `_sigmoid`)."""
  return jnp.clip(jax.nn.sigmoid(x), eps, 1.0 - eps)


HEATMAP_PRIOR_BIAS = -2.19   # log(0.1 / 0.9): every heatmap logit starts at class probability 0.1


def frame_weights(batch, b: int) -> jax.Array:
  """(B,) float32: 1 for a frame whose labels are known, 0 for one marked `labelled=False` (its
  negatives are unknown, so it adds nothing to the detection loss). Every frame without the key."""
  if "labelled" not in batch:
    return jnp.ones((b,), jnp.float32)
  return jnp.asarray(batch["labelled"]).astype(jnp.float32).reshape(b)


def gaussian_focal_loss(logits: jax.Array, target: jax.Array, mask=None, alpha: float = 2.0,
                        gamma: float = 4.0, eps: float = 1e-12) -> jax.Array:
  """Element-wise CornerNet/Gaussian focal loss on a clamped sigmoid (same shape as logits).

  -[1{t=1} (1-p)^alpha log p + (1-t)^gamma p^alpha log(1-p)]; the caller normalises by #(t == 1).
  """
  p = clamp_sigmoid(logits)
  pos = (target >= 1.0).astype(p.dtype)
  pos_l = -jnp.log(p + eps) * (1.0 - p) ** alpha * pos
  neg_l = -jnp.log(1.0 - p + eps) * p ** alpha * (1.0 - target) ** gamma * (1.0 - pos)
  out = pos_l + neg_l
  if mask is not None:
    out = out * mask
  return out


def sigmoid_focal_loss(logits: jax.Array, target: jax.Array, alpha: float = 0.25,
                       gamma: float = 2.0) -> jax.Array:
  """Element-wise sigmoid focal loss (RetinaNet) against soft/one-hot targets in [0, 1]."""
  p = jax.nn.sigmoid(logits)
  ce = jnp.maximum(logits, 0) - logits * target + jnp.log1p(jnp.exp(-jnp.abs(logits)))
  pt = p * target + (1 - p) * (1 - target)
  w = alpha * target + (1 - alpha) * (1 - target)
  return w * (1 - pt) ** gamma * ce


def focal_cost(logits: jax.Array, alpha: float = 0.25, gamma: float = 2.0, eps: float = 1e-12) -> jax.Array:
  """Hungarian classification cost per class: pos focal term - neg focal term (same shape as logits)."""
  p = jax.nn.sigmoid(logits)
  neg = -jnp.log(1 - p + eps) * (1 - alpha) * p ** gamma
  pos = -jnp.log(p + eps) * alpha * (1 - p) ** gamma
  return pos - neg


def in_range_mask(boxes: jax.Array, post_center_range: Sequence[float]) -> jax.Array:
  """(...,) bool: the box centre lies inside [xmin, ymin, zmin, xmax, ymax, zmax] (inclusive)."""
  r = jnp.asarray(post_center_range, boxes.dtype)
  return jnp.all((boxes[..., :3] >= r[:3]) & (boxes[..., :3] <= r[3:]), axis=-1)


def class_nms_keep(boxes: jax.Array, scores: jax.Array, labels: jax.Array, mask: jax.Array,
                   classes: Sequence[int], iou_thresh: float) -> jax.Array:
  """(N,) bool keep flags: rotated NMS run separately within each class of `classes`.

  Boxes of other classes are kept untouched (only `mask` applies). boxes (N, 7+), scores (N,).
  """
  n = boxes.shape[0]
  keep = mask & ~jnp.isin(labels, jnp.asarray(list(classes) or [-2], jnp.int32))
  for c in classes:
    m = mask & (labels == c)
    idx, km = box_ops.nms_rotated(boxes, scores, m, iou_thresh, n)
    keep = keep | jnp.zeros((n,), bool).at[jnp.where(km, idx, n)].set(True, mode="drop")
  return keep


def classwise_nms_keep(boxes: jax.Array, scores: jax.Array, labels: jax.Array, mask: jax.Array,
                       iou_thresh: float, max_out: int) -> jax.Array:
  """(N,) bool keep flags of one rotated NMS over all classes where boxes of different classes never
  suppress each other (each class is shifted far apart in BEV before the IoU)."""
  n = boxes.shape[0]
  span = jnp.max(jnp.where(mask, jnp.abs(boxes[:, :2]).max(-1) + boxes[:, 3:5].max(-1), 0.0))
  offset = (2.0 * span + 10.0) * labels.astype(boxes.dtype)
  shifted = boxes[:, :7].at[:, 0].add(offset)
  idx, km = box_ops.nms_rotated(shifted, scores, mask, iou_thresh, max_out)
  return jnp.zeros((n,), bool).at[jnp.where(km, idx, n)].set(True, mode="drop")


def select_topk(boxes: jax.Array, scores: jax.Array, labels: jax.Array, keep: jax.Array, k: int) -> Detections:
  """Single-sample: the top-k kept boxes by score as Detections fields (no batch dim)."""
  n = scores.shape[0]
  k_eff = min(k, n)
  key = jnp.where(keep, scores, -jnp.inf)
  top_s, top_i = jax.lax.top_k(key, k_eff)
  m = jnp.isfinite(top_s)
  b = jnp.where(m[:, None], boxes[top_i], 0.0)
  s = jnp.where(m, scores[top_i], 0.0)
  lab = jnp.where(m, labels[top_i], -1).astype(jnp.int32)
  if k_eff < k:
    pad = k - k_eff
    b = jnp.pad(b, ((0, pad), (0, 0)))
    s = jnp.pad(s, (0, pad))
    lab = jnp.pad(lab, (0, pad), constant_values=-1)
    m = jnp.pad(m, (0, pad))
  return Detections(boxes=b, scores=s, labels=lab, mask=m)


def class_indices(class_names: Sequence[str], wanted: Sequence[str]) -> tuple:
  """Indices (case-insensitive) of the `wanted` names present in `class_names`."""
  low = [c.lower() for c in class_names]
  return tuple(low.index(w.lower()) for w in wanted if w.lower() in low)
