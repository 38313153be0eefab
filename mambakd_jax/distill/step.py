"""The paper's Mamba adaptive distillation: L = L_gt + alpha * L_KD^Mamba + beta * L_KD^head.

`paper_method` is this loss as a `train.step.KDMethod` (registry name "ours"); `train.step.make_step`
turns it into the jitted step. The teacher runs in **eval mode** (`train=False`: BatchNorm running
statistics, no drop-path) on the same batch and its outputs are wrapped in `stop_gradient`. The
student runs in train mode; the projector phi's parameters are part of the student train state
(`state.params = {"detector": ..., "projector": ...}`), so one optimizer updates both.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import jax
import jax.numpy as jnp

from mambakd_jax.distill import losses as kdl
from mambakd_jax.models.outputs import DetectorOutput, select_level
from mambakd_jax.train.step import KDMethod


@dataclasses.dataclass(frozen=True)
class DistillSpec:
  """Static settings of the KD losses (from config.distill and config.data / config.model). The
  geometry (voxel_size, point_cloud_range) has no default: it is the data's."""

  voxel_size: Tuple[float, float, float]
  point_cloud_range: Tuple[float, ...]
  alpha: float = 1.0
  beta: float = 0.5
  box_aware: bool = True
  feature_source: str = "final"
  feature_reduce: str = "mean"
  head_weights: Tuple[Tuple[str, float], ...] = (("cls", 1.0), ("reg", 1.0), ("hm", 1.0))
  box_source: str = "gt"
  teacher_box_score: float = 0.3
  head_type: str = "transfusion"
  head_stride: float = 2.0
  min_iou: float = 0.0

  @classmethod
  def from_config(cls, config) -> "DistillSpec":
    k = config.distill
    return cls(alpha=float(k.alpha), beta=float(k.beta), box_aware=bool(k.box_aware),
               feature_source=str(k.feature_source), feature_reduce=str(k.feature_reduce),
               head_weights=tuple(sorted((str(a), float(b)) for a, b in dict(k.head_weights).items())),
               box_source=str(k.box_source), teacher_box_score=float(k.teacher_box_score),
               voxel_size=tuple(float(v) for v in config.data.voxel_size),
               point_cloud_range=tuple(float(v) for v in config.data.point_cloud_range),
               head_type=str(config.model.head.type), head_stride=float(config.model.head.feature_map_stride))

  def base_shape(self) -> Tuple[int, int, int]:
    """(Z, Y, X) of the input voxel grid."""
    r, v = self.point_cloud_range, self.voxel_size
    return tuple(int(round((r[3 + a] - r[a]) / v[a])) for a in (2, 1, 0))


BOX_SOURCES = ("gt", "teacher", "union")


def kd_regions(spec: DistillSpec, batch: Mapping[str, jax.Array], teacher_dets=None) -> Tuple[jax.Array, jax.Array]:
  """(boxes (B, M', 9), mask (B, M')) that define the box-aware KD regions, by `spec.box_source`:
  "gt" the labelled boxes (the paper); "teacher" the frozen teacher's detections scoring at least
  `spec.teacher_box_score` (so frames without labels can be distilled; the paper names its reliance
  on GT boxes as a limitation); "union" both (M' = M + K)."""
  if spec.box_source not in BOX_SOURCES:
    raise ValueError(f"distill.box_source must be one of {BOX_SOURCES}, got {spec.box_source!r}")
  gt_boxes, gt_mask = batch["gt_boxes"], batch["gt_mask"]
  if spec.box_source == "gt":
    return gt_boxes, gt_mask
  if teacher_dets is None:
    raise ValueError(f"distill.box_source={spec.box_source!r} needs the teacher's detections (teacher_decode)")
  t_boxes = jax.lax.stop_gradient(teacher_dets.boxes).astype(gt_boxes.dtype)
  t_mask = teacher_dets.mask & (jax.lax.stop_gradient(teacher_dets.scores) >= spec.teacher_box_score)
  if spec.box_source == "teacher":
    return t_boxes, t_mask
  return jnp.concatenate([gt_boxes, t_boxes], axis=1), jnp.concatenate([gt_mask, t_mask], axis=1)


