"""KD baselines of the paper's Table "Comparison of Knowledge Distillation Methods".

Every method is a flax linen module holding its learnable adapters (if the method has any) whose
`__call__(student_out, teacher_out, batch) -> (loss, metrics)` computes the KD loss that is added to
the student's detection loss. Teacher outputs are wrapped in `stop_gradient` inside every module.

Uniform API: `make_baseline(config)` returns a `train.step.KDMethod` (the same protocol as the
paper's method, `distill/step.py: paper_method`), so `train.step.make_step` trains every method:

    kd = make_baseline(config)                       # config.distill.method picks the method
    adapter_vars = kd.init(rng, student_out, teacher_out, batch)   # {} if no adapter
    loss, metrics = kd.loss(adapter_vars, student_out, teacher_out, batch)
    total = kd.det_loss_weight * det_loss + loss     # itKD halves the det loss (lambda=0.5)

`student_out` / `teacher_out` are `DetectorOutput`s; `batch` is the dict of `data/batch.py` (only
`gt_boxes`, `gt_labels`, `gt_mask` are read). `BASELINES` maps each method name to its module
class; `make_baseline` builds it from `config.distill.baseline` knobs (adapter variables under
state.params["kd"]). SparseKD's teacher-guided init (`sparsekd_init`, the method's `init_student`)
and label KD (`label_kd_transform`, its `batch_transform`) live here too; `sparsekd_options(config)`
reads their knobs.

BEV maps are `(B, H, W, C)` covering `config.data.point_cloud_range` (cell size = range / size, so
any map resolution works). Each method follows its public code: CVMI-Lab/SparseKD
(`pcdet/models/kd_heads/`, FitNet / Mimic / FG / logit KD / SparseKD), RunpeiDong/PointDistiller,
hyeon-jo/interchange-transfer-KD (itKD), twangnh/Distilling-Object-Detectors (FG), adri-romsor/FitNets.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Dict, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from mambakd_jax.config import knob
from mambakd_jax.distill import losses as kdl
from mambakd_jax.distill.losses import bev_cell_size, gt_centre_cells
from mambakd_jax.models.heads.targets import gaussian_radius
from mambakd_jax.models.outputs import DetectorOutput, HeadOutput, select_level
from mambakd_jax.ops.boxes import rotated_iou_bev
from mambakd_jax.ops.voxels import SparseVoxels
from mambakd_jax.train.step import KDMethod

Array = jax.Array
Metrics = Dict[str, Array]

# ---------------------------------------------------------------------------------------------
# Geometry helpers (pure functions).
# ---------------------------------------------------------------------------------------------


def gt_gaussian_map(gt_boxes: Array, gt_mask: Array, height: int, width: int,
                    pc_range: Sequence[float], min_overlap: float = 0.1,
                    min_radius: int = 2) -> Array:
  """Class-agnostic CenterPoint target heatmap: max over GT boxes of their drawn Gaussians.

  Each box draws exp(-(dx^2 + dy^2) / (2 sigma^2)) with sigma = (2r + 1) / 6 on the square window
  |dx|, |dy| <= r around its integer centre cell, r = max(min_radius, floor(gaussian_radius)).

  Args:
    gt_boxes: (B, M, >=7) metric boxes; gt_mask: (B, M).
  Returns:
    (B, H, W) float32 in [0, 1].
  """
  cell_x, cell_y = bev_cell_size(pc_range, height, width)
  cx, cy, valid = gt_centre_cells(gt_boxes, gt_mask, height, width, pc_range)
  valid = valid & (gt_boxes[..., 3] > 0) & (gt_boxes[..., 4] > 0)
  r = gaussian_radius(gt_boxes[..., 3] / cell_x, gt_boxes[..., 4] / cell_y, min_overlap)
  r = jnp.maximum(jnp.floor(r), float(min_radius))                      # (B, M)
  sigma = (2 * r + 1) / 6
  xs = jnp.arange(width, dtype=jnp.float32)
  ys = jnp.arange(height, dtype=jnp.float32)
  dx = xs[None, None, None, :] - cx[..., None, None].astype(jnp.float32)   # (B, M, 1, W)
  dy = ys[None, None, :, None] - cy[..., None, None].astype(jnp.float32)   # (B, M, H, 1)
  rr = r[..., None, None]
  g = jnp.exp(-(dx ** 2 + dy ** 2) / (2 * sigma[..., None, None] ** 2))
  inside = (jnp.abs(dx) <= rr) & (jnp.abs(dy) <= rr) & valid[..., None, None]
  g = jnp.where(inside, g, 0.0)
  return jnp.max(g, axis=1) if g.shape[1] > 0 else jnp.zeros((g.shape[0], height, width))


def bilinear_sample(feature: Array, px: Array, py: Array) -> Array:
  """Bilinear sampling of a (H, W, C) map at continuous pixel coords, zero outside the map.

  Pixel (h, w) has its centre at (px, py) = (w, h). px, py: any equal shapes S. Returns S + (C,).
  """
  h, w, _ = feature.shape
  x0 = jnp.floor(px)
  y0 = jnp.floor(py)
  out = 0.0
  for ox in (0, 1):
    for oy in (0, 1):
      xi = x0 + ox
      yi = y0 + oy
      wgt = (1 - jnp.abs(px - xi)) * (1 - jnp.abs(py - yi))
      ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
      val = feature[jnp.clip(yi, 0, h - 1).astype(jnp.int32), jnp.clip(xi, 0, w - 1).astype(jnp.int32)]
      out = out + jnp.where(ok, wgt, 0.0)[..., None] * val
  return out


def rotated_roi_grid(boxes: Array, grid_size: int, height: int, width: int,
                     pc_range: Sequence[float]) -> Tuple[Array, Array]:
  """Pixel coords of a G x G grid inside each rotated BEV box.

  Grid point (i, j) sits at local (u, v) = ((j + .5) / G - .5) dx, ((i + .5) / G - .5) dy,
  rotated by yaw around the centre. boxes: (..., >=7). Returns (px, py), each (..., G, G).
  """
  cell_x, cell_y = bev_cell_size(pc_range, height, width)
  t = (jnp.arange(grid_size, dtype=jnp.float32) + 0.5) / grid_size - 0.5
  u = t[None, :] * boxes[..., 3, None, None]          # (..., 1, G) along box length
  v = t[:, None] * boxes[..., 4, None, None]          # (..., G, 1) along box width
  c = jnp.cos(boxes[..., 6])[..., None, None]
  s = jnp.sin(boxes[..., 6])[..., None, None]
  wx = boxes[..., 0, None, None] + u * c - v * s
  wy = boxes[..., 1, None, None] + u * s + v * c
  px = (wx - pc_range[0]) / cell_x - 0.5
  py = (wy - pc_range[1]) / cell_y - 0.5
  return px, py


def roi_features(bev: Array, boxes: Array, grid_size: int, pc_range: Sequence[float]) -> Array:
  """Rotated-RoI grid pooling: (B, H, W, C) map, (B, M, >=7) boxes -> (B, M, G, G, C)."""
  _, h, w, _ = bev.shape
  px, py = rotated_roi_grid(boxes, grid_size, h, w, pc_range)
  return jax.vmap(bilinear_sample)(bev, px, py)


def resize_like(x: Array, height: int, width: int) -> Array:
  """Bilinear resize of a (B, h, w, C) map to (B, height, width, C) (identity if equal)."""
  if x.shape[1:3] == (height, width):
    return x
  return jax.image.resize(x, (x.shape[0], height, width, x.shape[3]), "bilinear")


def match_voxels(teacher: SparseVoxels, student: SparseVoxels) -> Tuple[Array, Array]:
  """For each teacher voxel row, the student row with the same (batch, z, y, x) coordinate.

  Both must share spatial_shape. Returns (student_row (Nt,) int32, found (Nt,) bool); found is
  False for padded teacher rows and teacher voxels absent in the student (`losses.match_voxels`
  with the roles of the two sets swapped).
  """
  if tuple(teacher.spatial_shape) != tuple(student.spatial_shape):
    raise ValueError(f"teacher spatial_shape {teacher.spatial_shape} != student "
                     f"{student.spatial_shape}; voxel matching needs one grid")
  b = max(int(teacher.batch_size), int(student.batch_size))
  return kdl.match_voxels(student.coords, student.mask, teacher.coords, teacher.mask,
                          teacher.spatial_shape, b)


def match_queries_to_gt(head: HeadOutput, gt_boxes: Array, gt_mask: Array,
                        pc_range: Sequence[float], radius: float) -> Tuple[Array, Array]:
  """Per GT box, the query whose BEV cell is closest to the GT centre cell (heatmap grid).

  Returns (query index (B, M) int32, valid (B, M) bool = GT on map and distance <= radius cells).
  """
  _, h, w, _ = head.heatmap.shape
  cx, cy, valid = gt_centre_cells(gt_boxes, gt_mask, h, w, pc_range)
  qx = (head.query_index % w).astype(jnp.float32)
  qy = (head.query_index // w).astype(jnp.float32)
  d2 = ((qx[:, None, :] - cx[..., None]) ** 2 + (qy[:, None, :] - cy[..., None]) ** 2)  # (B,M,Q)
  q = jnp.argmin(d2, axis=-1).astype(jnp.int32)
  best = jnp.take_along_axis(d2, q[..., None], axis=-1)[..., 0]
  return q, valid & (best <= radius ** 2)


def query_codes(head: HeadOutput, query: Array) -> Array:
  """Box codes of the chosen queries: (B, Q, 10) gathered at query (B, M) -> (B, M, 10).

  Both heads share TransFusion's code (models/heads/targets.py) whose centre (cx, cy) is absolute
  in continuous feature-grid units, so teacher and student codes of different queries compare.
  """
  return jnp.take_along_axis(head.query_boxes, query[..., None], axis=1)


def gather_cells(bev: Array, cx: Array, cy: Array) -> Array:
  """(B, H, W, C) map, (B, M) cell coords -> (B, M, C)."""
  b = jnp.arange(bev.shape[0])[:, None]
  return bev[b, cy, cx]


def object_codes(student: HeadOutput, teacher: HeadOutput, gt_boxes: Array, gt_mask: Array,
                 pc_range: Sequence[float], radius: float) -> Tuple[Array, Array, Array]:
  """Student and teacher box codes at each GT object: (codes_s (B, M, 10), codes_t, valid (B, M)).

  With dense regression maps on both sides (CenterHead, same grid) they are gathered at the GT
  centre cell (as SparseKD/itKD do); otherwise each side takes its query nearest the GT centre
  (`match_queries_to_gt`) and an object counts only if both sides matched.
  """
  if (student.dense_boxes is not None and teacher.dense_boxes is not None
      and student.dense_boxes.shape == teacher.dense_boxes.shape):
    _, h, w, _ = teacher.dense_boxes.shape
    cx, cy, valid = gt_centre_cells(gt_boxes, gt_mask, h, w, pc_range)
    return gather_cells(student.dense_boxes, cx, cy), gather_cells(teacher.dense_boxes, cx, cy), valid
  qs, vs = match_queries_to_gt(student, gt_boxes, gt_mask, pc_range, radius)
  qt, vt = match_queries_to_gt(teacher, gt_boxes, gt_mask, pc_range, radius)
  return query_codes(student, qs), query_codes(teacher, qt), vs & vt


# ---------------------------------------------------------------------------------------------
# Loss formulas on plain arrays (each tested against a naive numpy loop).
# ---------------------------------------------------------------------------------------------


def masked_mse(student: Array, teacher: Array, mask: Optional[Array] = None) -> Array:
  """sum M (s - t)^2 / (C sum M + 1e-6) on (B, H, W, C) maps, M (B, H, W) (default all ones).

  SparseKD's `raw` feature loss; with M = 1 it is FitNet's element-mean hint loss.
  """
  if mask is None:
    mask = jnp.ones(student.shape[:-1], student.dtype)
  d = jnp.sum((student - teacher) ** 2, axis=-1)
  return jnp.sum(mask * d) / (student.shape[-1] * jnp.sum(mask) + 1e-6)


def fg_imitation_loss(student: Array, teacher: Array, mask: Array) -> Array:
  """Wang et al. fine-grained imitation: sum I (t - s)^2 / (2 sum I) (normaliser counts cells)."""
  d = jnp.sum((student - teacher) ** 2, axis=-1)
  return jnp.sum(mask * d) / (2.0 * jnp.maximum(jnp.sum(mask), 1.0))


def roi_mimic_loss(roi_s: Array, roi_t: Array, roi_mask: Array) -> Array:
  """Element mean of (roi_s - roi_t)^2 over valid RoIs. roi_*: (B, M, G, G, C), mask (B, M)."""
  per = jnp.sum((roi_s - roi_t) ** 2, axis=(-3, -2, -1))
  denom = jnp.maximum(jnp.sum(roi_mask), 1.0) * np.prod(roi_s.shape[-3:])
  return jnp.sum(jnp.where(roi_mask, per, 0.0)) / denom


def sparsekd_heatmap_loss(student_logits: Array, teacher_logits: Array, gt_heatmap: Array,
                          thresh: float = 0.0) -> Array:
  """SparseKD pivotal-position logit KD on (B, H, W, K) heatmap logits.

  p = clip(sigmoid(logit), 1e-4, 1 - 1e-4); weight per cell w = [max_k p_t > thresh] * max_k p_t *
  gt_heatmap (soft teacher-peak x GT-Gaussian mask); loss = sum w sum_k (p_s - p_t)^2 / (sum w + 1e-6).
  """
  ps = jnp.clip(jax.nn.sigmoid(student_logits), 1e-4, 1 - 1e-4)
  pt = jnp.clip(jax.nn.sigmoid(teacher_logits), 1e-4, 1 - 1e-4)
  peak = jnp.max(pt, axis=-1)
  w = jnp.where(peak > thresh, peak, 0.0) * gt_heatmap
  return jnp.sum(w * jnp.sum((ps - pt) ** 2, axis=-1)) / (jnp.sum(w) + 1e-6)


def masked_l1_per_object(student: Array, teacher: Array, valid: Array,
                         code_weights: Optional[Array] = None) -> Array:
  """RegLossCenterNet style: sum over valid objects and codes of w |s - t| / (num objects + 1e-4)."""
  d = jnp.abs(student - teacher)
  if code_weights is not None:
    d = d * code_weights
  return jnp.sum(jnp.where(valid[..., None], d, 0.0)) / (jnp.sum(valid) + 1e-4)


def reweighted_graph_loss(g_t: Array, g_s: Array, importance: Array, sel_mask: Array,
                          edge_mask: Array, temperature: float) -> Array:
  """PointDistiller's reweighted loss: 2 * mean_{n,j,c} w_n (G_t - G_s)^2 over valid edges.

  g_*: (N, k, D); importance: (N,) of the selected voxels; w = softmax(importance / tau) * N_valid
  over valid selected voxels (mean weight 1); edge_mask (N, k).
  """
  n_valid = jnp.maximum(jnp.sum(sel_mask), 1)
  logits = jnp.where(sel_mask, importance / temperature, -jnp.inf)
  w = jax.nn.softmax(jnp.where(jnp.any(sel_mask), logits, 0.0)) * n_valid
  w = jnp.where(sel_mask, w, 0.0)
  m = edge_mask & sel_mask[:, None]
  per = jnp.sum((g_t - g_s) ** 2, axis=-1) * w[:, None]
  return 2.0 * jnp.sum(jnp.where(m, per, 0.0)) / (jnp.maximum(jnp.sum(m), 1) * g_t.shape[-1])


def channel_self_attention(x: Array, mask: Array) -> Array:
  """itKD relation-aware self-attention over channels of object features.

  x: (B, M, D) object features, mask (B, M). Padded slots are zeroed; A = softmax over axis 1 of
  x^T x / sqrt(M) (columns sum to 1), output x A (B, M, D).
  """
  x = jnp.where(mask[..., None], x, 0.0)
  gram = jnp.einsum("bmi,bmj->bij", x, x) / math.sqrt(x.shape[1])
  a = jax.nn.softmax(gram, axis=1)
  return jnp.einsum("bmi,bij->bmj", x, a)


def grouped_self_attention(x: Array, mask: Array, groups: Sequence[int]) -> Array:
  """[attention over all D channels, attention inside each channel group] -> (B, M, 2D)."""
  if sum(groups) != x.shape[-1]:
    raise ValueError(f"groups {tuple(groups)} do not sum to the feature size {x.shape[-1]}")
  parts, start = [], 0
  for g in groups:
    parts.append(channel_self_attention(x[..., start:start + g], mask))
    start += g
  return jnp.concatenate([channel_self_attention(x, mask)] + parts, axis=-1)


def merge_teacher_labels(gt_boxes: Array, gt_labels: Array, gt_mask: Array, t_boxes: Array,
                         t_scores: Array, t_labels: Array, t_mask: Array,
                         score_thresh: Union[float, Sequence[float]],
                         gt_iou_thresh: Optional[float] = None) -> Tuple[Array, Array, Array]:
  """SparseKD label KD: put confident teacher boxes into the free (padded) GT slots.

  A teacher box is a candidate when t_mask, t_labels >= 0 and t_scores > score_thresh (a scalar or
  one threshold per class, indexed by the label) and, with `gt_iou_thresh`, it overlaps no real GT
  box of the same class by rotated BEV IoU > gt_iou_thresh. SparseKD appends its teacher boxes to
  the GT without this check; its CenterPoint targets tolerate a duplicate at an object's centre,
  but our Hungarian-matched head would push a second query onto that object, so the step skips
  them (`sparsekd_options`: default 0.1, a teacher box overlapping a same-class GT that much
  describes that object). Real GT rows are never moved or overwritten; candidates, highest score
  first (ties: lower index first), fill the free slots in slot order, and candidates beyond the
  number of free slots are dropped (the lowest-scored ones). Static shapes throughout.

  Args:
    gt_boxes, gt_labels, gt_mask: (B, M, 9), (B, M) int, (B, M) bool padded GT.
    t_boxes, t_scores, t_labels, t_mask: (B, K, 9), (B, K), (B, K) int, (B, K) bool decoded
      teacher detections.
  Returns:
    (boxes (B, M, 9), labels (B, M), mask (B, M)); slots left empty keep their box, label -1.
  """
  thr = jnp.atleast_1d(jnp.asarray(score_thresh, jnp.float32))
  thr = thr[jnp.clip(t_labels, 0, thr.shape[0] - 1)]
  keep = t_mask & (t_labels >= 0) & (t_scores > thr)
  if gt_iou_thresh is not None:
    iou = jax.vmap(rotated_iou_bev)(t_boxes[..., :7], gt_boxes[..., :7])        # (B, K, M)
    same = gt_mask[:, None, :] & (gt_labels[:, None, :] == t_labels[:, :, None])
    keep = keep & ~jnp.any(same & (iou > gt_iou_thresh), axis=-1)
  k = t_mask.shape[1]
  order = jnp.argsort(jnp.where(keep, -t_scores, jnp.inf), axis=1, stable=True)   # kept first
  t_boxes = jnp.take_along_axis(t_boxes, order[..., None], axis=1)
  t_labels = jnp.take_along_axis(t_labels, order, axis=1)
  keep = jnp.take_along_axis(keep, order, axis=1)
  free_rank = jnp.cumsum(~gt_mask, axis=1) - 1                               # rank among free slots
  src = jnp.clip(free_rank, 0, k - 1)
  take = (~gt_mask) & (free_rank < k) & jnp.take_along_axis(keep, src, axis=1)
  boxes = jnp.where(take[..., None], jnp.take_along_axis(t_boxes, src[..., None], axis=1), gt_boxes)
  labels = jnp.where(take, jnp.take_along_axis(t_labels, src, axis=1), gt_labels)
  return boxes, jnp.where(take | gt_mask, labels, -1), take | gt_mask


# ---------------------------------------------------------------------------------------------
# Teacher-guided initialisation (SparseKD FNAV2): narrow a teacher pytree to the student's shapes.
# ---------------------------------------------------------------------------------------------

Segments = Sequence[Tuple[Sequence[int], Sequence[int]]]


def narrow_array(teacher: np.ndarray, student_shape: Sequence[int], segments: Segments = ()) -> np.ndarray:
  """Takes the leading entries of every axis of `teacher` to reach `student_shape`.

  An axis whose (teacher, student) sizes equal (sum(t_sizes), sum(s_sizes)) of one entry of
  `segments` (with >= 2 parts) is a concatenation: the first s_i entries of each part i are kept.
  """
  t = np.asarray(teacher)
  if t.ndim != len(student_shape):
    raise ValueError(f"rank mismatch: teacher {t.shape} vs student {tuple(student_shape)}")
  for axis, s_dim in enumerate(student_shape):
    t_dim = t.shape[axis]
    if s_dim > t_dim:
      raise ValueError(f"student axis {axis} ({s_dim}) is wider than the teacher's ({t_dim})")
    if s_dim == t_dim:
      continue
    idx = None
    for t_sizes, s_sizes in segments:
      if len(t_sizes) >= 2 and len(t_sizes) == len(s_sizes) and (sum(t_sizes), sum(s_sizes)) == (t_dim, s_dim):
        starts = np.cumsum([0] + list(t_sizes))[:-1]
        idx = np.concatenate([st + np.arange(sn) for st, sn in zip(starts, s_sizes)])
        break
    if idx is None:
      idx = np.arange(s_dim)
    t = np.take(t, idx, axis=axis)
  return t


def teacher_guided_init(teacher_params: Mapping[str, Any], student_params: Mapping[str, Any],
                        segments: Segments = ()) -> Tuple[Dict[str, Any], Dict[str, int]]:
  """SparseKD teacher-guided initialisation: every student leaf becomes the narrowed teacher leaf.

  Leaves are matched by their path; a student leaf with no teacher counterpart (or a different
  rank) keeps its own initial value. Returns (new student params, counts {narrowed, copied, kept}).
  """
  flat_t = traverse_util.flatten_dict(dict(teacher_params))
  flat_s = traverse_util.flatten_dict(dict(student_params))
  out, counts = {}, {"narrowed": 0, "copied": 0, "kept": 0}
  for path, s_leaf in flat_s.items():
    t_leaf = flat_t.get(path)
    s_shape = tuple(np.shape(s_leaf))
    if t_leaf is None or np.ndim(t_leaf) != len(s_shape) or any(
        a > b for a, b in zip(s_shape, np.shape(t_leaf))):
      out[path] = s_leaf
      counts["kept"] += 1
      continue
    new = narrow_array(np.asarray(t_leaf), s_shape, segments)
    counts["copied" if tuple(np.shape(t_leaf)) == s_shape else "narrowed"] += 1
    out[path] = jnp.asarray(new, dtype=jnp.asarray(s_leaf).dtype)
  return traverse_util.unflatten_dict(out), counts


def tgi_segments(teacher_model_cfg: Any, student_model_cfg: Any) -> Segments:
  """Concatenated axes of our detector: the BEV deblock outputs feeding the head, and the
  multi-branch "concat" fusion ([shallow, deep] and [x, shallow, deep])."""
  segs = [(tuple(teacher_model_cfg.bev.num_upsample_filters),
           tuple(student_model_cfg.bev.num_upsample_filters))]
  ft, fs = int(teacher_model_cfg.backbone3d.feature_dim), int(student_model_cfg.backbone3d.feature_dim)
  segs += [((ft,) * n, (fs,) * n) for n in (2, 3)]
  return segs


# ---------------------------------------------------------------------------------------------
# The baseline modules.
# ---------------------------------------------------------------------------------------------


def _teacher(x: Any) -> Any:
  return jax.lax.stop_gradient(x)


def _bev_of(out: DetectorOutput, which: str) -> Array:
  if which == "bev":
    return out.bev
  if which == "bev_in":
    if out.bev_in is None:
      raise ValueError("feature 'bev_in' requested but the detector output has bev_in=None")
    return out.bev_in
  raise ValueError(f"unknown BEV feature {which!r}; use 'bev' or 'bev_in'")


class FitNetKD(nn.Module):
  """FitNet (Romero et al., ICLR 2015) hint loss, in SparseKD's 3D form (`mode: raw`, no mask).

  The student BEV map (bilinearly resized to the teacher's H x W if needed) passes a 3x3 conv
  regressor to the teacher width; loss = weight * element-mean squared error over the whole map.
  Single stage, trained jointly with the detection loss (as in SparseKD).
  """
  pc_range: Sequence[float]
  weight: float = 1.0
  feature: str = "bev"

  @nn.compact
  def __call__(self, student_out: DetectorOutput, teacher_out: DetectorOutput,
               batch: Mapping[str, Array]) -> Tuple[Array, Metrics]:
    ft = _teacher(_bev_of(teacher_out, self.feature))
    fs = resize_like(_bev_of(student_out, self.feature), ft.shape[1], ft.shape[2])
    fs = nn.Conv(ft.shape[-1], (3, 3), padding="SAME", name="regressor",
                 kernel_init=nn.initializers.kaiming_normal())(fs)
    loss = masked_mse(fs, ft)
    return self.weight * loss, {"kd_fitnet": loss}


class MimicKD(nn.Module):
  """Mimic (Li et al., CVPR 2017) in SparseKD's 3D form (`mode: rois`, `ROI: gt`, grid 7).

  Rotated RoI grid pooling (G x G bilinear samples per GT box, each map with its own cell size) on
  both BEV maps; loss = weight * element mean of (RoI_s - RoI_t)^2 over valid RoIs. A 1x1 conv
  transform (Mimic's own "transform layer") maps the student to the teacher width when they differ.
  """
  pc_range: Sequence[float]
  weight: float = 0.1
  grid_size: int = 7
  feature: str = "bev"

  @nn.compact
  def __call__(self, student_out, teacher_out, batch):
    ft = _teacher(_bev_of(teacher_out, self.feature))
    fs = _bev_of(student_out, self.feature)
    if fs.shape[-1] != ft.shape[-1]:
      fs = nn.Conv(ft.shape[-1], (1, 1), name="transform")(fs)
    boxes = jnp.asarray(batch["gt_boxes"])
    mask = jnp.asarray(batch["gt_mask"]) & (boxes[..., 3] > 0) & (boxes[..., 4] > 0)
    roi_t = roi_features(ft, boxes, self.grid_size, self.pc_range)
    roi_s = roi_features(fs, boxes, self.grid_size, self.pc_range)
    loss = roi_mimic_loss(roi_s, roi_t, mask)
    return self.weight * loss, {"kd_mimic": loss, "kd_mimic_rois": jnp.sum(mask)}


class FGKD(nn.Module):
  """FG fine-grained feature imitation (Wang et al., CVPR 2019) on the BEV map.

  Imitation mask I = cells where the CenterPoint GT target heatmap is > 0 (SparseKD's CenterHead
  3D port of FG's near-object anchor mask; `soft=True` uses the Gaussian value itself). Adapter:
  3x3 conv + ReLU, truncated-normal std 1e-4 init (FG's). Loss = weight * sum I (t - a(s))^2 / (2 sum I).
  """
  pc_range: Sequence[float]
  weight: float = 0.01
  min_overlap: float = 0.1
  min_radius: int = 2
  soft: bool = False
  feature: str = "bev"

  @nn.compact
  def __call__(self, student_out, teacher_out, batch):
    ft = _teacher(_bev_of(teacher_out, self.feature))
    fs = resize_like(_bev_of(student_out, self.feature), ft.shape[1], ft.shape[2])
    fs = nn.relu(nn.Conv(ft.shape[-1], (3, 3), padding="SAME", name="adapter",
                         kernel_init=nn.initializers.truncated_normal(1e-4))(fs))
    hm = gt_gaussian_map(jnp.asarray(batch["gt_boxes"]), jnp.asarray(batch["gt_mask"]),
                         ft.shape[1], ft.shape[2], self.pc_range, self.min_overlap, self.min_radius)
    mask = hm if self.soft else (hm > 0).astype(ft.dtype)
    loss = fg_imitation_loss(fs, ft, mask)
    return self.weight * loss, {"kd_fg": loss, "kd_fg_cells": jnp.sum(mask > 0)}


class SparseKDLoss(nn.Module):
  """SparseKD (Yang et al., NeurIPS 2022), the shipped `*_sparsekd.yaml` recipe.

  1. Pivotal-position logit KD on the heatmap (MSE, thresh 0, soft teacher-peak mask x GT-Gaussian
     fg mask), weight `hm_weight` (15 for CP-Voxel-XS). The student heatmap is resized to the
     teacher's if their sizes differ.
  2. Regression KD: L1 between student and teacher box codes at each GT centre, normalised by the
     object count (RegLossCenterNet), weight `reg_weight` (0.2). Codes come from `object_codes`:
     dense CenterHead maps at the GT centre, else each side's query nearest the GT centre.
  3. Teacher-guided initialisation is `teacher_guided_init` (applied once to the student params)
     and label KD is `merge_teacher_labels` (applied to the student's targets); both outside the loss.
  """
  pc_range: Sequence[float]
  hm_weight: float = 15.0
  reg_weight: float = 0.2
  min_overlap: float = 0.1
  min_radius: int = 2
  match_radius: float = 2.0

  def __call__(self, student_out, teacher_out, batch):
    th = _teacher(teacher_out.head)
    sh = student_out.head
    _, h, w, _ = th.heatmap.shape
    boxes, gmask = jnp.asarray(batch["gt_boxes"]), jnp.asarray(batch["gt_mask"])
    gt_hm = gt_gaussian_map(boxes, gmask, h, w, self.pc_range, self.min_overlap, self.min_radius)
    hm_loss = sparsekd_heatmap_loss(resize_like(sh.heatmap, h, w), th.heatmap, gt_hm)
    cs, ct, ok = object_codes(sh, th, boxes, gmask, self.pc_range, self.match_radius)
    if sh.heatmap.shape[1:3] == th.heatmap.shape[1:3]:
      reg_loss = masked_l1_per_object(cs, ct, ok)
    else:
      reg_loss = jnp.zeros((), jnp.float32)       # SparseKD skips reg KD across resolutions
    loss = self.hm_weight * hm_loss + self.reg_weight * reg_loss
    return loss, {"kd_sparsekd_hm": hm_loss, "kd_sparsekd_reg": reg_loss,
                  "kd_sparsekd_matched": jnp.sum(ok)}


class _EdgeAdapter(nn.Module):
  features: int

  @nn.compact
  def __call__(self, x):
    return nn.relu(nn.LayerNorm()(nn.Dense(self.features)(x)))


class PointDistillerKD(nn.Module):
  """PointDistiller (Zhang et al., CVPR 2023): important-voxel dynamic-graph feature KD.

  On sparse voxel features (teacher and student rows matched by coordinate): the `num_voxels`
  most important voxels of the whole batch (importance = channel max of the teacher feature, as in
  its SECOND/PointRCNN variants) each get a dynamic graph of their `k` nearest voxels in teacher
  feature space (self included); edge features [f_neighbour, f_centre] pass one trainable
  Dense + norm + ReLU per side (both adapters student-owned, as in the original; LayerNorm in place
  of BatchNorm to keep the loss stateless). Loss = weight * 2 * mean w_n (G_t - G_s)^2 with
  w = softmax(importance / tau) * N.
  """
  weight: float = 1.0
  num_voxels: int = 256
  k: int = 16
  temperature: float = 0.01
  dim: int = 32
  feature: str = "final"

  @nn.compact
  def __call__(self, student_out, teacher_out, batch):
    tv = _teacher(select_level(teacher_out, self.feature))
    sv = select_level(student_out, self.feature)
    s_row, found = match_voxels(tv, sv)
    ft = tv.features
    fs = sv.features[s_row]
    n = min(self.num_voxels, ft.shape[0])
    k = min(self.k, ft.shape[0])
    importance = jnp.where(found, jnp.max(ft, axis=-1), -jnp.inf)
    imp_sel, sel = jax.lax.top_k(importance, n)
    sel_mask = jnp.isfinite(imp_sel)
    fsel = ft[sel]
    d2 = (jnp.sum(fsel ** 2, -1)[:, None] + jnp.sum(ft ** 2, -1)[None, :]
          - 2.0 * fsel @ ft.T)                                                  # (n, N), no (n, N, C)
    d2 = jnp.maximum(d2, 0.0).at[jnp.arange(n), sel].set(0.0)                   # self exactly 0
    d2 = jnp.where(found[None, :], d2, jnp.inf)
    neg, nbr = jax.lax.top_k(-d2, k)
    edge_mask = jnp.isfinite(neg)
    et = jnp.concatenate([ft[nbr], jnp.broadcast_to(ft[sel][:, None], (n, k, ft.shape[-1]))], -1)
    es = jnp.concatenate([fs[nbr], jnp.broadcast_to(fs[sel][:, None], (n, k, fs.shape[-1]))], -1)
    g_t = _EdgeAdapter(self.dim, name="teacher_graph")(et)
    g_s = _EdgeAdapter(self.dim, name="student_graph")(es)
    loss = reweighted_graph_loss(g_t, g_s, jnp.where(sel_mask, imp_sel, 0.0), sel_mask,
                                 edge_mask, self.temperature)
    return self.weight * loss, {"kd_pointdistiller": loss, "kd_pd_selected": jnp.sum(sel_mask)}


class ITKD(nn.Module):
  """itKD (Cho et al., CVPR 2023): interchange-transfer autoencoder + head relation attention.

  Shared 1x1-conv autoencoder on the BEV head-input maps: Lift (C_s -> C_t), Enc (C_t -> h1 -> h2
  -> z, ReLU between), Dec (z -> h2 -> h1 -> C_s), with (h1, h2, z) = C_t / (3, 6, 12) as in the
  384 -> 128 -> 64 -> 32 original. z_t = Enc(F_t), z_s = Enc(Lift(F_s)), D_t = Dec(z_t),
  S = Lift(Dec(z_s)); L_AE = L1(S, F_t) + C(S, F_t) + L1(D_t, F_s) + C(D_t, F_s) + L1(z_s, z_t),
  C = MSE of the maps at GT centre cells (mean over valid objects, not the original's padded slots).
  Head loss: per GT, X = [sigmoid heatmap at its centre (K), box codes of the nearest query (10)];
  relation attention on all channels and per group (K, 2, 1, 3, 2, 2) -> shared Dense(2D -> D);
  L_attn = sum |out_s - out_t| / #objects. Both heatmaps are sigmoided (the original mixes a
  sigmoided student with raw teacher logits). Loss = lambda (L_AE + L_attn); the det loss is
  scaled by 1 - lambda (`det_loss_weight` of `make_baseline`).
  """
  pc_range: Sequence[float]
  lam: float = 0.5
  match_radius: float = 2.0
  feature: str = "bev"

  @nn.compact
  def __call__(self, student_out, teacher_out, batch):
    ft = _teacher(_bev_of(teacher_out, self.feature))
    fs = resize_like(_bev_of(student_out, self.feature), ft.shape[1], ft.shape[2])
    ct, cs = ft.shape[-1], fs.shape[-1]
    h1, h2, hz = max(4, ct // 3), max(4, ct // 6), max(2, ct // 12)
    lift = nn.Dense(ct, name="lift")
    enc = [nn.Dense(h1, name="enc0"), nn.Dense(h2, name="enc1"), nn.Dense(hz, name="enc2")]
    dec = [nn.Dense(h2, name="dec0"), nn.Dense(h1, name="dec1"), nn.Dense(cs, name="dec2")]

    def run(layers, x):
      for i, layer in enumerate(layers):
        x = layer(x)
        if i < len(layers) - 1:
          x = nn.relu(x)
      return x

    z_t = run(enc, ft)
    z_s = run(enc, lift(fs))
    d_t = run(dec, z_t)
    s_out = lift(run(dec, z_s))
    boxes, gmask = jnp.asarray(batch["gt_boxes"]), jnp.asarray(batch["gt_mask"])
    cx, cy, valid = gt_centre_cells(boxes, gmask, ft.shape[1], ft.shape[2], self.pc_range)

    def l1(a, b):
      return jnp.mean(jnp.abs(a - b))

    def centre_mse(a, b):
      d = jnp.sum((gather_cells(a, cx, cy) - gather_cells(b, cx, cy)) ** 2, axis=-1)
      return jnp.sum(jnp.where(valid, d, 0.0)) / (jnp.maximum(jnp.sum(valid), 1) * a.shape[-1])

    l_s2t = l1(s_out, ft) + centre_mse(s_out, ft)
    l_t2s = l1(d_t, fs) + centre_mse(d_t, fs)
    l_z = l1(z_s, z_t)
    l_ae = l_s2t + l_t2s + l_z

    th, sh = _teacher(teacher_out.head), student_out.head
    kcls = th.heatmap.shape[-1]
    hx, hy, hvalid = gt_centre_cells(boxes, gmask, th.heatmap.shape[1], th.heatmap.shape[2],
                                     self.pc_range)
    cs, ct, ok = object_codes(sh, th, boxes, gmask, self.pc_range, self.match_radius)
    obj = hvalid & ok & (sh.heatmap.shape[1:3] == th.heatmap.shape[1:3])
    x_t = jnp.concatenate([jax.nn.sigmoid(gather_cells(th.heatmap, hx, hy)), ct], -1)
    s_hm = resize_like(sh.heatmap, th.heatmap.shape[1], th.heatmap.shape[2])
    x_s = jnp.concatenate([jax.nn.sigmoid(gather_cells(s_hm, hx, hy)), cs], -1)
    groups = (kcls, 2, 1, 3, 2, 2)
    fuse = nn.Dense(kcls + 10, name="relation_fuse")
    out_t = fuse(grouped_self_attention(x_t, obj, groups))
    out_s = fuse(grouped_self_attention(x_s, obj, groups))
    l_attn = jnp.sum(jnp.where(obj[..., None], jnp.abs(out_s - out_t), 0.0)) / jnp.maximum(jnp.sum(obj), 1)
    loss = self.lam * (l_ae + l_attn)
    return loss, {"kd_itkd_ae": l_ae, "kd_itkd_s2t": l_s2t, "kd_itkd_t2s": l_t2s,
                  "kd_itkd_z": l_z, "kd_itkd_attn": l_attn}


BASELINES: Dict[str, type] = {
    "fitnet": FitNetKD,
    "mimic": MimicKD,
    "fg": FGKD,
    "sparsekd": SparseKDLoss,
    "pointdistiller": PointDistillerKD,
    "itkd": ITKD,
}


def build_baseline_module(name: str, config: Any) -> nn.Module:
  """The module of method `name`, its knobs read from `config.distill.baseline` (defaults below)."""
  if name not in BASELINES:
    raise ValueError(f"unknown KD baseline {name!r}; choose one of {sorted(BASELINES)}")
  b = config.distill.baseline
  pc = tuple(float(v) for v in config.data.point_cloud_range)
  head = config.model.head
  ov, mr = float(head.gaussian_overlap), int(head.min_radius)
  if name == "fitnet":
    return FitNetKD(pc, float(knob(b, "fitnet_weight")), str(knob(b, "bev_feature")))
  if name == "mimic":
    return MimicKD(pc, float(knob(b, "mimic_weight")), int(knob(b, "mimic_grid")),
                   str(knob(b, "bev_feature")))
  if name == "fg":
    return FGKD(pc, float(knob(b, "fg_weight")), ov, mr, bool(knob(b, "fg_soft")),
                str(knob(b, "bev_feature")))
  if name == "sparsekd":
    return SparseKDLoss(pc, float(knob(b, "sparsekd_hm_weight")),
                        float(knob(b, "sparsekd_reg_weight")), ov, mr,
                        float(knob(b, "match_radius")))
  if name == "pointdistiller":
    return PointDistillerKD(float(knob(b, "pd_weight")), int(knob(b, "pd_num_voxels")),
                            int(knob(b, "pd_k")), float(knob(b, "pd_temperature")),
                            int(knob(b, "pd_dim")), str(knob(b, "voxel_feature")))
  return ITKD(pc, float(knob(b, "itkd_lambda")), float(knob(b, "match_radius")),
              str(knob(b, "bev_feature")))


def make_baseline(config: Any, name: Optional[str] = None, teacher_decode: Optional[Callable] = None,
                  teacher_config: Any = None) -> KDMethod:
  """The baseline `name` (default `config.distill.method`) as a `train.step.KDMethod` (its adapter
  variables under state.params["kd"]). For SparseKD, with `teacher_decode` it also gets its label
  KD (`label_kd_transform`) and with `teacher_config` its teacher-guided init (`sparsekd_init`), as
  configured by `sparsekd_options`; the pipeline passes both."""
  name = str(name or config.distill.method)
  module = build_baseline_module(name, config)

  def init(rng: Array, student_out: DetectorOutput, teacher_out: DetectorOutput,
           batch: Mapping[str, Array]) -> Any:
    return module.init(rng, student_out, teacher_out, batch)

  def loss(adapter_vars: Any, student_out: DetectorOutput, teacher_out: DetectorOutput,
           batch: Mapping[str, Array], rng: Optional[Array] = None) -> Tuple[Array, Metrics]:
    l_kd, metrics = module.apply(adapter_vars, student_out, teacher_out, batch)
    return l_kd, dict(metrics)

  det_w = 1.0 - float(knob(config.distill.baseline, "itkd_lambda")) if name == "itkd" else 1.0
  transform = init_student = None
  if name == "sparsekd":
    sk = sparsekd_options(config)
    if teacher_decode is not None:
      transform = label_kd_transform(teacher_decode, label_kd_thresh=sk.label_kd_thresh,
                                     label_kd_gt_iou=sk.gt_iou_thresh)
    if sk.tgi and teacher_config is not None:
      init_student = lambda s_vars, t_vars: sparsekd_init(t_vars, s_vars, teacher_config.model, config.model)[0]
  return KDMethod(name=name, param_key="kd", init=init, loss=loss, det_loss_weight=det_w,
                  batch_transform=transform, init_student=init_student)


def build(config: Any, teacher_config: Any, teacher_fns: Any, teacher_out_shape: Any) -> KDMethod:
  """Registry entry of every baseline (`distill/registry.py`)."""
  del teacher_out_shape   # the adapters take their shapes from the outputs at init
  return make_baseline(config, teacher_decode=teacher_fns.decode, teacher_config=teacher_config)


# ---------------------------------------------------------------------------------------------
# Training glue: SparseKD's teacher-guided init and label KD.
# ---------------------------------------------------------------------------------------------


def sparsekd_init(teacher_variables: Mapping[str, Any], student_variables: Mapping[str, Any],
                  teacher_model_cfg: Any, student_model_cfg: Any) -> Tuple[Dict[str, Any], Dict[str, int]]:
  """SparseKD teacher-guided init of a student's variables {"params", "batch_stats"?}."""
  segs = tgi_segments(teacher_model_cfg, student_model_cfg)
  out, counts = {}, {}
  for col in ("params", "batch_stats"):
    if col in student_variables and student_variables[col]:
      out[col], c = teacher_guided_init(teacher_variables.get(col, {}), student_variables[col], segs)
      for k, v in c.items():
        counts[k] = counts.get(k, 0) + v
    elif col in student_variables:
      out[col] = student_variables[col]
  return out, counts


class SparseKDOptions(NamedTuple):
  """The training-side SparseKD knobs of `config.distill.baseline` (see `sparsekd_options`).

  tgi: apply `sparsekd_init` to the student's initial variables. label_kd_thresh: per-class score
  thresholds of label KD (None = off). gt_iou_thresh: teacher boxes overlapping a real same-class
  GT by more than this BEV IoU are not added (None = keep them, SparseKD's literal rule).
  """
  tgi: bool
  label_kd_thresh: Optional[Tuple[float, ...]]
  gt_iou_thresh: Optional[float]


def sparsekd_options(config: Any) -> SparseKDOptions:
  """Reads `sparsekd_tgi`, `sparsekd_label_kd`, `sparsekd_score_thresh` (a float or one value per
  class) and the optional `sparsekd_label_gt_iou` (default 0.1; a value >= 1 or < 0 = no check)."""
  b = config.distill.baseline
  num_classes = len(config.data.class_names)
  thr = None
  if bool(knob(b, "sparsekd_label_kd")):
    raw = knob(b, "sparsekd_score_thresh")
    vals = [float(raw)] if np.ndim(raw) == 0 else [float(v) for v in raw]
    if len(vals) == 1:
      vals = vals * num_classes
    if len(vals) != num_classes:
      raise ValueError(f"sparsekd_score_thresh has {len(vals)} values for {num_classes} classes")
    thr = tuple(vals)
  iou = knob(b, "sparsekd_label_gt_iou")
  iou = None if iou is None or not 0.0 <= float(iou) < 1.0 else float(iou)
  return SparseKDOptions(bool(knob(b, "sparsekd_tgi")), thr, iou)


def label_kd_transform(teacher_decode: Optional[Callable],
                       label_kd_thresh: Optional[Union[float, Sequence[float]]] = None,
                       label_kd_gt_iou: Optional[float] = None) -> Optional[Callable]:
  """SparseKD label KD as a `KDMethod.batch_transform` (None when `label_kd_thresh` is None): the
  student's detection targets also contain the teacher's confident decoded boxes
  (`merge_teacher_labels`, skipping those over `label_kd_gt_iou` BEV IoU with a same-class GT); the
  KD masks keep the real GT. Metric `kd_label_boxes` = teacher boxes added to the batch."""
  if label_kd_thresh is None:
    return None
  if teacher_decode is None:
    raise ValueError("SparseKD label KD needs the teacher's decode")

  def transform(batch: Mapping[str, Array], teacher_out: DetectorOutput):
    dets = teacher_decode(teacher_out)
    boxes, labels, mask = merge_teacher_labels(batch["gt_boxes"], batch["gt_labels"], batch["gt_mask"],
                                               dets.boxes, dets.scores, dets.labels, dets.mask,
                                               label_kd_thresh, label_kd_gt_iou)
    s_batch = dict(batch)
    s_batch.update(gt_boxes=boxes, gt_labels=labels, gt_mask=mask)
    return s_batch, {"kd_label_boxes": jnp.sum(mask) - jnp.sum(batch["gt_mask"])}

  return transform
