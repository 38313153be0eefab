"""The whole-paper pipeline (`python -m mambakd_jax.main --config configs/student_h.py`, mode `run`).

Stages, each resumable (checkpoints + cached results in the workdir):
  1. data: the synthetic nuScenes-format world (scale `livox`: the Livox-Legged-like world of
     data/livox_world.py, custom format) is generated once into `<workdir>/data` (or
     config.data.root is used);
  2. teacher: trained in `<workdir>/teacher` (or loaded from config.teacher.ckpt);
  3. student without KD (config.run.student_without_kd) in `<workdir>/student`;
  4. student + KD (config.distill.method, default "ours": box-aware Mamba feature KD + head KD)
     in `<workdir>/student_kd`;
  5. evaluation of every model with the nuScenes metrics (numpy re-implementation of the devkit) on
     the validation split (custom data: the Livox AP, per class at 2 m centre distance, and mAP),
     batch-1 latency / params of teacher and student, CPR;
  6. a final table on stderr (custom data: also the paper's Livox table) and one JSON line on stdout
     (also `<workdir>/results.json`); the validation mAP per epoch of all trained models on one
     plot, `<workdir>/validation_curve.png`.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os
import sys
import time
import warnings
from typing import Any, Callable, Dict, Mapping, NamedTuple, Optional, Tuple

import jax
import ml_collections
import numpy as np

from mambakd_jax import fileio
from mambakd_jax.bench import host
from mambakd_jax.models.initialize import fast_init
from mambakd_jax.train import loop, precompile, sharding
from mambakd_jax.train import step as train_step
from mambakd_jax.train.checkpoint import restore_variables

REPO_CONFIGS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")


def _log(msg: str) -> None:
  print(f"[mambakd] {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------ configs

def load_config_file(name_or_path: str, arg: Optional[str] = None) -> ml_collections.ConfigDict:
  """`configs/<name>.py` (or a path) -> get_config(arg)."""
  path = name_or_path if name_or_path.endswith(".py") else os.path.join(REPO_CONFIGS, f"{name_or_path}.py")
  if not os.path.isfile(path):
    raise ValueError(f"config file {path} not found (config.teacher.config={name_or_path!r})")
  spec = importlib.util.spec_from_file_location(f"_mambakd_cfg_{os.path.basename(path)[:-3]}", path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod.get_config(arg)


def teacher_config(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """The teacher's config: its model section from configs/<config.teacher.config>.py at the same scale,
  everything else (data, train, eval, overrides) from `config`; `config.teacher.train_steps` > 0
  replaces train.steps and `config.teacher.train_lr` > 0 train.lr (the teacher's own schedule when
  the run trains it)."""
  t = copy.deepcopy(config)
  src = load_config_file(str(config.teacher.config), str(config.scale))
  with t.unlocked():
    t.model = copy.deepcopy(src.model)
    t.name = str(src.name)
  steps = int(config.teacher.get("train_steps", -1))
  if steps > 0:
    t.train.steps = steps
  lr = float(config.teacher.get("train_lr", -1.0))
  if lr > 0:
    t.train.lr = lr
  return t


def save_config(config: ml_collections.ConfigDict, workdir: str) -> None:
  with fileio.atomic_path(os.path.join(workdir, "config.json")) as tmp:
    with open(tmp, "w") as f:
      f.write(config.to_json_best_effort(indent=2))


# ------------------------------------------------------------------------------------------ data

def datasets(config, workdir: str):
  """(train Dataset, val Dataset). The synthetic set is generated into <workdir>/data once."""
  from mambakd_jax.data.pipeline import make_dataset
  train = make_dataset(config, str(config.data.train_split), True, workdir)
  val = make_dataset(config, str(config.data.val_split), False, workdir)
  return train, val


def example_batch(ds) -> Dict[str, np.ndarray]:
  return ds.get_batch([0], 0)


# ------------------------------------------------------------------------------------------ eval

_FORWARD_CACHE: Dict[str, Callable] = {}


def forward_fn(config) -> Callable:
  """jit(variables, batch -> Detections) of the configured detector in eval mode, one per model config
  (so validation during training, the final evaluation and the latency measurement share one compile)."""
  key = (config.model.to_json_best_effort() + config.data.to_json_best_effort()
         + str(config.train.get("compute_dtype", "float32")))
  if key not in _FORWARD_CACHE:
    fns = loop.detector_fns(config)
    _FORWARD_CACHE[key] = precompile.Prepared(
        jax.jit(lambda v, b: fns.decode(fns.apply(v, b, False, None)[0])), f"{config.name} forward")
  return _FORWARD_CACHE[key]


def first_eval_batch(val_ds) -> Dict[str, np.ndarray]:
  """The first batch `evaluate` feeds the forward (batch 1, the first validation frame)."""
  return next(iter(val_ds.eval_iterator(1)))[0]


def measure_latency(config, variables, batch, runs: int, warmup: int) -> float:
  """Median wall time (ms) of one batch-1 inference (forward + decode) after `warmup` runs."""
  fwd = forward_fn(config)
  for _ in range(max(1, warmup)):
    jax.block_until_ready(fwd(variables, batch))
  times = []
  for _ in range(max(1, runs)):
    t = time.perf_counter()
    jax.block_until_ready(fwd(variables, batch))
    times.append((time.perf_counter() - t) * 1e3)
  return float(np.median(times))


def count_params(variables) -> int:
  return int(sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"])))


def eval_config(config):
  """detection_cvpr_2019 with each class range capped at the grid's half extent.

  A detector cannot see past its point-cloud range, so GT beyond it would only count as misses. At
  nuScenes geometry (54 m half extent, class ranges <= 50 m) this changes nothing; on the demo grid
  (25.6 m) it caps every class at 25.6 m.
  """
  import dataclasses
  from mambakd_jax.eval import nuscenes_metrics as nm
  base = nm.DetectionConfig()
  r = config.data.point_cloud_range
  half = min(abs(r[0]), abs(r[1]), abs(r[3]), abs(r[4]))
  return dataclasses.replace(base, class_range=tuple(min(float(c), half) for c in base.class_range))


# Matching distance (m) of the per-class operating points on nuScenes-format data: the best-F1 score
# thresholds an exported detector carries (deploy/); the Livox metric's 2 m, one of nuScenes' distances.
OPERATING_DIST = 2.0


def evaluate(config, variables, val_ds, max_samples: Optional[int] = None) -> Dict[str, Any]:
  """Metrics of `variables` on `val_ds` (eval mode, batch 1): the nuScenes metrics (mAP, NDS, per-class
  AP) on nuScenes-format data, the Livox AP (`evaluate_custom`) on custom data; both with
  "operating_points", each class's best-F1 score threshold at 2 m centre distance."""
  from mambakd_jax.eval import export as ev_export
  from mambakd_jax.eval import nuscenes_metrics as nm
  if config.data.name == "custom":
    return evaluate_custom(config, variables, val_ds, max_samples)
  fwd = forward_fn(config)
  dets = {}
  n = 0
  for batch, tokens in val_ds.eval_iterator(1):
    d = jax.device_get(fwd(variables, batch))
    for t, row in ev_export.from_batch(tokens, d.boxes, d.scores, d.labels, d.mask).items():
      if t:
        dets[t] = row
    n += 1
    if max_samples is not None and n >= max_samples:
      break
  names = list(config.data.class_names)
  root, version = val_ds.dataroot, val_ds.version
  transforms = ev_export.transforms_from_dataroot(root, version)
  sub = ev_export.detections_to_submission(dets, names, transforms, sample_tokens=list(dets))
  summary = nm.evaluate_nuscenes(root, version, str(config.data.val_split), sub, cfg=eval_config(config),
                                 sample_tokens=None if max_samples is None else list(dets),
                                 operating_dist=OPERATING_DIST)
  return {"mAP": float(summary["mean_ap"]), "NDS": float(summary["nd_score"]),
          "per_class_ap": {k: float(v) for k, v in summary["mean_dist_aps"].items()},
          "tp_errors": {k: float(v) for k, v in summary["tp_errors"].items()},
          "operating_points": summary["operating_points"], "num_samples": len(dets)}