def kd_losses(spec: DistillSpec, projector, projector_params, teacher_out: DetectorOutput,
              student_out: DetectorOutput, batch: Mapping[str, jax.Array], train: bool = True,
              rng: Optional[jax.Array] = None, teacher_dets=None) -> Dict[str, jax.Array]:
  """All KD terms: kd_feat (L_KD^Mamba), kd_hm / kd_cls / kd_reg, kd_head (weighted sum), counts.
  `teacher_dets`: the teacher's decoded Detections, needed when spec.box_source is not "gt"."""
  t_vox = select_level(teacher_out, spec.feature_source)
  s_vox = select_level(student_out, spec.feature_source)
  rngs = {"dropout": rng} if (train and rng is not None) else {}
  proj = projector.apply({"params": projector_params}, s_vox, train, rngs=rngs)
  vsize = kdl.level_voxel_size(spec.voxel_size, spec.base_shape(), t_vox.spatial_shape)
  r_boxes, r_mask = kd_regions(spec, batch, teacher_dets)
  feat, n_common = kdl.box_aware_feature_kd(t_vox, proj, r_boxes, r_mask, vsize,
                                            spec.point_cloud_range, spec.box_aware, spec.feature_reduce)
  th, sh = teacher_out.head, student_out.head
  hm = kdl.heatmap_kd(th.heatmap, sh.heatmap)
  if spec.head_type == "center" and getattr(th, "dense_boxes", None) is not None:
    # CenterHead: class and regression maps compared at the GT-centre cells.
    _, h, w, _ = th.heatmap.shape
    cx, cy, valid = kdl.gt_centre_cells(batch["gt_boxes"], batch["gt_mask"], h, w, spec.point_cloud_range)
    cells = cy * w + cx
    q = kdl.center_kd(th.heatmap, th.dense_boxes, sh.heatmap, sh.dense_boxes, cells, valid)
  else:
    # TransFusion: each student proposal vs the teacher proposal of highest BEV IoU.
    from mambakd_jax.models.heads.targets import decode_boxes
    dec = lambda codes: decode_boxes(codes, spec.point_cloud_range, spec.voxel_size, spec.head_stride)
    idx, matched, _ = kdl.match_by_iou(dec(th.query_boxes), dec(sh.query_boxes), None, None, spec.min_iou)
    q = kdl.query_kd(th.query_logits, th.query_boxes, sh.query_logits, sh.query_boxes, idx, matched)
  w = dict(spec.head_weights)
  head = w.get("cls", 1.0) * q["cls"] + w.get("reg", 1.0) * q["reg"] + w.get("hm", 1.0) * hm
  return {"kd_feat": feat, "kd_num_common": n_common, "kd_hm": hm, "kd_cls": q["cls"], "kd_reg": q["reg"],
          "kd_num_matched": q["num_matched"], "kd_head": head}


def paper_method(projector, spec: DistillSpec, teacher_decode: Optional[Callable] = None) -> KDMethod:
  """The paper's KD as a `KDMethod`: L_KD = alpha * L_KD^Mamba + beta * L_KD^head, the projector phi's
  params under state.params["projector"]. `teacher_decode` (the teacher's `ModelFns.decode`) is needed
  when spec.box_source is "teacher" or "union"."""
  if spec.box_source not in BOX_SOURCES:
    raise ValueError(f"distill.box_source must be one of {BOX_SOURCES}, got {spec.box_source!r}")
  if spec.box_source != "gt" and teacher_decode is None:
    raise ValueError(f"distill.box_source={spec.box_source!r} needs teacher_decode")

  def init(rng, student_out: DetectorOutput, teacher_out: DetectorOutput, batch) -> Any:
    vox = select_level(student_out, spec.feature_source)
    return projector.init({"params": rng, "dropout": rng}, vox, False)["params"]

  def loss(params, student_out: DetectorOutput, teacher_out: DetectorOutput, batch, rng=None):
    t_dets = teacher_decode(teacher_out) if spec.box_source != "gt" else None
    kd = kd_losses(spec, projector, params, teacher_out, student_out, batch, True, rng, t_dets)
    return spec.alpha * kd["kd_feat"] + spec.beta * kd["kd_head"], kd

  return KDMethod(name="ours", param_key="projector", init=init, loss=loss)


def build(config, teacher_fns, teacher_out_shape) -> KDMethod:
  """`paper_method` configured by `config.distill` / `config.model`; the projector's output width is
  the teacher's at the distilled level (`teacher_out_shape`: the teacher's outputs, e.g. from
  `jax.eval_shape`)."""
  from mambakd_jax.distill import projectors
  spec = DistillSpec.from_config(config)
  width = select_level(teacher_out_shape, spec.feature_source).num_channels
  proj = projectors.make_projector(str(config.distill.projector), width, config.model, spec.feature_source)
  return paper_method(proj, spec, teacher_fns.decode if spec.box_source != "gt" else None)
