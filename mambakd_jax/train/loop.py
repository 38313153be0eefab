"""The resumable training loop and the detector's `ModelFns` (the step itself: `train/step.py`).

Determinism / resume: the batch of global step `s` is a pure function of the seeds and `s`: the
epoch's sample order is `np.random.default_rng([train.seed, epoch]).permutation(n)` (`StepSampler`)
and data/pipeline.py augments sample i of epoch e with `np.random.default_rng([data.seed, e, i])`.
The data-iterator position saved in each checkpoint is
therefore the next step index (plus the seed and epoch length, which are checked on restore). The model
RNG lives in the train state and is split once per step. A run killed at any point and resumed ends
with the same parameters as an uninterrupted one.

A resume refuses a changed run: each checkpoint records `total_steps` and the config sections that
shape the run (`run_signature`: model, data, the schedule keys of train, and distill for distillation,
read from `<workdir>/config.json` unless given). When they differ from this run's, `run_loop` raises
`RunChangedError` naming the keys, unless `allow_changed_run` (or MAMBAKD_ALLOW_CHANGED_RUN=1, the
CLI's --allow_changed_run) asks to continue with the new settings.

Input truncations (samples over max_points / max_boxes / max_voxels, counted by the dataset's `stats`)
are reported per epoch: a warning and `data/<counter>` keys in the epoch record of metrics.jsonl.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import dataclasses
import hashlib
import json
import math
import os
import time
import warnings
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from mambakd_jax.train import logging as tlog
from mambakd_jax.train import sharding
from mambakd_jax.train.checkpoint import Checkpointer
from mambakd_jax.train.optim import make_optimizer, onecycle_lr
from mambakd_jax.train.state import TrainState

# The flax rng streams of a train-mode forward (DropPath and dropout both draw from "dropout").
RNG_NAMES = ("dropout",)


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


_FNS_CACHE: Dict[str, ModelFns] = {}


def detector_fns(config) -> ModelFns:
  """ModelFns of the configured detector (mambakd_jax.models.detector), in the compute dtype of
  `config.train.compute_dtype` (`mixed_precision`); one instance per distinct config."""
  key = config.to_json_best_effort(sort_keys=True) if hasattr(config, "to_json_best_effort") else None
  if key is not None and key in _FNS_CACHE:
    return _FNS_CACHE[key]
  if key is None:
    return _build_detector_fns(config)
  fns = _build_detector_fns(config.copy_and_resolve_references())   # later edits of `config` don't leak in
  if len(_FNS_CACHE) >= 16:
    _FNS_CACHE.pop(next(iter(_FNS_CACHE)))
  _FNS_CACHE[key] = fns
  return fns


def _build_detector_fns(config) -> ModelFns:
  from mambakd_jax.models import detector as det
  model = det.Detector(config)
  fns = ModelFns(
      init=lambda rng, batch: det.init_detector(config, rng, batch),
      apply=flax_apply(model),
      loss=lambda out, batch: det.detector_loss(config, out, batch),
      decode=lambda out: det.detector_decode(config, out))
  t = config.train if "train" in config else {}
  return mixed_precision(fns, str(t.get("compute_dtype", "float32")))


# Float inputs the forward consumes in the compute dtype (targets such as gt_boxes stay float32).
COMPUTE_INPUTS = ("points",)


def _cast_floating(tree: Any, dtype) -> Any:
  def cast(x):
    if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating) and x.dtype != dtype:
      return jnp.asarray(x).astype(dtype)
    return x
  return jax.tree.map(cast, tree)


def mixed_precision(fns: ModelFns, compute_dtype: str = "float32") -> ModelFns:
  """`fns` whose forward runs in `compute_dtype` ("float32": `fns` itself; "bfloat16").

  Parameters, batch statistics and the optimiser state stay float32 (the master copy): `apply` casts
  the params and the float model inputs (`COMPUTE_INPUTS`) to the compute dtype, so the activations
  are bfloat16, and casts every float output back to float32; the loss is computed in float32 and the
  gradients reach the float32 params through the casts. Batch statistics keep their dtype.
  """
  if compute_dtype in ("float32", "fp32", ""):
    return fns
  if compute_dtype not in ("bfloat16", "bf16"):
    raise ValueError(f"config.train.compute_dtype={compute_dtype!r}: expected 'float32' or 'bfloat16'")
  dt = jnp.bfloat16

  def apply(variables, batch, train: bool, rng):
    v = dict(variables)
    v["params"] = _cast_floating(v["params"], dt)
    b = {k: (_cast_floating(x, dt) if k in COMPUTE_INPUTS else x) for k, x in dict(batch).items()}
    out, bs = fns.apply(v, b, train, rng)
    old = variables.get("batch_stats", {})
    if bs and old:
      bs = jax.tree.map(lambda n, o: jnp.asarray(n).astype(o.dtype), bs, old)
    return _cast_floating(out, jnp.float32), bs

  return dataclasses.replace(fns, apply=apply)


def split_variables(variables: Mapping[str, Any]) -> Tuple[Any, Any]:
  v = dict(variables)
  return v["params"], v.get("batch_stats", {})


def total_train_steps(train_config, steps_per_epoch: int) -> int:
  """config.train.steps when > 0, else epochs * steps_per_epoch."""
  if steps_per_epoch < 1:
    raise ValueError(f"steps_per_epoch must be >= 1 (dataset smaller than one batch?), got {steps_per_epoch}")
  steps = int(train_config.steps)
  return steps if steps > 0 else int(train_config.epochs) * steps_per_epoch


class StepSampler:
  """Deterministic, resumable batches: the one training order.

  Epoch e's order is `default_rng([seed, e]).permutation(len(dataset))` (`np.arange` when
  shuffle=False); step s takes positions [pos * batch_size, (pos + 1) * batch_size) of epoch
  s // steps_per_epoch, with steps_per_epoch = len // batch_size (the remainder is dropped).
  Wraps a dataset with `__len__` and `get_batch(indices, epoch, rng) -> batch dict`. `batch(step)`
  depends only on (seed, step) and the dataset: data/pipeline.py's Dataset augments sample i of
  epoch e with `default_rng([config.data.seed, e, i])` and draws nothing from the per-step `rng`
  (stand-in datasets may use it).

  Several processes: `rows` = [start, stop) of each global batch that this process loads (run_loop
  sets it from the mesh). `share(step)` loads only those samples; `finish` turns the share into the
  host batch. A dataset with capacity buckets (`_ladders` and `get_item`, data/pipeline.py) is cut
  after the processes agree on the rung (the largest one any share needs, i.e. the rung of the whole
  global batch), so every process passes the same shapes and the global batch equals the
  one-process batch. A share gets the same per-step `rng` as the whole batch, so that equality also
  needs a dataset whose randomness comes from each sample's index (data/pipeline.py's does).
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
    self.rows = (0, self.batch_size)
    self._item_pool: Optional[cf.ThreadPoolExecutor] = None

  def indices(self, step: int) -> Tuple[int, np.ndarray]:
    epoch, pos = divmod(int(step), self.steps_per_epoch)
    if epoch not in self._perm_cache:
      self._perm_cache = {epoch: (np.random.default_rng([self.seed, epoch]).permutation(self.num_samples)
                                  if self.shuffle else np.arange(self.num_samples))}
    perm = self._perm_cache[epoch]
    return epoch, perm[pos * self.batch_size:(pos + 1) * self.batch_size]

  def batch(self, step: int) -> Tuple[int, Dict[str, np.ndarray]]:
    """The whole global batch of `step` (whatever `rows` is)."""
    epoch, idx = self.indices(step)
    rng = np.random.default_rng([self.seed, epoch, int(step)])
    return epoch, self.dataset.get_batch(idx, epoch, rng)

  def share(self, step: int) -> Tuple[int, Any]:
    """This process's rows of the batch of `step`, for `finish` (host work only: any thread)."""
    if tuple(self.rows) == (0, self.batch_size):
      return self.batch(step)
    epoch, idx = self.indices(step)
    local = idx[self.rows[0]:self.rows[1]]
    rng = np.random.default_rng([self.seed, epoch, int(step)])
    ladders = getattr(self.dataset, "_ladders", None)
    if ladders is None or not hasattr(self.dataset, "get_item"):
      return epoch, self.dataset.get_batch(local, epoch, rng)
    from mambakd_jax.data import buckets  # pylint: disable=g-import-not-at-top
    from mambakd_jax.data.pipeline import stack_items  # pylint: disable=g-import-not-at-top
    workers = int(getattr(getattr(self.dataset, "cfg", None), "num_workers", 0) or 0)
    if workers > 1 and len(local) > 1:
      if self._item_pool is None:
        self._item_pool = cf.ThreadPoolExecutor(workers, thread_name_prefix="mambakd-share")
      items = list(self._item_pool.map(lambda i: self.dataset.get_item(int(i), epoch), local))
    else:
      items = [self.dataset.get_item(int(i), epoch) for i in local]
    full = stack_items(items)
    own = buckets.bucket_batch(full, *ladders)   # the rung this share alone needs
    shape = (own["voxel_coords"].shape[1], own["points"].shape[1])
    rung = next((i for i, vp in enumerate(zip(*ladders)) if tuple(vp) == shape), len(ladders[0]) - 1)
    return epoch, _UncutShare(full, ladders, rung)

  def finish(self, part: Any, agree: Callable[[int], int]) -> Dict[str, np.ndarray]:
    """The host batch of a `share`. `agree(rung) -> the largest rung of all processes` is a collective:
    call `finish` in the same order in every process (run_loop: on its main thread, once per step)."""
    if not isinstance(part, _UncutShare):
      return part
    from mambakd_jax.data import buckets  # pylint: disable=g-import-not-at-top
    i = int(agree(part.rung))
    vr, pr = part.ladders
    return buckets.bucket_batch(part.batch, vr[i:], pr[i:])   # rung i: its own rung is <= i

  def close(self) -> None:
    if self._item_pool is not None:
      self._item_pool.shutdown(wait=True)
      self._item_pool = None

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
class _UncutShare:
  """A process's share of a bucketed batch before the cut: full-capacity arrays and its own rung."""
  batch: Dict[str, np.ndarray]
  ladders: Tuple[Sequence[int], Sequence[int]]
  rung: int