def evaluate_custom(config, variables, val_ds, max_samples: Optional[int] = None) -> Dict[str, Any]:
  """The paper's Livox-Legged metric on custom data: per-class AP by BEV centre distance
  (config.eval.livox_distance, 2 m) and mAP over config.data.class_names (eval/livox.py).

  GT boxes whose centre lies outside the xy point-cloud range are left out (the detector cannot
  see them; the batches drop them the same way), as are classes not in class_names.
  """
  from mambakd_jax.eval import export as ev_export
  from mambakd_jax.eval import livox
  fwd = forward_fn(config)
  dets: Dict[str, Dict[str, np.ndarray]] = {}
  for batch, tokens in val_ds.eval_iterator(1):
    d = jax.device_get(fwd(variables, batch))
    for t, row in ev_export.from_batch(tokens, d.boxes, d.scores, d.labels, d.mask).items():
      if t:
        dets[t] = row
    if max_samples is not None and len(dets) >= max_samples:
      break
  by_token = {val_ds.info(i)["token"]: val_ds.info(i) for i in range(len(val_ds))}
  r = np.asarray(config.data.point_cloud_range, np.float64)
  gts, preds = [], []
  for t, p in dets.items():
    info = by_token[t]
    g = np.asarray(info["gt_boxes"], np.float64).reshape(len(info["gt_names"]), -1)
    inside = (g[:, 0] >= r[0]) & (g[:, 0] < r[3]) & (g[:, 1] >= r[1]) & (g[:, 1] < r[4])
    gts.append({"gt_boxes": g[inside], "gt_names": [n for n, k in zip(info["gt_names"], inside) if k]})
    preds.append(p)
  names = list(config.data.class_names)
  res = livox.evaluate_livox_records(gts, preds, names, dist_th=float(config.eval.livox_distance),
                                     min_recall=float(config.eval.livox_min_recall),
                                     min_precision=float(config.eval.livox_min_precision))
  order = [c for c in livox.PAPER_CLASS_ORDER if c in names] + [c for c in names
                                                                if c not in livox.PAPER_CLASS_ORDER]
  return {"metric": f"livox_ap@{res['dist_th']:g}m", "mAP": float(res["mAP"]),
          "per_class_ap": {c: float(res["ap"][c]) for c in order}, "num_gt": res["num_gt"],
          "num_pred": res["num_pred"], "operating_points": res["operating_points"], "num_samples": len(dets)}


