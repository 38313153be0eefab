"""The one training step: a detector trained alone, or distilled from a frozen teacher.

    step = make_step(fns, lr_fn)                  # step(state, batch)
    step = make_step(fns, lr_fn, kd)              # step(state, teacher_out, batch)
    step = make_step(fns, lr_fn, kd, teacher_fns) # step(state, teacher_variables, batch)

`kd` is a `KDMethod` (`mambakd_jax/distill/registry.py` builds one from `config.distill.method`).
With it, `state.params = {"detector": student params, kd.param_key: the method's own params}` and
one optimizer updates both; the loss is `kd.det_loss_weight * L_det + L_KD`. The teacher runs in
eval mode (`teacher_forward`) and its outputs are wrapped in `stop_gradient`; the pipeline jits the
teacher forward and the step separately, so the step's executable holds only the student's side.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import jax

from mambakd_jax.train.state import TrainState, global_norm

Batch = Dict[str, jax.Array]
Metrics = Dict[str, jax.Array]

# Fold-in constant of the KD method's rng (the projector's dropout) from the step rng.
KD_RNG_FOLD = 101


@dataclasses.dataclass(frozen=True)
class KDMethod:
  """A knowledge-distillation method, as the training step sees it.

  name: the `config.distill.method` it was built for.
  param_key: where its own parameters live in `state.params` (next to "detector").
  init(rng, student_out, teacher_out, batch) -> its parameters, from eval-mode outputs of both nets
    on an example batch (`init_kd_params`).
  loss(params, student_out, teacher_out, batch, rng) -> (L_KD, metrics): the weighted KD terms
    added to the detection loss; `rng` is for the method's own randomness (dropout).
  det_loss_weight: the weight of the student's detection loss.
  batch_transform(batch, teacher_out) -> (student batch, metrics), optional: the batch the student
    trains on (e.g. SparseKD's label KD adds the teacher's boxes); the KD loss sees the original.
  init_student(student_variables, teacher_variables) -> student_variables, optional: a
    teacher-dependent initialisation of the student (SparseKD's teacher-guided init).
  """

  name: str
  param_key: str
  init: Callable[..., Any]
  loss: Callable[..., Tuple[jax.Array, Metrics]]
  det_loss_weight: float = 1.0
  batch_transform: Optional[Callable[[Batch, Any], Tuple[Batch, Metrics]]] = None
  init_student: Optional[Callable[[Any, Any], Any]] = None


def teacher_forward(teacher_fns) -> Callable:
  """teacher_forward(teacher_variables, batch) -> the frozen teacher's DetectorOutput (eval mode,
  gradients stopped). Jit it on its own: the KD step then compiles only the student's side."""

  def fwd(teacher_variables, batch: Batch):
    t_out, _ = teacher_fns.apply(teacher_variables, batch, False, None)
    return jax.tree.map(jax.lax.stop_gradient, t_out)

  return fwd


def init_kd_params(kd: KDMethod, student_fns, student_variables, teacher_fns, teacher_variables,
                   batch: Mapping[str, Any], rng: jax.Array) -> Any:
  """The initial parameters of `kd`, from both nets' eval-mode outputs on `batch`. Under
  `models.initialize.fast_init` only what the method's init reads is computed (the paper's
  projector needs only the student's voxels, so the teacher forward is pruned away)."""
  s_out, _ = student_fns.apply(student_variables, batch, False, rng)
  t_out, _ = teacher_fns.apply(teacher_variables, batch, False, rng)
  return kd.init(rng, s_out, jax.lax.stop_gradient(t_out), batch)


def make_step(fns, lr_fn: Optional[Callable] = None, kd: Optional[KDMethod] = None,
              teacher_fns=None) -> Callable:
  """The jittable train step of detector `fns` (a `train.loop.ModelFns`).

  kd None: step(state, batch) -> (state, metrics).
  kd set: step(state, teacher_out, batch), `teacher_out` from `teacher_forward` on the same batch;
  with `teacher_fns` too, step(state, teacher_variables, batch) runs that forward inside (one
  executable when jitted).
  Metrics: the detection loss's metrics, `loss`, `grad_norm`, the non-finite counters, `lr` when
  `lr_fn` is given; with KD also `loss_gt`, `loss_kd`, the method's metrics and
  `grad_norm_<param_key>`.
  """
  if kd is None:
    if teacher_fns is not None:
      raise ValueError("teacher_fns without a KD method")

    def train_step(state: TrainState, batch: Batch):
      rng, step_rng = jax.random.split(state.rng)

      def loss_of(params):
        out, bs = fns.apply({"params": params, "batch_stats": state.batch_stats}, batch, True, step_rng)
        loss, metrics = fns.loss(out, batch)
        return loss, (metrics, bs)

      (loss, (metrics, bs)), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
      new = state.apply_gradients_if_finite(grads, loss, bs, rng)
      metrics = dict(metrics)
      metrics.update(loss=loss, grad_norm=global_norm(grads))
      return new, _finish(metrics, new, state, lr_fn)

    return train_step

  def kd_step(state: TrainState, t_out, batch: Batch):
    rng, step_rng = jax.random.split(state.rng)
    t_out = jax.tree.map(jax.lax.stop_gradient, t_out)
    s_batch, tf_metrics = kd.batch_transform(batch, t_out) if kd.batch_transform is not None else (batch, {})
    kd_rng = jax.random.fold_in(step_rng, KD_RNG_FOLD)

    def loss_of(params):
      s_out, bs = fns.apply({"params": params["detector"], "batch_stats": state.batch_stats}, s_batch,
                            True, step_rng)
      l_gt, gt_metrics = fns.loss(s_out, s_batch)
      l_kd, kd_metrics = kd.loss(params[kd.param_key], s_out, t_out, batch, kd_rng)
      return kd.det_loss_weight * l_gt + l_kd, (gt_metrics, kd_metrics, l_gt, l_kd, bs)

    (loss, (gt_m, kd_m, l_gt, l_kd, bs)), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
    new = state.apply_gradients_if_finite(grads, loss, bs, rng)
    metrics = dict(gt_m)
    metrics.update(kd_m)
    metrics.update(tf_metrics)
    metrics.update({"loss": loss, "loss_gt": l_gt, "loss_kd": l_kd, "grad_norm": global_norm(grads),
                    f"grad_norm_{kd.param_key}": global_norm(grads[kd.param_key])})
    return new, _finish(metrics, new, state, lr_fn)

  if teacher_fns is None:
    return kd_step
  fwd = teacher_forward(teacher_fns)

  def one_function_step(state: TrainState, teacher_variables, batch: Batch):
    return kd_step(state, fwd(teacher_variables, batch), batch)

  return one_function_step


def _finish(metrics: Dict[str, Any], new: TrainState, old: TrainState, lr_fn: Optional[Callable]) -> Metrics:
  metrics.update(nonfinite_in_row=new.nonfinite_in_row, nonfinite_total=new.nonfinite_total)
  if lr_fn is not None:
    metrics["lr"] = lr_fn(old.step)
  return metrics