# Keys that do not change what a run computes (bookkeeping, parallelism, paths).
_NOT_RUN_SHAPING = frozenset({
    "train.ckpt_every_steps", "train.keep_checkpoints", "train.log_every_steps", "train.eval_every_epochs",
    "train.max_nonfinite_in_row", "train.mesh_axes", "data.root", "data.num_workers", "data.synthetic.workers"})
ALLOW_CHANGED_RUN_ENV = "MAMBAKD_ALLOW_CHANGED_RUN"

# Dataset counter -> (dataset attribute holding the limit, what happened).
_TRUNCATIONS = {
    "points_subsampled": ("P", "more points than max_points={} (subsampled)"),
    "boxes_truncated": ("M", "more GT boxes than max_boxes={} (the extra boxes dropped)"),
    "voxel_capacity_drops": ("V", "more voxels than max_voxels={} (their points dropped)"),
}


class RunChangedError(ValueError):
  """A resume whose schedule, model or data settings differ from the checkpoints' run."""


def _flatten(d: Mapping[str, Any], prefix: str) -> Dict[str, Any]:
  out = {}
  for k, v in d.items():
    key = f"{prefix}.{k}"
    if isinstance(v, Mapping):
      out.update(_flatten(v, key))
    elif key not in _NOT_RUN_SHAPING:
      out[key] = v
  return out


