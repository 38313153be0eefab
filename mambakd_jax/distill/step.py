"""The jitted Mamba adaptive distillation step: L = L_gt + alpha * L_KD^Mamba + beta * L_KD^head.

The teacher runs in **eval mode** (`train=False`: BatchNorm running statistics, no drop-path) on the same
batch, and its outputs are wrapped in `stop_gradient`; its variables are an argument of the step, never
updated. The student runs in train mode; the projector phi's parameters are part of the student train
state (`state.params = {"detector": ..., "projector": ...}`), so one optimizer updates both.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import jax
import jax.numpy as jnp

from mambakd_jax.distill import losses as kdl
from mambakd_jax.models.outputs import DetectorOutput, select_level
from mambakd_jax.train.state import TrainState, global_norm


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
  feature_reduce: str = "sum"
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
               feature_source=str(k.feature_source), feature_reduce=str(k.get("feature_reduce", "sum")),
               head_weights=tuple(sorted((str(a), float(b)) for a, b in dict(k.head_weights).items())),
               box_source=str(k.get("box_source", "gt")), teacher_box_score=float(k.get("teacher_box_score", 0.3)),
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
    cells, valid = kdl.gt_centre_cells(batch["gt_boxes"], batch["gt_mask"], h, w, spec.point_cloud_range,
                                       spec.voxel_size, spec.head_stride)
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


def init_projector(projector, student_apply: Callable, student_variables, batch, rng: jax.Array,
                   feature_source: str = "final") -> Any:
  """Initial projector params, from the student's voxel set on an example batch."""
  out, _ = student_apply(student_variables, batch, False, rng)
  return projector.init({"params": rng, "dropout": rng}, select_level(out, feature_source), False)["params"]


def teacher_forward(teacher_fns) -> Callable:
  """teacher_forward(teacher_variables, batch) -> the frozen teacher's DetectorOutput (eval mode,
  gradients stopped). Jit it on its own: the KD step then compiles only the student's side."""

  def fwd(teacher_variables, batch: Dict[str, jax.Array]) -> DetectorOutput:
    t_out, _ = teacher_fns.apply(teacher_variables, batch, False, None)
    return jax.tree.map(jax.lax.stop_gradient, t_out)

  return fwd


def make_distill_step_on_outputs(student_fns, projector, spec: DistillSpec,
                                 lr_fn: Optional[Callable] = None,
                                 teacher_decode: Optional[Callable] = None) -> Callable:
  """step(student_state, teacher_out, batch) -> (student_state, metrics), with `teacher_out` from
  `teacher_forward` on the same batch; jit it. `teacher_decode` (the teacher's `ModelFns.decode`)
  is needed when spec.box_source is "teacher" or "union"."""
  if spec.box_source not in BOX_SOURCES:
    raise ValueError(f"distill.box_source must be one of {BOX_SOURCES}, got {spec.box_source!r}")
  if spec.box_source != "gt" and teacher_decode is None:
    raise ValueError(f"distill.box_source={spec.box_source!r} needs teacher_decode")

  def step(state: TrainState, t_out: DetectorOutput, batch: Dict[str, jax.Array]):
    rng, step_rng = jax.random.split(state.rng)
    t_out = jax.tree.map(jax.lax.stop_gradient, t_out)
    t_dets = teacher_decode(t_out) if spec.box_source != "gt" else None
    p_rng = jax.random.fold_in(step_rng, 101)

    def loss_of(params):
      s_out, bs = student_fns.apply({"params": params["detector"], "batch_stats": state.batch_stats}, batch,
                                    True, step_rng)
      l_gt, gt_metrics = student_fns.loss(s_out, batch)
      kd = kd_losses(spec, projector, params["projector"], t_out, s_out, batch, True, p_rng, t_dets)
      total = l_gt + spec.alpha * kd["kd_feat"] + spec.beta * kd["kd_head"]
      return total, (gt_metrics, kd, l_gt, bs)

    (loss, (gt_metrics, kd, l_gt, bs)), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
    new = state.apply_gradients_if_finite(grads, loss, bs, rng)
    metrics = dict(gt_metrics)
    metrics.update(kd)
    metrics.update(loss=loss, loss_gt=l_gt, grad_norm=global_norm(grads),
                   grad_norm_projector=global_norm(grads["projector"]),
                   nonfinite_in_row=new.nonfinite_in_row, nonfinite_total=new.nonfinite_total)
    if lr_fn is not None:
      metrics["lr"] = lr_fn(state.step)
    return new, metrics

  return step


def make_distill_step(student_fns, teacher_fns, projector, spec: DistillSpec,
                      lr_fn: Optional[Callable] = None) -> Callable:
  """distill_step(student_state, teacher_variables, batch) -> (student_state, metrics): the teacher
  forward and the student step in one function (one executable when jitted). The training
  pipeline jits the two halves separately (`teacher_forward`, `make_distill_step_on_outputs`)."""
  fwd = teacher_forward(teacher_fns)
  on_outputs = make_distill_step_on_outputs(student_fns, projector, spec, lr_fn,
                                            teacher_fns.decode if spec.box_source != "gt" else None)

  def distill_step(state: TrainState, teacher_variables, batch: Dict[str, jax.Array]):
    return on_outputs(state, fwd(teacher_variables, batch), batch)

  return distill_step


def distill_step(student_state: TrainState, teacher_variables, batch, *, student_fns, teacher_fns, projector,
                 spec: DistillSpec):
  """Un-jitted functional form (the contract's name); prefer `jax.jit(make_distill_step(...))`."""
  return make_distill_step(student_fns, teacher_fns, projector, spec)(student_state, teacher_variables, batch)
