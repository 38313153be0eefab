"""Jittable box geometry: rotated BEV / 3D IoU, rotated NMS and point-in-box tests.

Boxes are `(x, y, z_centre, dx, dy, dz, yaw, ...)` (extra columns such as velocity are ignored);
yaw is measured from +x towards +y. Every function has static output shapes; validity is carried
by boolean masks.

The BEV intersection of two rotated rectangles is computed by Sutherland-Hodgman clipping of
rectangle A by the four edge half-planes of rectangle B, on fixed-size vertex buffers of 8 slots
(a convex 4-gon clipped by 4 half-planes has at most 8 vertices), then the shoelace formula.
Each pair is translated to the midpoint of its two centres first, for float32 accuracy.
"""

from __future__ import annotations

import functools
from typing import Optional, Tuple

import jax
import jax.numpy as jnp

_MAX_VERTS = 8


def _check_boxes(boxes: jax.Array, name: str) -> None:
  if boxes.ndim < 1 or boxes.shape[-1] < 7:
    raise ValueError(f"{name} must have at least 7 columns (x, y, z, dx, dy, dz, yaw); got shape {boxes.shape}")


def boxes_bev_corners(boxes: jax.Array) -> jax.Array:
  """BEV corners (..., 4, 2) of boxes (..., 7+), counter-clockwise starting at (+dx/2, +dy/2)."""
  _check_boxes(boxes, "boxes")
  sx = jnp.array([0.5, -0.5, -0.5, 0.5], boxes.dtype)
  sy = jnp.array([0.5, 0.5, -0.5, -0.5], boxes.dtype)
  lx = boxes[..., 3:4] * sx  # (..., 4)
  ly = boxes[..., 4:5] * sy
  c = jnp.cos(boxes[..., 6:7])
  s = jnp.sin(boxes[..., 6:7])
  x = boxes[..., 0:1] + c * lx - s * ly
  y = boxes[..., 1:2] + s * lx + c * ly
  return jnp.stack([x, y], axis=-1)


def _clip_halfplane(verts: jax.Array, count: jax.Array, p0: jax.Array, p1: jax.Array) -> Tuple[jax.Array, jax.Array]:
  """Clips a convex polygon (verts (8, 2), `count` valid) by the left half-plane of edge p0->p1."""
  idx = jnp.arange(_MAX_VERTS)
  valid = idx < count
  nxt_idx = jnp.where(idx + 1 < count, idx + 1, 0)
  nxt = verts[nxt_idx]
  edge = p1 - p0

  def side(v):
    return edge[0] * (v[..., 1] - p0[1]) - edge[1] * (v[..., 0] - p0[0])

  d_cur = side(verts)
  d_nxt = side(nxt)
  in_cur = d_cur >= 0
  in_nxt = d_nxt >= 0
  cross = in_cur != in_nxt
  denom = d_cur - d_nxt
  t = jnp.where(cross, d_cur / jnp.where(cross, denom, 1.0), 0.0)
  inter = verts + t[:, None] * (nxt - verts)
  # Each input vertex emits [itself if inside, intersection if the edge crosses], in order.
  cand = jnp.stack([verts, inter], axis=1).reshape(2 * _MAX_VERTS, 2)
  cand_ok = jnp.stack([valid & in_cur, valid & cross], axis=1).reshape(2 * _MAX_VERTS)
  pos = jnp.cumsum(cand_ok.astype(jnp.int32)) - 1
  pos = jnp.where(cand_ok & (pos < _MAX_VERTS), pos, _MAX_VERTS)
  out = jnp.zeros((_MAX_VERTS, 2), verts.dtype).at[pos].set(cand, mode="drop")
  new_count = jnp.minimum(jnp.sum(cand_ok.astype(jnp.int32)), _MAX_VERTS)
  return out, new_count


def _polygon_area(verts: jax.Array, count: jax.Array) -> jax.Array:
  idx = jnp.arange(_MAX_VERTS)
  valid = idx < count
  nxt = verts[jnp.where(idx + 1 < count, idx + 1, 0)]
  cr = verts[:, 0] * nxt[:, 1] - verts[:, 1] * nxt[:, 0]
  return 0.5 * jnp.abs(jnp.sum(jnp.where(valid, cr, 0.0)))