def run_signature(config: Any, sections: Sequence[str] = ("model", "data", "train")) -> Optional[Dict[str, Any]]:
  """The config values that shape a run: {"sha256": {section: hex}, "values": {"section.key": value}}.

  `config`: a ConfigDict or its JSON dict (config.json). None when `config` is None.
  """
  if config is None:
    return None
  if hasattr(config, "to_json_best_effort"):
    config = json.loads(config.to_json_best_effort())
  values, digests = {}, {}
  for sec in sections:
    if sec not in config:
      continue
    flat = _flatten(config[sec], sec)
    values.update(flat)
    digests[sec] = hashlib.sha256(json.dumps(flat, sort_keys=True).encode()).hexdigest()
  return {"sha256": digests, "values": values}


def _workdir_config(workdir: str) -> Optional[Dict[str, Any]]:
  path = os.path.join(workdir, "config.json")
  if not os.path.isfile(path):
    return None
  with open(path) as f:
    return json.load(f)


def run_changes(meta: Mapping[str, Any], total_steps: int, signature: Optional[Mapping[str, Any]],
                limit: int = 6) -> List[str]:
  """What differs between a checkpoint's run (its meta) and this one, as "key old -> new" items.

  Sections with equal hashes are equal; otherwise the keys both runs have are compared (a key that
  only one side has comes from another code version, not from a changed run).
  """
  diffs = []
  if "total_steps" in meta and int(meta["total_steps"]) != int(total_steps):
    diffs.append(f"total_steps {meta['total_steps']} -> {total_steps}")
  old = meta.get("run")
  if old and signature:
    changed = {s for s, h in signature["sha256"].items() if old.get("sha256", {}).get(s, h) != h}
    ov, nv = old.get("values", {}), signature["values"]
    diffs += [f"{k} {ov[k]} -> {nv[k]}" for k in sorted(set(ov) & set(nv))
              if k.split(".")[0] in changed and ov[k] != nv[k]]
  if len(diffs) > limit:
    diffs = diffs[:limit] + [f"and {len(diffs) - limit} more"]
  return diffs