def variables_of(state) -> Dict[str, Any]:
  """Detector variables from a train state (distilled states keep them under params['detector'])."""
  params = state.params
  if isinstance(params, Mapping) and "detector" in params:
    params = params["detector"]
  v = {"params": params}
  if state.batch_stats:
    v["batch_stats"] = state.batch_stats
  return v


# ------------------------------------------------------------------------------------------ stages

def _sampler(config, train_ds) -> loop.StepSampler:
  return loop.StepSampler(train_ds, int(config.train.batch_size), seed=int(config.train.seed))


class Stage(NamedTuple):
  """A training stage built before it runs, so that its compiles can be queued ahead (`prepare`)."""
  config: ml_collections.ConfigDict
  desc: str
  sampler: loop.StepSampler
  total: int
  mesh: Any
  make_state: Callable[[], Any]
  step: Callable                        # step(state, *step_args, batch) -> (state, metrics)
  step_args: Tuple[Any, ...]
  prepare: Callable[..., None]          # prepare(precompiler, first host batch): queue the step's compiles


def first_batch(stage: Stage) -> Dict[str, np.ndarray]:
  """The host batch of step 0 of `stage`, cut to its capacity rung as the loop cuts it (one process)."""
  return stage.sampler.finish(stage.sampler.share(0)[1], int)


KD_PARAMS_FOLD = 1   # fold-in of the run seed for a KD method's own parameters (the projector)


def student_keys(config) -> Tuple[jax.Array, jax.Array]:
  """(parameter init key, train-state rng) of a detector trained from config.train.seed, alone or distilled."""
  p_rng, s_rng = jax.random.split(jax.random.PRNGKey(int(config.train.seed)))
  return p_rng, s_rng


def kd_params_key(config) -> jax.Array:
  """The init key of a KD method's own parameters (the projector), apart from `student_keys`."""
  return jax.random.fold_in(jax.random.PRNGKey(int(config.train.seed)), KD_PARAMS_FOLD)


def detector_stage(config, train_ds, desc: str = "train", init_variables: Optional[Mapping[str, Any]] = None,
                   loaded: bool = False) -> Stage:
  """One detector (teacher, or student without KD) trained alone. `loaded`: its step is compiled by
  `compile_in_child` and loaded here (`xla_flags.train_compiler_options`)."""
  fns = loop.detector_fns(config)
  sampler = _sampler(config, train_ds)
  total = loop.total_train_steps(config.train, sampler.steps_per_epoch)
  p_rng, s_rng = student_keys(config)
  ex = example_batch(train_ds)
  tx = loop.make_optimizer(config.train, total)

  def make_state():
    variables = init_variables or fns.init(p_rng, ex)
    return loop.create_state(config.train, variables, total, s_rng, tx=tx)

  mesh = sharding.make_mesh(tuple(config.train.mesh_axes))
  sharding.check_batch_divisible(int(config.train.batch_size), mesh)
  step = precompile.Prepared(sharding.jit_data_parallel(
      train_step.make_step(fns, loop.lr_schedule(config.train, total)), mesh, loaded=loaded), f"{desc} step")
  rep, dat = sharding.replicated(mesh), sharding.data_sharding(mesh)

  def prepare(pre: precompile.Precompiler, batch) -> None:
    pre.prepare(step, lambda: precompile.abstract(jax.eval_shape(make_state), rep),
                precompile.abstract(batch, dat))

  return Stage(config, desc, sampler, total, mesh, make_state, step, (), prepare)


