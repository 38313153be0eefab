"""The jitted train step and the resumable training loop (shared by plain training and distillation).

Determinism / resume: the batch of global step `s` is a pure function of (data seed, s): the epoch's
sample order is `np.random.default_rng([seed, epoch]).permutation(n)` and augmentation draws from
`np.random.default_rng([seed, epoch, s])`. The data-iterator position saved in each checkpoint is
therefore the next step index (plus the seed and epoch length, which are checked on restore). The model
RNG lives in the train state and is split once per step. A run killed at any point and resumed ends
with the same parameters as an uninterrupted one.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import math
import os
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mambakd_jax.train import logging as tlog
from mambakd_jax.train import sharding
from mambakd_jax.train.checkpoint import Checkpointer
from mambakd_jax.train.optim import make_optimizer, onecycle_lr
from mambakd_jax.train.state import TrainState, global_norm

RNG_NAMES = ("dropout", "drop_path")


@dataclasses.dataclass(frozen=True)
class ModelFns:
  """How the loop talks to a detector.

  init(rng, batch) -> variables {"params", "batch_stats"?}.
  apply(variables, batch, train, rng) -> (DetectorOutput, new_batch_stats).
  loss(outputs, batch) -> (scalar loss, metrics dict).
  decode(outputs) -> Detections (optional; evaluation / predict).
  """

  init: Callable
  apply: Callable
  loss: Callable
  decode: Optional[Callable] = None


def flax_apply(module) -> Callable:
  """`apply` for a flax module `__call__(batch, train)` with an optional `batch_stats` collection."""

  def apply(variables, batch, train: bool, rng):
    if train:
      rngs = {name: jax.random.fold_in(rng, i) for i, name in enumerate(RNG_NAMES)}
      out, upd = module.apply(variables, batch, train=True, mutable=["batch_stats"], rngs=rngs)
      return out, upd.get("batch_stats", variables.get("batch_stats", {}))
    return module.apply(variables, batch, train=False), variables.get("batch_stats", {})

  return apply


def detector_fns(config) -> ModelFns:
  """ModelFns of the configured detector (mambakd_jax.models.detector)."""
  from mambakd_jax.models import detector as det
  model = det.Detector(config)
  return ModelFns(
      init=lambda rng, batch: det.init_detector(config, rng, batch),
      apply=flax_apply(model),
      loss=lambda out, batch: det.detector_loss(config, out, batch),
      decode=lambda out: det.detector_decode(config, out))


def split_variables(variables: Mapping[str, Any]) -> Tuple[Any, Any]:
  v = dict(variables)
  return v["params"], v.get("batch_stats", {})


def total_train_steps(train_config, steps_per_epoch: int) -> int:
  """config.train.steps when > 0, else epochs * steps_per_epoch."""
  if steps_per_epoch < 1:
    raise ValueError(f"steps_per_epoch must be >= 1 (dataset smaller than one batch?), got {steps_per_epoch}")
  steps = int(train_config.steps)
  return steps if steps > 0 else int(train_config.epochs) * steps_per_epoch


def make_train_step(fns: ModelFns, lr_fn: Optional[Callable] = None) -> Callable:
  """train_step(state, batch) -> (state, metrics) for one detector (teacher, or student without KD)."""

  def train_step(state: TrainState, batch: Dict[str, jax.Array]):
    rng, step_rng = jax.random.split(state.rng)

    def loss_of(params):
      out, bs = fns.apply({"params": params, "batch_stats": state.batch_stats}, batch, True, step_rng)
      loss, metrics = fns.loss(out, batch)
      return loss, (metrics, bs)

    (loss, (metrics, bs)), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
    new = state.apply_gradients_if_finite(grads, loss, bs, rng)
    metrics = dict(metrics)
    metrics.update(loss=loss, grad_norm=global_norm(grads), nonfinite_in_row=new.nonfinite_in_row,
                   nonfinite_total=new.nonfinite_total)
    if lr_fn is not None:
      metrics["lr"] = lr_fn(state.step)
    return new, metrics

  return train_step


class StepSampler:
  """Deterministic, resumable batches: `batch(step)` depends only on (seed, step).

  Wraps a dataset with `__len__` and `get_batch(indices, epoch, rng) -> batch dict` (data/pipeline.py).
  drop_remainder semantics: steps_per_epoch = len // batch_size.
  """

  def __init__(self, dataset, batch_size: int, seed: int = 0, shuffle: bool = True):
    if batch_size < 1:
      raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    self.dataset = dataset
    self.batch_size = int(batch_size)
    self.seed = int(seed)
    self.shuffle = shuffle
    self.num_samples = len(dataset)
    self.steps_per_epoch = self.num_samples // self.batch_size
    if self.steps_per_epoch < 1:
      raise ValueError(f"dataset has {self.num_samples} samples, fewer than one batch of {batch_size}")
    self._perm_cache: Dict[int, np.ndarray] = {}
    self.next_step = 0

  def indices(self, step: int) -> Tuple[int, np.ndarray]:
    epoch, pos = divmod(int(step), self.steps_per_epoch)
    if epoch not in self._perm_cache:
      self._perm_cache = {epoch: (np.random.default_rng([self.seed, epoch]).permutation(self.num_samples)
                                  if self.shuffle else np.arange(self.num_samples))}
    perm = self._perm_cache[epoch]
    return epoch, perm[pos * self.batch_size:(pos + 1) * self.batch_size]

  def batch(self, step: int) -> Tuple[int, Dict[str, np.ndarray]]:
    epoch, idx = self.indices(step)
    rng = np.random.default_rng([self.seed, epoch, int(step)])
    return epoch, self.dataset.get_batch(idx, epoch, rng)

  def get_state(self) -> Dict[str, int]:
    return {"next_step": self.next_step, "seed": self.seed, "steps_per_epoch": self.steps_per_epoch,
            "batch_size": self.batch_size}

  def set_state(self, st: Mapping[str, Any]) -> None:
    for k in ("seed", "steps_per_epoch", "batch_size"):
      if k in st and int(st[k]) != getattr(self, k):
        raise ValueError(f"checkpoint data-iterator {k}={st[k]} differs from this run's {getattr(self, k)}; "
                         "the dataset or batch size changed since the checkpoint was written")
    self.next_step = int(st["next_step"])


@dataclasses.dataclass
class LoopResult:
  state: Any
  history: List[Dict[str, float]]
  steps_run: int
  resumed_from: Optional[int]
  last_metrics: Dict[str, float]


def run_loop(*, workdir: str, train_config, state: Optional[TrainState], step_fn: Callable, sampler: StepSampler,
             total_steps: int, mesh=None, step_args: Sequence[Any] = (), eval_fn: Optional[Callable] = None,
             desc: str = "train", stop_after: Optional[int] = None, progress: bool = True,
             make_state: Optional[Callable[[], TrainState]] = None) -> LoopResult:
  """Runs (or resumes) training to `total_steps`.

  Args:
    workdir: checkpoints in `<workdir>/checkpoints`, metrics.jsonl + tb/ in workdir, val curve PNG.
    state: the initial state; or None with `make_state` (then a resumed run only traces `make_state`
      abstractly, skipping the initialisation compile, and calls it only when there is no checkpoint).
    step_fn: jitted `(state, *step_args, batch) -> (state, metrics)`.
    sampler: the StepSampler (its position is checkpointed).
    eval_fn: `state -> {"mAP": ..., "NDS": ...}` called every `eval_every_epochs` epochs and at the end.
    stop_after: stop after this many steps in this call (tests), checkpointing as usual.
  Raises:
    FloatingPointError after `max_nonfinite_in_row` consecutive non-finite steps.
  """
  t = train_config
  os.makedirs(workdir, exist_ok=True)
  mesh = mesh or sharding.make_mesh(tuple(t.mesh_axes))
  if state is None and make_state is None:
    raise ValueError("run_loop needs `state` or `make_state`")
  step_args = tuple(sharding.replicate(a, mesh) for a in step_args)
  ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), every_steps=int(t.ckpt_every_steps),
                      keep=max(2, int(t.keep_checkpoints)))
  history: List[Dict[str, float]] = []
  resumed = None
  restored = None
  if ckpt.all_steps():
    template = state if state is not None else jax.eval_shape(make_state)
    try:
      restored = ckpt.restore(template)
    except RuntimeError as e:   # every checkpoint is damaged: start over, loudly
      import warnings
      warnings.warn(f"{e}; training {desc} from scratch")
  if restored is not None:
    resumed, state, meta = restored
    sampler.set_state(meta["data_iter"])
    history = list(meta.get("history", []))
  elif state is None:
    state = make_state()
  state = sharding.replicate(state, mesh)
  start = sampler.next_step if restored is not None else 0
  logger = tlog.MetricLogger(workdir)
  spe = sampler.steps_per_epoch
  num_epochs = max(1, math.ceil(total_steps / spe))
  max_bad = int(t.max_nonfinite_in_row)
  log_every = max(1, int(t.log_every_steps))
  eval_every = max(1, int(t.eval_every_epochs))
  acc = tlog.MeanAccumulator()
  bar = tlog.progress(total_steps, initial=start, desc=desc, disable=None if progress else True)
  t_epoch = time.time()
  last: Dict[str, float] = {}
  steps_run = 0
  curve = os.path.join(workdir, "val_curve.png")

  def meta_for(next_step: int) -> Dict[str, Any]:
    sampler.next_step = next_step
    return {"data_iter": sampler.get_state(), "epoch": next_step // spe, "history": history,
            "total_steps": total_steps}

  # The batch of step s + 1 is loaded on a host thread while step s runs (batches depend on s only).
  pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="batch")
  pending = pool.submit(sampler.batch, start) if start < total_steps else None
  try:
    for step in range(start, total_steps):
      epoch, host_batch = pending.result()
      pending = pool.submit(sampler.batch, step + 1) if step + 1 < total_steps else None
      batch = sharding.shard_batch(host_batch, mesh)
      state, metrics = step_fn(state, *step_args, batch)
      vals = tlog.scalars(jax.device_get(metrics))
      last = vals
      acc.add(vals)
      steps_run += 1
      bar.update(1)
      if int(vals.get("nonfinite_in_row", 0)) >= max_bad:
        ckpt.wait()
        raise FloatingPointError(
            f"{desc}: loss or gradients were non-finite for {max_bad} steps in a row (step {step}, "
            f"{int(vals.get('nonfinite_total', 0))} in total); updates were skipped. Lower "
            "--config.train.lr or check the data")
      if step % log_every == 0 or step + 1 == total_steps:
        logger.write(step, vals, prefix=desc)
        bar.set_postfix(loss=f"{vals.get('loss', float('nan')):.4g}", refresh=False)
      next_step = step + 1
      epoch_end = next_step % spe == 0 or next_step == total_steps
      if epoch_end:
        ep = (next_step - 1) // spe
        extra = {}
        if eval_fn is not None and ((ep + 1) % eval_every == 0 or next_step == total_steps):
          res = eval_fn(state)
          extra = {k: float(res[k]) for k in ("mAP", "NDS") if k in res}
          history.append(dict(epoch=ep + 1, step=next_step, **extra))
          tlog.plot_val_curve(history, curve, title=f"{desc}: validation")
        logger.write_epoch(ep, num_epochs, next_step, acc.means(), time.time() - t_epoch, extra)
        acc = tlog.MeanAccumulator()
        t_epoch = time.time()
      ckpt.maybe_save(next_step, state, meta_for(next_step), force=epoch_end)
      if stop_after is not None and steps_run >= stop_after:
        break
  finally:
    if pending is not None:
      pending.cancel()
    pool.shutdown(wait=True)
    bar.close()
    ckpt.close()
    logger.close()
  return LoopResult(state=state, history=history, steps_run=steps_run, resumed_from=resumed,
                    last_metrics=last)


def create_state(train_config, variables: Mapping[str, Any], total_steps: int, rng: jax.Array,
                 extra_params: Optional[Mapping[str, Any]] = None) -> TrainState:
  """TrainState with adam_onecycle over `total_steps`. extra_params: {"projector": ...} for distillation
  (params become {"detector": ..., **extra})."""
  params, bs = split_variables(variables)
  if extra_params:
    params = {"detector": params, **dict(extra_params)}
  return TrainState.create(params, make_optimizer(train_config, total_steps), rng, batch_stats=bs)


def lr_schedule(train_config, total_steps: int) -> Callable:
  t = train_config
  return lambda s: onecycle_lr(s, total_steps, float(t.lr), float(t.div_factor), float(t.pct_start))