@dataclasses.dataclass
class LoopResult:
  state: Any
  history: List[Dict[str, float]]
  steps_run: int
  resumed_from: Optional[int]
  last_metrics: Dict[str, float]


def _restore_or_init(ckpt: Checkpointer, state: Optional[TrainState], make_state: Optional[Callable], mesh,
                     sampler: StepSampler, total_steps: int, signature, desc: str, allow_changed_run: bool
                     ) -> Tuple[TrainState, Optional[int], List[Dict[str, float]]]:
  """(state, resumed step or None, validation history): the newest good checkpoint of `ckpt` (its
  run checked against `signature`, the sampler set to its position), else the initial state."""

  def check_same_run(step: int, meta: Mapping[str, Any]) -> None:
    diffs = run_changes(meta, total_steps, signature)
    if not diffs:
      return
    what = (f"{desc}: the checkpoints in {ckpt.directory} (step {step}) come from a run with other "
            f"settings: {'; '.join(diffs)}")
    if not allow_changed_run:
      ckpt.close()
      raise RunChangedError(f"{what}. Use another --workdir, or pass --allow_changed_run to continue "
                            "with the new settings")
    warnings.warn(f"{what}; continuing with the new settings (allow_changed_run)", RuntimeWarning)

  restored = peek = None
  if ckpt.all_steps():
    peek = ckpt.newest_meta()
    if peek is not None:
      check_same_run(*peek)
    if state is not None:
      template = state
    else:   # restore straight into this run's replicated sharding, whatever wrote the checkpoint
      rep = sharding.replicated(mesh)
      template = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep),
                              jax.eval_shape(make_state))
    try:
      restored = ckpt.restore(template)
    except RuntimeError as e:   # every checkpoint is damaged (and moved aside): start over, loudly
      warnings.warn(f"{e}; training {desc} from scratch")
  if restored is None:
    return (state if state is not None else make_state()), None, []
  resumed, state, meta = restored
  if peek is None or peek[0] != resumed:
    check_same_run(resumed, meta)
  sampler.set_state(meta["data_iter"])
  return state, resumed, list(meta.get("history", []))