def run_stage(stage: Stage, workdir: str, val_ds) -> Tuple[Dict[str, Any], loop.LoopResult]:
  """Runs (or resumes) `stage` in `workdir` with periodic validation; returns (variables, result)."""
  save_config(stage.config, workdir)
  res = loop.run_loop(workdir=workdir, train_config=stage.config.train, state=None, make_state=stage.make_state,
                      step_fn=stage.step, sampler=stage.sampler, total_steps=stage.total, mesh=stage.mesh,
                      step_args=stage.step_args, eval_fn=_eval_fn(stage.config, val_ds, workdir, stage.desc),
                      desc=stage.desc)
  return variables_of(res.state), res


def train_detector(config, workdir: str, train_ds, val_ds, desc: str = "train",
                   init_variables: Optional[Mapping[str, Any]] = None) -> Tuple[Dict[str, Any], loop.LoopResult]:
  """Trains one detector (teacher, or student without KD) in `workdir`; resumes if checkpoints exist."""
  return run_stage(detector_stage(config, train_ds, desc, init_variables), workdir, val_ds)


def _eval_limit(config) -> Optional[int]:
  n = int(config.eval.max_samples) if "max_samples" in config.eval else 0
  return n if n > 0 else None


def _write_eval(workdir: str, key: str, metrics: Mapping[str, Any]) -> None:
  fileio.write_json(os.path.join(workdir, "eval.json"), {"key": key, "metrics": metrics}, indent=2)


def _eval_fn(config, val_ds, workdir: str, tag: str) -> Optional[Callable]:
  """Periodic validation inside the loop (nuScenes metrics, or the Livox AP on custom data); the
  result of the last one is cached for the final table."""

  def fn(state):
    m = evaluate(config, jax.device_get(variables_of(state)), val_ds, _eval_limit(config))
    _write_eval(workdir, f"{tag}@{int(jax.device_get(state.step))}", m)
    return m
  return fn


def distill_stage(config, t_config, teacher_variables, train_ds, loaded: bool = False) -> Stage:
  """The student of `config` distilled from the teacher (`config.distill.method`, a name of
  `distill.registry.KD_METHODS`; "none" trains the student alone). `loaded`: as `detector_stage`."""
  from mambakd_jax.distill import registry
  if str(config.distill.method) == registry.NO_KD:
    return detector_stage(config, train_ds, desc="student", loaded=loaded)
  s_fns, t_fns = loop.detector_fns(config), loop.detector_fns(t_config)
  ex = example_batch(train_ds)
  t_shape = jax.eval_shape(lambda v, b: t_fns.apply(v, b, False, None)[0], teacher_variables, ex)
  kd = registry.build_kd_method(config, t_config, t_fns, t_shape)
  _log(f"KD method {kd.name}: detection-loss weight {kd.det_loss_weight:g}, teacher-dependent student init "
       f"{'on' if kd.init_student else 'off'}, teacher labels in the student batch "
       f"{'on' if kd.batch_transform else 'off'}")
  sampler = _sampler(config, train_ds)
  total = loop.total_train_steps(config.train, sampler.steps_per_epoch)
  # The student starts from the weights, step rng (dropout, drop path) and data order of the same
  # student trained alone (`detector_stage`), so the two runs differ only by the KD terms; the KD
  # method's own parameters get a key of their own.
  p_rng, s_rng = student_keys(config)
  k_rng = kd_params_key(config)
  tx = loop.make_optimizer(config.train, total)

  def make_state():
    s_vars = s_fns.init(p_rng, ex)
    if kd.init_student is not None:
      s_vars = kd.init_student(s_vars, teacher_variables)
    kd_params = fast_init(lambda sv, tv, b, r: train_step.init_kd_params(kd, s_fns, sv, t_fns, tv, b, r))(
        s_vars, teacher_variables, ex, k_rng)
    return loop.create_state(config.train, s_vars, total, s_rng, {kd.param_key: kd_params}, tx=tx)

  mesh = sharding.make_mesh(tuple(config.train.mesh_axes))
  sharding.check_batch_divisible(int(config.train.batch_size), mesh)
  # Two executables: the frozen teacher's forward and the student's KD step.
  t_fwd = precompile.Prepared(sharding.jit_data_parallel(train_step.teacher_forward(t_fns), mesh,
                                                         num_replicated_args=1, loaded=loaded), "teacher forward")
  kd_jit = precompile.Prepared(sharding.jit_data_parallel(
      train_step.make_step(s_fns, loop.lr_schedule(config.train, total), kd), mesh, num_replicated_args=2,
      loaded=loaded), "distill step")

  def step(state, teacher_variables, batch):
    return kd_jit(state, t_fwd(teacher_variables, batch), batch)

  rep, dat = sharding.replicated(mesh), sharding.data_sharding(mesh)

  def prepare(pre: precompile.Precompiler, batch) -> None:
    t_abs, b_abs = precompile.abstract(teacher_variables, rep), precompile.abstract(batch, dat)
    pre.prepare(t_fwd, t_abs, b_abs)
    pre.prepare(kd_jit, lambda: precompile.abstract(jax.eval_shape(make_state), rep),
                lambda: precompile.abstract(t_fwd.eval_shape(t_abs, b_abs), rep), b_abs)

  return Stage(config, "distill", sampler, total, mesh, make_state, step, (teacher_variables,), prepare)