def _bev_intersection_pair(a: jax.Array, b: jax.Array) -> jax.Array:
  """Intersection area of the BEV rectangles of one pair of boxes (7+,), (7+,)."""
  mid = 0.5 * (a[:2] + b[:2])
  a = a.at[:2].add(-mid)
  b = b.at[:2].add(-mid)
  ca = boxes_bev_corners(a[:7])
  cb = boxes_bev_corners(b[:7])
  verts = jnp.zeros((_MAX_VERTS, 2), a.dtype).at[:4].set(ca)
  count = jnp.asarray(4, jnp.int32)
  for e in range(4):
    verts, count = _clip_halfplane(verts, count, cb[e], cb[(e + 1) % 4])
  return jnp.where(count >= 3, _polygon_area(verts, count), 0.0)


_pairwise_inter = jax.jit(jax.vmap(jax.vmap(_bev_intersection_pair, in_axes=(None, 0)), in_axes=(0, None)))
_aligned_inter = jax.jit(jax.vmap(_bev_intersection_pair))


def bev_intersection(a: jax.Array, b: jax.Array) -> jax.Array:
  """Pairwise BEV intersection areas (N, M) of boxes a (N, 7+) and b (M, 7+)."""
  _check_boxes(a, "a")
  _check_boxes(b, "b")
  return _pairwise_inter(a[:, :7], b[:, :7].astype(a.dtype))


def _iou_from_inter(inter, area_a, area_b):
  union = area_a + area_b - inter
  return jnp.where(union > 0, inter / jnp.maximum(union, 1e-12), 0.0)


def rotated_iou_bev(a: jax.Array, b: jax.Array) -> jax.Array:
  """Pairwise rotated BEV IoU (N, M) of boxes a (N, 7+) and b (M, 7+)."""
  inter = bev_intersection(a, b)
  area_a = a[:, 3] * a[:, 4]
  area_b = b[:, 3] * b[:, 4]
  return _iou_from_inter(inter, area_a[:, None], area_b[None, :])


def _height_overlap(za, dza, zb, dzb):
  top = jnp.minimum(za + 0.5 * dza, zb + 0.5 * dzb)
  bot = jnp.maximum(za - 0.5 * dza, zb - 0.5 * dzb)
  return jnp.maximum(top - bot, 0.0)


def iou3d(a: jax.Array, b: jax.Array) -> jax.Array:
  """Pairwise 3D IoU (N, M): rotated BEV overlap x height overlap (z is the box centre)."""
  inter_bev = bev_intersection(a, b)
  h = _height_overlap(a[:, None, 2], a[:, None, 5], b[None, :, 2], b[None, :, 5])
  inter = inter_bev * h
  vol_a = a[:, 3] * a[:, 4] * a[:, 5]
  vol_b = b[:, 3] * b[:, 4] * b[:, 5]
  return _iou_from_inter(inter, vol_a[:, None], vol_b[None, :])


def aligned_iou_bev(a: jax.Array, b: jax.Array) -> jax.Array:
  """Rotated BEV IoU (N,) of aligned pairs a[i], b[i] (both (N, 7+))."""
  _check_boxes(a, "a")
  _check_boxes(b, "b")
  if a.shape[0] != b.shape[0]:
    raise ValueError(f"aligned IoU needs the same number of boxes; got {a.shape[0]} and {b.shape[0]}")
  inter = _aligned_inter(a[:, :7], b[:, :7].astype(a.dtype))
  return _iou_from_inter(inter, a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])


def aligned_iou3d(a: jax.Array, b: jax.Array) -> jax.Array:
  """3D IoU (N,) of aligned pairs a[i], b[i] (both (N, 7+)); z is the box centre."""
  _check_boxes(a, "a")
  _check_boxes(b, "b")
  if a.shape[0] != b.shape[0]:
    raise ValueError(f"aligned IoU needs the same number of boxes; got {a.shape[0]} and {b.shape[0]}")
  inter_bev = _aligned_inter(a[:, :7], b[:, :7].astype(a.dtype))
  inter = inter_bev * _height_overlap(a[:, 2], a[:, 5], b[:, 2], b[:, 5])
  return _iou_from_inter(inter, a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5])


