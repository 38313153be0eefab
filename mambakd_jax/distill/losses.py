"""The paper's distillation losses (§III-D): box-aware Mamba feature KD and head KD.

Box-aware feature KD:

  L_KD^Mamba = 1/|I_common| * sum_{i in I_common} || F_T[i, :] - phi(F_S[i, :]) ||_2^2

where I_common = I_T ∩ I_S are the voxel coordinates that are valid in both the teacher and the
(projected) student voxel sets and, when box-aware, whose cells overlap the union of the sample's GT
boxes (`voxels_in_boxes`). Voxels are matched by coordinates (batch, z, y, x), not by row: the two
sets can differ because voxel diffusion generates different voxels. The loss is 0 (not NaN) when I_common is empty.
`config.distill.feature_reduce = "mean"` (the default) divides it by the channel count C as well; "sum" is the
equation as printed (see `box_aware_feature_kd` for why the default is the mean).

Head KD (L_KD^head = w_cls L_cls + w_reg L_reg + w_hm L_hm, weights `config.distill.head_weights`):
  * hm: mean squared difference of the sigmoid heatmaps (dense, every cell and class);
  * cls / reg: each student proposal is matched to the teacher proposal of highest rotated BEV IoU
    (TransFusion; pairs with IoU <= `min_iou` are ignored); cls is the mean squared difference of the
    class sigmoids, reg the mean squared difference of the 10-d box codes (each averaged over matched
    queries and channels);
  * CenterHead (`center_kd`): the same two terms read from the dense class / regression maps at the
    GT-centre cells. Teacher terms carry no gradient.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp

from mambakd_jax.ops.boxes import rotated_iou_bev
from mambakd_jax.ops.sparse import key_space, linear_key
from mambakd_jax.ops.voxels import SparseVoxels

_SENTINEL = jnp.iinfo(jnp.int32).max


def level_voxel_size(base_voxel_size: Sequence[float], base_shape_zyx: Sequence[int],
                     level_shape_zyx: Sequence[int]) -> Tuple[float, float, float]:
  """Voxel size (x, y, z) of a downsampled grid: base size times the per-axis stride.

  The stride of an axis is round(base / level) (grids are downsampled with ceil division).
  """
  if len(base_voxel_size) != 3 or len(base_shape_zyx) != 3 or len(level_shape_zyx) != 3:
    raise ValueError("voxel size and both shapes need 3 entries")
  out = []
  for axis_xyz in range(3):
    zyx = 2 - axis_xyz
    stride = max(1, int(round(base_shape_zyx[zyx] / max(level_shape_zyx[zyx], 1))))
    out.append(float(base_voxel_size[axis_xyz]) * stride)
  return tuple(out)


def voxel_centres(coords: jax.Array, voxel_size: Sequence[float], pc_range: Sequence[float]) -> jax.Array:
  """(N, 3) metric xyz centres of (N, 4) (batch, z, y, x) voxel coords: (idx + 0.5) * size + pc_min."""
  size = jnp.asarray(voxel_size, jnp.float32)
  lo = jnp.asarray(pc_range[:3], jnp.float32)
  xyz = coords[:, jnp.array([3, 2, 1])].astype(jnp.float32)
  return (xyz + 0.5) * size + lo


def cells_overlap_boxes(lo: jax.Array, size: jax.Array, boxes: jax.Array,
                        box_mask: Optional[jax.Array] = None) -> jax.Array:
  """(N, M) bool: the axis-aligned cell n and the rotated box m overlap with positive volume.

  lo: (N, 3) cell minimum corners, size: (3,) cell size (x, y, z), boxes: (M, 7+) with z = box centre.
  BEV: separating axis theorem for the cell square and the rotated footprint; the candidate axes are
  the edge normals of both rectangles (x, y and the box's heading and its normal). The two overlap
  with positive area iff on every axis the centre distance is below the sum of the projected
  half-extents. z: the open intervals of the cell and of the box intersect. Touching is not overlap.
  """
  half = 0.5 * size
  d = (lo[:, None, :2] + half[:2]) - boxes[None, :, :2]        # (N, M, 2) cell centre - box centre
  c, s = jnp.cos(boxes[None, :, 6]), jnp.sin(boxes[None, :, 6])
  ac, as_ = jnp.abs(c), jnp.abs(s)
  hx, hy = 0.5 * boxes[None, :, 3], 0.5 * boxes[None, :, 4]
  overlap = ((jnp.abs(d[..., 0]) < half[0] + hx * ac + hy * as_)                      # cell x axis
             & (jnp.abs(d[..., 1]) < half[1] + hx * as_ + hy * ac)                    # cell y axis
             & (jnp.abs(c * d[..., 0] + s * d[..., 1]) < hx + half[0] * ac + half[1] * as_)    # heading
             & (jnp.abs(-s * d[..., 0] + c * d[..., 1]) < hy + half[0] * as_ + half[1] * ac))  # normal
  zb = boxes[None, :, 2]
  hz = 0.5 * boxes[None, :, 5]
  overlap = overlap & (lo[:, None, 2] < zb + hz) & (zb - hz < lo[:, None, 2] + size[2])
  if box_mask is not None:
    overlap = overlap & box_mask[None, :]
  return overlap


def voxels_in_boxes(voxels: SparseVoxels, gt_boxes: jax.Array, gt_mask: jax.Array,
                    voxel_size: Sequence[float], pc_range: Sequence[float]) -> jax.Array:
  """(N,) bool: valid voxel whose cell overlaps one of its own sample's (unmasked) GT boxes.

  The cell of voxel (b, z, y, x) is [idx * size + pc_min, (idx + 1) * size + pc_min) per axis, with
  `voxel_size` the cell size at the voxels' level (base size times the level's stride, see
  `level_voxel_size`). A voxel belongs to a box when its cell's BEV square overlaps the rotated box
  footprint and its z-extent overlaps the box's z-extent (`cells_overlap_boxes`): at coarse levels
  a cell can be larger than the box (the final nuScenes level has 4 m z cells), so its centre need
  not lie inside the boxes it covers.

  gt_boxes: (B, M, 7+) with z = box centre; gt_mask: (B, M).
  """
  if gt_boxes.ndim != 3 or gt_boxes.shape[-1] < 7 or gt_mask.shape != gt_boxes.shape[:2]:
    raise ValueError(f"gt_boxes must be (B, M, 7+) and gt_mask (B, M); got {gt_boxes.shape}, {gt_mask.shape}")
  if gt_boxes.shape[0] != voxels.batch_size:
    raise ValueError(f"gt_boxes batch {gt_boxes.shape[0]} != voxels.batch_size {voxels.batch_size}")
  if len(voxel_size) != 3 or len(pc_range) < 3:
    raise ValueError(f"voxel_size needs 3 entries and pc_range at least 3; got {voxel_size}, {pc_range}")
  size = jnp.asarray(voxel_size, jnp.float32)
  lo = voxels.coords[:, jnp.array([3, 2, 1])].astype(jnp.float32) * size + jnp.asarray(pc_range[:3], jnp.float32)
  boxes = gt_boxes[..., :7].astype(jnp.float32)
  batch = voxels.coords[:, 0]
  inside = jnp.zeros(voxels.mask.shape, bool)
  for b in range(voxels.batch_size):   # static, small: one (N, M) test per sample
    hit = jnp.any(cells_overlap_boxes(lo, size, boxes[b], gt_mask[b]), axis=1)
    inside = inside | (hit & (batch == b))
  return inside & voxels.mask


def match_voxels(teacher_coords: jax.Array, teacher_sel: jax.Array, student_coords: jax.Array,
                 student_sel: jax.Array, spatial_shape: Sequence[int], batch_size: int
                 ) -> Tuple[jax.Array, jax.Array]:
  """For each student row, the teacher row with the same coordinates among selected rows.

  Sorted linear keys of the selected teacher rows + searchsorted.
  Returns (index (Ns,) int32 into the teacher rows, matched (Ns,) bool). Unmatched rows get index 0.
  """
  key_space(spatial_shape, batch_size)   # raises if the keys would overflow int32
  tk = jnp.where(teacher_sel, linear_key(teacher_coords, spatial_shape), _SENTINEL)
  sk = linear_key(student_coords, spatial_shape)
  order = jnp.argsort(tk)
  sorted_k = tk[order]
  pos = jnp.clip(jnp.searchsorted(sorted_k, sk), 0, tk.shape[0] - 1)
  matched = student_sel & (sorted_k[pos] == sk)
  idx = jnp.where(matched, order[pos], 0).astype(jnp.int32)
  return idx, matched


def box_aware_feature_kd(teacher: SparseVoxels, student_projected: SparseVoxels, gt_boxes: jax.Array,
                         gt_mask: jax.Array, voxel_size: Sequence[float], pc_range: Sequence[float],
                         box_aware: bool = True, reduce: str = "sum") -> Tuple[jax.Array, jax.Array]:
  """L_KD^Mamba and |I_common|.

  reduce (`config.distill.feature_reduce`): "sum" = sum of the squared differences over the C channels,
  divided by |I_common|, i.e. the squared L2 norm of the equation printed in the paper (§III-D);
  "mean" = also divided by C (the mean over voxels and channels, as `torch.nn.functional.mse_loss`
  over the selected voxels), C times smaller. This function defaults to the printed equation;
  `config.distill.feature_reduce` defaults to "mean": in the 3-seed demo experiment (docs/results.md,
  student-h, 200 steps, the shipped teacher) "mean" beat the student without KD on mAP in every seed
  (8.91 +- 1.89 vs 5.63 +- 2.38) while "sum" lost one seed (8.06 +- 1.01); with "sum" the feature term
  stays ~5x the detection loss to the end of training, with "mean" (C = 32) it is below it. "sum" gave
  the higher NDS (15.10 vs 13.48, no KD 13.48).

  Args:
    teacher: teacher voxels (Nt, C_T) of the distilled backbone level (no gradient flows into it).
    student_projected: student voxels of the same level with features already mapped by phi to C_T.
    gt_boxes: (B, M, 7+) GT boxes; gt_mask: (B, M).
    voxel_size: (x, y, z) metric size of one voxel at this level; pc_range: 6 floats.
    box_aware: False = all common valid voxels (the "naive" variant).
    reduce: "sum" | "mean" over channels (see above).
  Returns:
    (loss () float32, num_common () int32).
  """
  if reduce not in ("sum", "mean"):
    raise ValueError(f"feature reduce must be 'sum' or 'mean', got {reduce!r}")
  if teacher.num_channels != student_projected.num_channels:
    raise ValueError(f"projected student width {student_projected.num_channels} != teacher width "
                     f"{teacher.num_channels}; project the student features with phi first")
  if tuple(teacher.spatial_shape) != tuple(student_projected.spatial_shape):
    raise ValueError(f"teacher grid {teacher.spatial_shape} != student grid {student_projected.spatial_shape}")
  if teacher.batch_size != student_projected.batch_size:
    raise ValueError(f"teacher batch {teacher.batch_size} != student batch {student_projected.batch_size}")
  if box_aware:
    t_sel = voxels_in_boxes(teacher, gt_boxes, gt_mask, voxel_size, pc_range)
    s_sel = voxels_in_boxes(student_projected, gt_boxes, gt_mask, voxel_size, pc_range)
  else:
    t_sel, s_sel = teacher.mask, student_projected.mask
  idx, matched = match_voxels(teacher.coords, t_sel, student_projected.coords, s_sel,
                              teacher.spatial_shape, teacher.batch_size)
  ft = jax.lax.stop_gradient(teacher.features)[idx].astype(jnp.float32)
  fs = student_projected.features.astype(jnp.float32)
  sq = jnp.sum(jnp.square(ft - fs), axis=-1)
  if reduce == "mean":
    sq = sq / ft.shape[-1]
  count = jnp.sum(matched.astype(jnp.int32))
  loss = jnp.sum(jnp.where(matched, sq, 0.0)) / jnp.maximum(count, 1).astype(jnp.float32)
  return loss, count


def heatmap_kd(teacher_logits: jax.Array, student_logits: jax.Array) -> jax.Array:
  """Dense heatmap KD: mean over (B, H, W, K) of (sigmoid(s) - sigmoid(t))^2."""
  if teacher_logits.shape != student_logits.shape:
    raise ValueError(f"heatmap shapes differ: teacher {teacher_logits.shape}, student {student_logits.shape}")
  t = jax.nn.sigmoid(jax.lax.stop_gradient(teacher_logits).astype(jnp.float32))
  s = jax.nn.sigmoid(student_logits.astype(jnp.float32))
  return jnp.mean(jnp.square(s - t))


def match_by_iou(teacher_boxes: jax.Array, student_boxes: jax.Array, teacher_mask: Optional[jax.Array] = None,
                 student_mask: Optional[jax.Array] = None, min_iou: float = 0.0
                 ) -> Tuple[jax.Array, jax.Array, jax.Array]:
  """Per sample, each student box's highest-BEV-IoU teacher box.

  teacher_boxes (B, Qt, 7+), student_boxes (B, Qs, 7+). Returns (index (B, Qs) int32,
  matched (B, Qs) bool: best IoU > min_iou and both valid, best IoU (B, Qs)).
  """
  if teacher_boxes.ndim != 3 or student_boxes.ndim != 3:
    raise ValueError(f"boxes must be (B, Q, 7+); got {teacher_boxes.shape}, {student_boxes.shape}")
  tb = jax.lax.stop_gradient(teacher_boxes).astype(jnp.float32)
  sb = jax.lax.stop_gradient(student_boxes).astype(jnp.float32)
  iou = jax.vmap(rotated_iou_bev)(sb, tb)                      # (B, Qs, Qt)
  if teacher_mask is not None:
    iou = jnp.where(teacher_mask[:, None, :], iou, -1.0)
  best = jnp.argmax(iou, axis=-1).astype(jnp.int32)
  best_iou = jnp.max(iou, axis=-1)
  matched = best_iou > min_iou
  if student_mask is not None:
    matched = matched & student_mask
  return best, matched, best_iou


def query_kd(teacher_logits: jax.Array, teacher_codes: jax.Array, student_logits: jax.Array,
             student_codes: jax.Array, index: jax.Array, matched: jax.Array) -> Dict[str, jax.Array]:
  """cls / reg KD over matched queries.

  teacher_logits (B, Qt, K), teacher_codes (B, Qt, D), student_* (B, Qs, K / D), index (B, Qs) into Qt,
  matched (B, Qs). Returns {"cls", "reg", "num_matched"}; 0 when nothing matched.
  """
  if teacher_logits.shape[-1] != student_logits.shape[-1] or teacher_codes.shape[-1] != student_codes.shape[-1]:
    raise ValueError(f"query channel mismatch: logits {teacher_logits.shape} vs {student_logits.shape}, "
                     f"codes {teacher_codes.shape} vs {student_codes.shape}")
  take = lambda x: jnp.take_along_axis(jax.lax.stop_gradient(x), index[..., None], axis=1)
  tl, tc = take(teacher_logits.astype(jnp.float32)), take(teacher_codes.astype(jnp.float32))
  m = matched.astype(jnp.float32)
  n = jnp.maximum(jnp.sum(m), 1.0)
  cls_sq = jnp.mean(jnp.square(jax.nn.sigmoid(student_logits.astype(jnp.float32)) - jax.nn.sigmoid(tl)), -1)
  reg_sq = jnp.mean(jnp.square(student_codes.astype(jnp.float32) - tc), -1)
  return {"cls": jnp.sum(cls_sq * m) / n, "reg": jnp.sum(reg_sq * m) / n,
          "num_matched": jnp.sum(matched.astype(jnp.int32))}


def bev_cell_size(pc_range: Sequence[float], height: int, width: int) -> Tuple[float, float]:
  """Metric size (cell_x, cell_y) of one cell of a (H, W) BEV map covering `pc_range`."""
  if len(pc_range) != 6:
    raise ValueError(f"point_cloud_range must have 6 values, got {len(pc_range)}")
  return ((pc_range[3] - pc_range[0]) / width, (pc_range[4] - pc_range[1]) / height)


def gt_centre_cells(gt_boxes: jax.Array, gt_mask: jax.Array, height: int, width: int,
                    pc_range: Sequence[float]) -> Tuple[jax.Array, jax.Array, jax.Array]:
  """Integer BEV cell of every GT centre on a (H, W) map covering `pc_range`.

  Args:
    gt_boxes: (B, M, >=2) metric boxes. gt_mask: (B, M) bool.
  Returns:
    (cx (B, M) int32, cy (B, M) int32, valid (B, M) bool): valid = real box whose centre lies on
    the map (invalid cells are 0). The flat index of a valid centre is cy * W + cx.
  """
  cell_x, cell_y = bev_cell_size(pc_range, height, width)
  cx = jnp.floor((gt_boxes[..., 0] - pc_range[0]) / cell_x).astype(jnp.int32)
  cy = jnp.floor((gt_boxes[..., 1] - pc_range[1]) / cell_y).astype(jnp.int32)
  valid = gt_mask & (cx >= 0) & (cx < width) & (cy >= 0) & (cy < height)
  return jnp.where(valid, cx, 0), jnp.where(valid, cy, 0), valid


def center_kd(teacher_heatmap: jax.Array, teacher_dense: jax.Array, student_heatmap: jax.Array,
              student_dense: jax.Array, cells: jax.Array, valid: jax.Array) -> Dict[str, jax.Array]:
  """CenterHead cls / reg KD at the GT-centre cells.

  heatmaps (B, H, W, K) logits, dense (B, H, W, D) regression maps, cells / valid (B, M).
  cls: mean over classes of (sigmoid(s) - sigmoid(t))^2; reg: mean over D of (s - t)^2; both averaged
  over valid GT centres (0 when none).
  """
  if teacher_heatmap.shape != student_heatmap.shape or teacher_dense.shape != student_dense.shape:
    raise ValueError(f"CenterHead map shapes differ: {teacher_heatmap.shape}/{teacher_dense.shape} vs "
                     f"{student_heatmap.shape}/{student_dense.shape}")
  b, h, w, k = teacher_heatmap.shape
  gather = lambda x: jnp.take_along_axis(x.reshape(b, h * w, x.shape[-1]).astype(jnp.float32),
                                         cells[..., None], axis=1)
  tl, td = gather(jax.lax.stop_gradient(teacher_heatmap)), gather(jax.lax.stop_gradient(teacher_dense))
  sl, sd = gather(student_heatmap), gather(student_dense)
  m = valid.astype(jnp.float32)
  n = jnp.maximum(jnp.sum(m), 1.0)
  cls = jnp.sum(jnp.mean(jnp.square(jax.nn.sigmoid(sl) - jax.nn.sigmoid(tl)), -1) * m) / n
  reg = jnp.sum(jnp.mean(jnp.square(sd - td), -1) * m) / n
  return {"cls": cls, "reg": reg, "num_matched": jnp.sum(valid.astype(jnp.int32))}