def distill_student(config, t_config, teacher_variables, workdir: str, train_ds, val_ds
                    ) -> Tuple[Dict[str, Any], loop.LoopResult]:
  """Distils the student of `config` from the teacher in `workdir` (`distill_stage`); resumes if
  checkpoints exist."""
  return run_stage(distill_stage(config, t_config, teacher_variables, train_ds), workdir, val_ds)


def _same_model(config, d: str) -> bool:
  """True when the newest checkpoint of stage `d` records the model section of `config` (the run
  signature in its metadata, see train/loop.py); False when unknown."""
  from mambakd_jax.train.checkpoint import Checkpointer
  ckdir = d if os.path.basename(os.path.normpath(d)) == "checkpoints" else os.path.join(d, "checkpoints")
  try:
    with Checkpointer(ckdir, async_save=False) as ck:
      newest = ck.newest_meta()
  except Exception:  # unreadable: the shape check decides
    return False
  old = (newest[1].get("run") or {}) if newest else {}
  new = loop.run_signature(config, ("model",))
  if old.get("sha256", {}).get("model") == new["sha256"]["model"]:
    return True
  shared = set(old.get("values", {})) & set(new["values"])
  return bool(shared) and all(old["values"][k] == new["values"][k] for k in shared)


def restore_model(config, d: str) -> Tuple[int, Dict[str, Any]]:
  """(step, variables) of the newest checkpoint of stage dir `d`, first checking that it holds the
  model of `config` (the run signature in its metadata, else the arrays' shapes)."""
  from mambakd_jax.bench.complexity import frame_batch
  expected = None
  if not _same_model(config, d):   # another model section: compare the arrays' shapes first
    fns = loop.detector_fns(config)
    expected = jax.eval_shape(fns.init, jax.random.PRNGKey(0), frame_batch(config, None))
  return restore_variables(d, expected=expected, expected_name=str(config.name))


class TeacherStage(NamedTuple):
  config: ml_collections.ConfigDict     # the teacher's config (`teacher_config`)
  variables: Dict[str, Any]
  dir: str                              # <workdir>/teacher: its checkpoints or its evaluation cache
  eval_tag: str
  history: Optional[list]               # validation history of its training (here, or a shipped one's)


BUILTIN = "builtin:"
ASSETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")
# Config keys that do not change what a shipped teacher was trained on or how it computes.
# Not a teacher's compatibility: paths, parallelism, padding, and which training frames (and labels)
# the student sees (a teacher trained on more frames or labels is still the same detector on the same data).
_SHIP_IGNORED = ("data.root", "data.num_workers", "data.capacity_buckets", "data.subset",
                 "data.labelled_fraction")


def builtin_path(ckpt: str) -> str:
  """The folder a `builtin:<name>` teacher name stands for (`mambakd_jax/assets/<name>`); other values as given."""
  return os.path.join(ASSETS, ckpt[len(BUILTIN):]) if ckpt.startswith(BUILTIN) else ckpt


def shipped_differences(t_cfg, ckpt_dir: str) -> list:
  """The model / data config keys whose values differ between `t_cfg` and the config a shipped
  checkpoint was trained with (`<ckpt_dir>/config.json`): [] when it is the same teacher on the
  same data. A key only one side has comes from another code version and is not compared (as on resume)."""
  with open(os.path.join(ckpt_dir, "config.json")) as f:
    old = loop.run_signature(json.load(f), ("model", "data"))["values"]
  new = loop.run_signature(t_cfg, ("model", "data"))["values"]
  keys = sorted(set(old) & set(new))
  return [k for k in keys if not k.startswith(_SHIP_IGNORED) and old.get(k) != new.get(k)]


def shipped_history(ckpt_dir: str) -> Optional[list]:
  """The validation history a shipped teacher's training recorded (`<ckpt_dir>/metrics.json`, written
  by experiments/ship_teacher.py), or None (another checkpoint, or none recorded)."""
  try:
    with open(os.path.join(ckpt_dir, "metrics.json")) as f:
      return json.load(f).get("history") or None
  except (OSError, ValueError):
    return None