def run_loop(*, workdir: str, train_config, state: Optional[TrainState], step_fn: Callable, sampler: StepSampler,
             total_steps: int, mesh=None, step_args: Sequence[Any] = (), eval_fn: Optional[Callable] = None,
             desc: str = "train", stop_after: Optional[int] = None, progress: bool = True,
             make_state: Optional[Callable[[], TrainState]] = None, run_config: Any = None,
             allow_changed_run: Optional[bool] = None) -> LoopResult:
  """Runs (or resumes) training to `total_steps`.

  Args:
    workdir: checkpoints in `<workdir>/checkpoints`, metrics.jsonl + tb/ in workdir, val curve PNG.
    state: the initial state; or None with `make_state` (then a resumed run only traces `make_state`
      abstractly, skipping the initialisation compile, and calls it only when there is no checkpoint).
    step_fn: jitted `(state, *step_args, batch) -> (state, metrics)`.
    sampler: the StepSampler (its position is checkpointed).
    eval_fn: `state -> {"mAP": ..., "NDS": ...}` called every `eval_every_epochs` epochs and at the end.
    stop_after: stop after this many steps in this call (tests), checkpointing as usual.
    run_config: the run's full config (ConfigDict or dict) for the resume check; default
      `<workdir>/config.json` when it exists (written by the pipeline stages before the loop).
    allow_changed_run: resume even when the checkpoints come from a run with other settings (default:
      the MAMBAKD_ALLOW_CHANGED_RUN environment variable).
  Raises:
    FloatingPointError after `max_nonfinite_in_row` consecutive non-finite steps.
    RunChangedError when resuming checkpoints of a run with other settings (see module docstring).
  """
  t = train_config
  os.makedirs(workdir, exist_ok=True)
  mesh = mesh or sharding.make_mesh(tuple(t.mesh_axes))
  if state is None and make_state is None:
    raise ValueError("run_loop needs `state` or `make_state`")
  step_args = tuple(sharding.replicate(a, mesh) for a in step_args)
  ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), every_steps=int(t.ckpt_every_steps),
                      keep=max(2, int(t.keep_checkpoints)))
  if run_config is None:
    run_config = _workdir_config(workdir)
  sections = ("model", "data", "train") + (("distill",) if desc == "distill" else ())
  signature = run_signature(run_config, sections)
  if allow_changed_run is None:
    allow_changed_run = os.environ.get(ALLOW_CHANGED_RUN_ENV, "") not in ("", "0")
  state, resumed, history = _restore_or_init(ckpt, state, make_state, mesh, sampler, total_steps, signature,
                                             desc, allow_changed_run)
  state = sharding.replicate(state, mesh)
  start = sampler.next_step if resumed is not None else 0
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
    m = {"data_iter": sampler.get_state(), "epoch": next_step // spe, "history": history,
         "total_steps": total_steps}
    if signature is not None:
      m["run"] = signature
    return m

  ds_stats = getattr(sampler.dataset, "stats", None)

  # Every process loads only its rows of each global batch (all of it in a single process).
  sampler.rows = sharding.process_rows(mesh, sampler.batch_size)

  def load(s: int):
    """This process's share of the batch of step `s` and the dataset's truncation counts it added."""
    before = dict(ds_stats) if ds_stats is not None else {}
    epoch, b = sampler.share(s)
    after = dict(ds_stats) if ds_stats is not None else {}
    return epoch, b, {k: v - before.get(k, 0) for k, v in after.items() if v != before.get(k, 0)}

  truncated = collections.Counter()
  # The batch of step s + 1 is loaded on a host thread while step s runs (batches depend on s only).
  pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="batch")
  pending = pool.submit(load, start) if start < total_steps else None
  try:
    for step in range(start, total_steps):
      epoch, part, trunc = pending.result()
      truncated.update(trunc)
      pending = pool.submit(load, step + 1) if step + 1 < total_steps else None
      host_batch = sampler.finish(part, sharding.agree_max)   # main thread: same order everywhere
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
          tmp_curve = curve[:-len(".png")] + ".tmp.png"
          if tlog.plot_val_curve(history, tmp_curve, title=f"{desc}: validation"):
            os.replace(tmp_curve, curve)
        if jax.process_count() > 1:   # each process counted its own share: report the job's totals
          keys = sorted(_TRUNCATIONS)
          tot = sharding.sum_over_processes(np.asarray([truncated.get(k, 0) for k in keys], np.int32))
          truncated.update({k: int(n) - truncated.get(k, 0) for k, n in zip(keys, tot)})
          truncated = +truncated
        extra.update(_report_truncations(truncated, sampler.dataset, desc, ep + 1))
        truncated = collections.Counter()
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
    sampler.close()
    bar.close()
    ckpt.close()
    logger.close()
  return LoopResult(state=state, history=history, steps_run=steps_run, resumed_from=resumed,
                    last_metrics=last)


def _report_truncations(counts: Mapping[str, int], dataset: Any, desc: str, epoch: int) -> Dict[str, float]:
  """Warns about the epoch's truncated samples; returns {"data/<counter>": count} for the epoch record."""
  if not counts:
    return {}
  parts = []
  for k, n in sorted(counts.items()):
    attr, text = _TRUNCATIONS.get(k, (None, k))
    parts.append(f"{n} samples had " + (text.format(getattr(dataset, attr, "?")) if attr else text))
  if jax.process_index() == 0:
    warnings.warn(f"{desc} epoch {epoch}: " + "; ".join(parts) + " (raise config.data.<limit> to keep them)",
                  RuntimeWarning)
  return {f"data/{k}": float(n) for k, n in counts.items()}


def create_state(train_config, variables: Mapping[str, Any], total_steps: int, rng: jax.Array,
                 extra_params: Optional[Mapping[str, Any]] = None, tx: Any = None) -> TrainState:
  """TrainState with adam_onecycle over `total_steps`. extra_params: {"projector": ...} for distillation
  (params become {"detector": ..., **extra}). `tx`: that optimizer, built once by the caller: the
  state's tree structure holds it, so states made with one `tx` select one compiled step."""
  params, bs = split_variables(variables)
  if extra_params:
    params = {"detector": params, **dict(extra_params)}
  return TrainState.create(params, tx if tx is not None else make_optimizer(train_config, total_steps), rng,
                           batch_stats=bs)


def lr_schedule(train_config, total_steps: int) -> Callable:
  t = train_config
  return lambda s: onecycle_lr(s, total_steps, float(t.lr), float(t.div_factor), float(t.pct_start))