def nms_rotated(boxes: jax.Array, scores: jax.Array, mask: Optional[jax.Array], iou_thresh: float,
                max_out: int) -> Tuple[jax.Array, jax.Array]:
  """Greedy rotated-BEV NMS with fixed-size output.

  Boxes are visited in descending score order (ties: lower index first); a box is kept unless a
  previously kept box overlaps it with BEV IoU > iou_thresh (the OpenPCDet `nms_gpu` rule).

  Args:
    boxes: (N, 7+). scores: (N,). mask: (N,) bool or None (all valid).
    iou_thresh: suppression threshold. max_out: static output size.
  Returns:
    keep_idx (max_out,) int32 indices into boxes in descending score order (0 where unused),
    keep_mask (max_out,) bool.
  """
  _check_boxes(boxes, "boxes")
  n = boxes.shape[0]
  if scores.shape != (n,):
    raise ValueError(f"scores must have shape ({n},), got {scores.shape}")
  if max_out <= 0:
    raise ValueError(f"max_out must be positive, got {max_out}")
  scores = jnp.asarray(scores)
  mask = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
  return _nms_impl(jnp.asarray(boxes)[:, :7], scores, mask, iou_thresh, int(max_out))


@functools.partial(jax.jit, static_argnames=("max_out",))
def _nms_impl(boxes, scores, mask, iou_thresh, max_out):
  n = boxes.shape[0]
  key = jnp.where(mask, scores, -jnp.inf)
  order = jnp.argsort(-key, stable=True)
  sb = boxes[order]
  svalid = mask[order]
  iou = rotated_iou_bev(sb, sb)
  over = iou > iou_thresh

  def body(i, state):
    keep, supp = state
    k = svalid[i] & ~supp[i]
    keep = keep.at[i].set(k)
    supp = supp | (over[i] & k)
    return keep, supp

  keep, _ = jax.lax.fori_loop(0, n, body, (jnp.zeros((n,), bool), jnp.zeros((n,), bool)))
  pos = jnp.cumsum(keep.astype(jnp.int32)) - 1
  pos = jnp.where(keep & (pos < max_out), pos, max_out)
  keep_idx = jnp.zeros((max_out,), jnp.int32).at[pos].set(order.astype(jnp.int32), mode="drop")
  keep_mask = jnp.zeros((max_out,), bool).at[pos].set(True, mode="drop")
  return keep_idx, keep_mask


def points_in_boxes(points: jax.Array, boxes: jax.Array, box_mask: Optional[jax.Array] = None) -> jax.Array:
  """(N, M) bool: point n lies inside box m.

  A point is inside when, in the box frame, |local x| <= dx/2, |local y| <= dy/2 and
  |z - z_centre| <= dz/2: the boundary counts as inside (closed boxes). Masked boxes contain nothing.

  Args:
    points: (N, 3+) xyz (extra columns ignored). boxes: (M, 7+). box_mask: (M,) bool or None.
  """
  _check_boxes(boxes, "boxes")
  if points.ndim != 2 or points.shape[-1] < 3:
    raise ValueError(f"points must have shape (N, 3+), got {points.shape}")
  d = points[:, None, :3] - boxes[None, :, :3]  # (N, M, 3)
  c = jnp.cos(boxes[None, :, 6])
  s = jnp.sin(boxes[None, :, 6])
  lx = c * d[..., 0] + s * d[..., 1]
  ly = -s * d[..., 0] + c * d[..., 1]
  inside = ((jnp.abs(lx) <= 0.5 * boxes[None, :, 3]) & (jnp.abs(ly) <= 0.5 * boxes[None, :, 4])
            & (jnp.abs(d[..., 2]) <= 0.5 * boxes[None, :, 5]))
  if box_mask is not None:
    inside = inside & box_mask[None, :]
  return inside


def points_in_any_box(points: jax.Array, boxes: jax.Array, box_mask: Optional[jax.Array] = None) -> jax.Array:
  """(N,) bool: the point lies inside at least one (unmasked) box; boundary rule as `points_in_boxes`."""
  return jnp.any(points_in_boxes(points, boxes, box_mask), axis=1)