def teacher_stage(config, workdir: str, train_ds, val_ds) -> TeacherStage:
  """The frozen teacher of `config`: loaded from `config.teacher.ckpt` (checked against the teacher
  config) or trained (resumably) in <workdir>/teacher. `builtin:<name>` names a teacher shipped in
  `mambakd_jax/assets/`; it is used only when its model and data config equal this run's (else the
  teacher is trained, with a warning naming the differences)."""
  t_cfg = teacher_config(config)
  t_dir = os.path.join(workdir, "teacher")
  ckpt = str(config.teacher.ckpt)
  if ckpt.startswith(BUILTIN):
    ckpt = builtin_path(ckpt)
    if not os.path.isdir(os.path.join(ckpt, "checkpoints")):
      warnings.warn(f"{config.teacher.ckpt} is not in this installation ({ckpt}): training the teacher instead")
      ckpt = ""
    elif (diffs := shipped_differences(t_cfg, ckpt)):
      warnings.warn(f"the shipped teacher {config.teacher.ckpt} was trained with another config "
                    f"({', '.join(diffs[:4])}{' ...' if len(diffs) > 4 else ''}): training the teacher instead")
      ckpt = ""
  if ckpt:
    step, t_vars = restore_model(t_cfg, ckpt)
    _log(f"teacher: loaded step {step} from {ckpt}")
    os.makedirs(t_dir, exist_ok=True)
    return TeacherStage(t_cfg, t_vars, t_dir, f"teacher-ckpt:{os.path.abspath(ckpt)}:{step}",
                        shipped_history(ckpt))
  _log("stage: teacher")
  t_vars, t_res = train_detector(t_cfg, t_dir, train_ds, val_ds, desc="teacher")
  return TeacherStage(t_cfg, t_vars, t_dir, "teacher", t_res.history)


def cached_eval(config, variables, val_ds, workdir: str, tag: str) -> Dict[str, Any]:
  """Evaluates once per checkpoint: results cached in <workdir>/eval.json keyed by the latest step
  (the loop's final validation writes the same key, so it is not repeated)."""
  ck = os.path.join(workdir, "checkpoints")
  steps = sorted(int(d) for d in os.listdir(ck) if d.isdigit()) if os.path.isdir(ck) else []
  key = f"{tag}@{steps[-1] if steps else 'none'}"
  path = os.path.join(workdir, "eval.json")
  if os.path.isfile(path):
    with open(path) as f:
      cached = json.load(f)
    if cached.get("key") == key:
      return cached["metrics"]
  m = evaluate(config, variables, val_ds, _eval_limit(config))
  _write_eval(workdir, key, m)
  return m


# ------------------------------------------------------------------------------------------ compiles

PRECOMPILE_MODES = ("off", "threads", "process")


def precompile_mode(config) -> str:
  """config.run.precompile as one of PRECOMPILE_MODES (True / False: "threads" / "off")."""
  v = config.run.get("precompile", "off")
  if isinstance(v, bool):
    return "threads" if v else "off"
  mode = str(v)
  if mode not in PRECOMPILE_MODES:
    raise ValueError(f"config.run.precompile={v!r}: expected one of {PRECOMPILE_MODES}")
  return mode


def student_stages(config, t_cfg, t_vars, train_ds) -> Tuple[Optional[Stage], Stage]:
  """(student alone or None, student + KD) of the run, built before they train; their steps get the
  compiler options of executables that `compile_in_child` compiles and the run loads."""
  loaded = child_compiles(config)
  s_stage = (detector_stage(config, train_ds, desc="student", loaded=loaded)
             if bool(config.run.student_without_kd) else None)
  return s_stage, distill_stage(config, t_cfg, t_vars, train_ds, loaded=loaded)


def announce_compiles(pre: precompile.Precompiler, config, t_cfg, t_vars, s_stage: Optional[Stage],
                      k_stage: Stage, train_ds, val_ds) -> None:
  """Queues on `pre`, in the order the run needs them, the executables of `run`: the teacher's
  validation forward, the student step, the student's forward, the teacher forward and KD step."""
  batch0, val0 = first_batch(k_stage), first_eval_batch(val_ds)
  pre.prepare(forward_fn(t_cfg), precompile.abstract(t_vars), val0)
  s_fns = loop.detector_fns(config)
  s_vars_abs = lambda: jax.eval_shape(s_fns.init, jax.random.PRNGKey(0), example_batch(train_ds))
  if s_stage is not None:
    s_stage.prepare(pre, batch0)
  pre.prepare(forward_fn(config), s_vars_abs, val0)
  k_stage.prepare(pre, batch0)


CHILD_CONFIG = "precompile_config.pkl"


def child_compiles(config) -> bool:
  """Whether `run` hands its compiles to `compile_in_child`: config.run.precompile "process", the CPU
  backend, a persistent compilation cache and a single process (the same answer in the child)."""
  return (precompile_mode(config) == "process" and bool(jax.config.jax_compilation_cache_dir)
          and jax.default_backend() == "cpu" and jax.process_count() == 1)


def compile_in_child(config, workdir: str) -> bool:
  """Compiles the run's executables (`announce_compiles`) in a child process that writes them to
  the persistent compilation cache, so that this process only loads them. True when the child
  finished; False (nothing done) when `child_compiles(config)` is False, or when the child failed (with a warning: the run then compiles in this process).

  Why: XLA:CPU's compiles leave glibc's heap (one arena, never trimmed: `mambakd_jax.hostmem`) full of
  free chunks, and every later step pays for it in malloc (`_int_malloc` 18 % of a student-h step's
  samples in a process that compiled the step, 0.6 % in one that loaded it; the step 0.450 s vs
  0.361 s, README "Compiles in a child process")."""
  import pickle
  import subprocess
  if not child_compiles(config):
    return False
  cache_dir = jax.config.jax_compilation_cache_dir
  path = os.path.join(workdir, CHILD_CONFIG)
  with fileio.atomic_path(path) as tmp:
    with open(tmp, "wb") as f:
      pickle.dump(config, f)
  env = dict(os.environ, MAMBAKD_XLA_CACHE=str(cache_dir))
  code = "import sys; from mambakd_jax import pipeline; pipeline.child_compile(sys.argv[1], sys.argv[2])"
  t = time.time()
  _log("compiling the run's steps in a child process (this process then loads them from the cache)")
  p = subprocess.run([sys.executable, "-c", code, path, workdir], env=env, stdout=sys.stderr, check=False)
  if p.returncode != 0:
    warnings.warn(f"the compile process exited with status {p.returncode}: compiling in this process instead")
    return False
  _log(f"child process compiled the run's steps in {time.time() - t:.0f}s")
  return True


def child_compile(config_path: str, workdir: str) -> None:
  """The child of `compile_in_child`: builds the run's stages as `run` does and compiles them."""
  import pickle
  from mambakd_jax.compile_cache import enable_compilation_cache
  enable_compilation_cache()
  with open(config_path, "rb") as f:
    config = pickle.load(f)
  train_ds, val_ds = datasets(config, workdir)
  teacher = teacher_stage(config, workdir, train_ds, val_ds)
  s_stage, k_stage = student_stages(config, teacher.config, teacher.variables, train_ds)
  pre = precompile.Precompiler(enabled=True, workers=2)
  try:
    announce_compiles(pre, config, teacher.config, teacher.variables, s_stage, k_stage, train_ds, val_ds)
    pre.wait()
  finally:
    pre.close()
  _log_seconds("compiled", pre)


def _log_seconds(verb: str, pre: precompile.Precompiler) -> None:
  """One log line with the thread time of each function `pre` compiled (or loaded)."""
  if pre.seconds:
    _log(f"{verb} ahead on background threads: " + ", ".join(f"{k} {v:.0f}s" for k, v in pre.seconds.items()))


def run(config: ml_collections.ConfigDict, workdir: str) -> Dict[str, Any]:
  """The whole pipeline; returns the results dict (also printed as a table and written to results.json)."""
  from mambakd_jax.eval.cpr import cpr
  sharding.maybe_initialize_distributed()
  t0 = time.time()
  workdir = os.path.abspath(workdir)
  os.makedirs(workdir, exist_ok=True)
  save_config(config, workdir)
  _log(f"workdir {workdir}; devices {jax.devices()}")
  train_ds, val_ds = datasets(config, workdir)
  _log(f"data: {len(train_ds)} train / {len(val_ds)} val samples ({time.time() - t0:.0f}s)")
  rows: Dict[str, Dict[str, Any]] = {}
  histories: Dict[str, Any] = {}   # model -> validation history [{"epoch", "mAP", ...}]

  teacher = teacher_stage(config, workdir, train_ds, val_ds)
  t_cfg, t_vars = teacher.config, teacher.variables
  if teacher.history is not None:
    histories[t_cfg.name] = teacher.history

  # Both student stages are built now, so that their compiles can be queued ahead (`announce_compiles`),
  # in a child process (config.run.precompile "process") or on two threads ("threads").
  s_stage, k_stage = student_stages(config, t_cfg, t_vars, train_ds)
  mode = precompile_mode(config)
  if mode == "process" and not compile_in_child(config, workdir):
    mode = "off"
  pre = precompile.Precompiler(enabled=mode != "off", workers=2)
  try:
    if pre.enabled:   # "process": these load what the child compiled from the persistent cache
      announce_compiles(pre, config, t_cfg, t_vars, s_stage, k_stage, train_ds, val_ds)
    rows["teacher"] = {"name": t_cfg.name, **cached_eval(t_cfg, t_vars, val_ds, teacher.dir, teacher.eval_tag)}
    pre.wait()

    s_vars = None
    if s_stage is not None:
      _log(f"stage: {config.name} without KD")
      s_dir = os.path.join(workdir, "student")
      s_vars, s_res = run_stage(s_stage, s_dir, val_ds)
      histories[f"{config.name}"] = s_res.history
      rows["student"] = {"name": f"{config.name}", **cached_eval(config, s_vars, val_ds, s_dir, "student")}

    _log(f"stage: {config.name} + KD ({config.distill.method})")
    k_dir = os.path.join(workdir, "student_kd")
    k_vars, k_res = run_stage(k_stage, k_dir, val_ds)
    histories[f"{config.name}+KD"] = k_res.history
    rows["student_kd"] = {"name": f"{config.name}+KD", **cached_eval(config, k_vars, val_ds, k_dir, "distill")}
  finally:
    pre.close()
  _log_seconds("loaded" if mode == "process" else "compiled", pre)

  _log("stage: batch-1 latency and parameters")
  lat_batch = first_eval_batch(val_ds)
  runs, warm = int(config.eval.latency_runs), int(config.eval.latency_warmup)
  t_lat = measure_latency(t_cfg, t_vars, lat_batch, runs, warm)
  s_lat = measure_latency(config, k_vars, lat_batch, runs, warm)   # same architecture with or without KD
  for key, v, lat in (("teacher", t_vars, t_lat), ("student", s_vars or k_vars, s_lat), ("student_kd", k_vars, s_lat)):
    if key in rows:
      rows[key].update(params=count_params(v), latency_ms=lat)
  for key in ("student", "student_kd"):
    if key in rows:
      try:
        rows[key]["cpr"] = cpr(rows[key]["latency_ms"], rows["teacher"]["latency_ms"], rows[key]["mAP"],
                               rows["teacher"]["mAP"])
      except ValueError as e:   # e.g. teacher mAP 0 on a very short demo run
        warnings.warn(f"CPR undefined for {key}: {e}")
        rows[key]["cpr"] = None
  dev = jax.devices()[0]
  device = f"{dev.platform}:{getattr(dev, 'device_kind', '')} x{jax.device_count()} ({os.cpu_count()} host cpus)"
  result = {"mode": "run", "config": config.name, "scale": config.scale, "workdir": workdir,
            "device": device, "host": host.cpu_info(), "seconds": round(time.time() - t0, 1),
            "models": rows}
  curve = validation_curves(histories, os.path.join(workdir, "validation_curve.png"),
                            custom=config.data.name == "custom")
  if curve:
    result["validation_curve"] = curve
  if config.data.name == "custom":
    result["livox_table"] = livox_rows_table(rows)
  fileio.write_json(os.path.join(workdir, "results.json"), result, indent=2)
  print(format_table(rows, result["device"]), file=sys.stderr, flush=True)
  if "livox_table" in result:
    print(result["livox_table"], file=sys.stderr, flush=True)
  return result


def validation_curves(histories: Mapping[str, Any], path: str, custom: bool = False) -> Optional[str]:
  """The validation mAP per epoch of every trained model on one plot (the paper's validation-curve
  figure); None when no model has a validation history (e.g. a loaded teacher only)."""
  from mambakd_jax.eval import plots
  runs = {k: v for k, v in histories.items() if v and any("mAP" in r for r in v)}
  if not runs:
    return None
  ends = {k: max(float(r["epoch"]) for r in v if "mAP" in r) for k, v in runs.items()}
  if len(set(ends.values())) > 1:   # e.g. a shipped teacher's own schedule: say so in the legend
    runs = {f"{k} ({ends[k]:g} epochs)": v for k, v in runs.items()}
  title = "Validation mAP over training epochs" + (" (Livox AP, 2 m)" if custom else "")
  return plots.plot_validation_curve(runs, path, title=title)


def livox_rows_table(rows: Mapping[str, Mapping[str, Any]]) -> str:
  """The paper's Livox table (latency, per-class AP, mAP) of the run's models."""
  from mambakd_jax.eval import livox
  table = {r["name"]: {"ap": r["per_class_ap"], "mAP": r["mAP"], "latency_ms": r.get("latency_ms")}
           for r in rows.values()}
  order = [c for c in livox.PAPER_CLASS_ORDER if all(c in t["ap"] for t in table.values())]
  return livox.livox_table(table, class_order=order)


def format_table(rows: Mapping[str, Mapping[str, Any]], device: str = "") -> str:
  """The final comparison table (params, latency, mAP, NDS, CPR)."""
  f = lambda v, spec: "-" if v is None else format(v, spec)
  lines = [f"{'model':<22}{'params (M)':>12}{'latency (ms)':>14}{'mAP':>8}{'NDS':>8}{'CPR':>8}"]
  for r in rows.values():
    p = r.get("params")
    lines.append(f"{r['name']:<22}{f(None if p is None else p / 1e6, '.3f'):>12}"
                 f"{f(r.get('latency_ms'), '.1f'):>14}{f(r.get('mAP'), '.4f'):>8}{f(r.get('NDS'), '.4f'):>8}"
                 f"{f(r.get('cpr'), '.3f'):>8}")
  if device:
    lines.append(f"latency device: {device}")
  return "\n".join(lines)
