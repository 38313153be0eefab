"""Shared helpers of the experiment scripts: config loading, seeds, JSON + Markdown results."""

from __future__ import annotations

import datetime
import math
import importlib.util
import json
import os
import platform
import sys
from typing import Any, Dict, List, Mapping, Optional, Sequence

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
  sys.path.insert(0, REPO)
SHARED_DATA = os.path.normpath(os.path.join(REPO, "..", "shared", "data"))


def load_config(name: str, scale: str = "demo"):
  """`configs/<name>.py:get_config(scale)` (name may also be a path to a config file)."""
  path = name if name.endswith(".py") else os.path.join(REPO, "configs", f"{name}.py")
  if not os.path.isfile(path):
    raise ValueError(f"config {name!r} not found at {path}")
  spec = importlib.util.spec_from_file_location(f"_cfg_{os.path.basename(path)[:-3]}", path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod.get_config(scale)


def parse_seeds(s: str) -> List[int]:
  """"0,1,2" or "3" (= 0..2) -> list of ints."""
  s = str(s).strip()
  if "," in s:
    return [int(v) for v in s.split(",") if v.strip()]
  n = int(s)
  if n < 1:
    raise ValueError(f"--seeds must be >= 1 or a comma list, got {s!r}")
  return list(range(n))


def machine() -> str:
  try:
    import jax
    dev = f"{jax.default_backend()} x{jax.device_count()} ({jax.devices()[0].device_kind})"
  except Exception:  # jax missing or no backend: still describe the host
    dev = "unknown accelerator"
  return f"{platform.node()} | {platform.processor() or platform.machine()} | {os.cpu_count()} cores | {dev}"


def now() -> str:
  return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def fmt(v: Any, spec: str = ".3f") -> str:
  if v is None:
    return "-"
  if isinstance(v, float):
    return format(v, spec)
  return str(v)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
  lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
  for r in rows:
    lines.append("| " + " | ".join(fmt(v) for v in r) + " |")
  return "\n".join(lines)


def write_results(workdir: str, stem: str, payload: Mapping[str, Any], markdown: str) -> Dict[str, str]:
  """Writes `<workdir>/<stem>.json` and `<workdir>/<stem>.md`; returns their paths."""
  os.makedirs(workdir, exist_ok=True)
  jp, mp = os.path.join(workdir, f"{stem}.json"), os.path.join(workdir, f"{stem}.md")
  with open(jp, "w") as f:
    json.dump(payload, f, indent=2, sort_keys=True, default=float)
  with open(mp, "w") as f:
    f.write(markdown.rstrip() + "\n")
  return {"json": jp, "markdown": mp}


def header_lines(title: str, argv: Optional[Sequence[str]] = None) -> str:
  cmd = " ".join(["python"] + list(argv if argv is not None else sys.argv))
  return f"# {title}\n\nMachine: {machine()}  \nDate: {now()}  \nCommand: `{cmd}`\n"


def mean_std(values: Sequence[float]) -> Dict[str, Optional[float]]:
  vals = [float(v) for v in values if v is not None]
  if not vals:
    return {"mean": None, "std": None, "n": 0}
  m = sum(vals) / len(vals)
  sd = (sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) ** 0.5 if len(vals) > 1 else 0.0
  return {"mean": m, "std": sd, "n": len(vals)}


# ---------------------------------------------------------------------------------------------
# Pipeline layer: train / distil / evaluate / predict through mambakd_jax's Python API
# (train/loop.py, distill/step.py, distill/baselines.py, eval/nuscenes_metrics.py).
# ---------------------------------------------------------------------------------------------


def _seeded(config, seed: int):
  c = config.copy_and_resolve_references()
  c.train.seed = int(seed)
  c.data.seed = int(seed)
  return c


def _datasets(config, data_dir: str, train: bool = True):
  from mambakd_jax.data.pipeline import make_dataset
  split = config.data.train_split if train else config.data.val_split
  return make_dataset(config, split, train=train, workdir=data_dir, progress=False)


def _subset(ds, fraction: float, seed: int):
  """Keeps a seeded `fraction` of the training samples (the paper's 20 % runs)."""
  if fraction >= 1.0:
    return ds
  if not 0.0 < fraction < 1.0:
    raise ValueError(f"--subset must be in (0, 1], got {fraction}")
  import numpy as np
  n = len(ds.indices)
  k = max(1, int(round(fraction * n)))
  ds.indices = np.sort(np.random.default_rng([seed, 2024]).choice(np.asarray(ds.indices), k, replace=False))
  return ds


def save_config(config, workdir: str) -> None:
  os.makedirs(workdir, exist_ok=True)
  with open(os.path.join(workdir, "config.json"), "w") as f:
    f.write(config.to_json_best_effort(indent=2))


def restore_variables(workdir: str):
  """(variables {"params", "batch_stats"}, step, meta) of `<workdir>/checkpoints` (latest good)."""
  from mambakd_jax.train.checkpoint import Checkpointer
  ck = Checkpointer(os.path.join(workdir, "checkpoints"), async_save=False)
  try:
    r = ck.restore(None)
  finally:
    ck.close()
  if r is None:
    raise ValueError(f"no checkpoint in {workdir}/checkpoints")
  step, state, meta = r
  params = state["params"]
  if isinstance(params, dict) and "detector" in params:
    params = params["detector"]
  return {"params": params, "batch_stats": state.get("batch_stats") or {}}, int(step), meta


def _example_batch(ds):
  return ds.get_batch(list(range(min(len(ds), 1))) or [0])


def train_detector(config, workdir: str, *, seed: int = 0, data_dir: Optional[str] = None,
                   subset: float = 1.0, progress: bool = False) -> Dict[str, Any]:
  """Trains (or resumes) one detector in `workdir`; returns {workdir, steps, last_loss}."""
  import jax
  from mambakd_jax.train import loop
  cfg = _seeded(config, seed)
  data_dir = data_dir or os.path.join(workdir, "data_root")
  ds = _subset(_datasets(cfg, data_dir), subset, seed)
  fns = loop.detector_fns(cfg)
  sampler = loop.StepSampler(ds, int(cfg.train.batch_size), seed=seed)
  total = loop.total_train_steps(cfg.train, sampler.steps_per_epoch)
  variables = fns.init(jax.random.PRNGKey(seed), ds.get_batch(list(range(int(cfg.train.batch_size)))))
  state = loop.create_state(cfg.train, variables, total, jax.random.PRNGKey(seed + 1))
  lr = loop.lr_schedule(cfg.train, total)
  step = jax.jit(loop.make_train_step(fns, lr))
  save_config(cfg, workdir)
  res = loop.run_loop(workdir=workdir, train_config=cfg.train, state=state, step_fn=step, sampler=sampler,
                      total_steps=total, desc=cfg.name, progress=progress)
  return {"workdir": workdir, "steps": total, "last_loss": float(res.last_metrics.get("loss", float("nan")))}


def distill_student(student_cfg, teacher_cfg, teacher_workdir: str, workdir: str, *,
                    method: Optional[str] = None, seed: int = 0, data_dir: Optional[str] = None,
                    subset: float = 1.0, progress: bool = False) -> Dict[str, Any]:
  """Distils `student_cfg` from the teacher checkpoint with `method` (default
  student_cfg.distill.method): "ours" uses distill/step.py, the baselines distill/baselines.py."""
  import jax
  from mambakd_jax.distill import baselines as bl
  from mambakd_jax.train import loop
  cfg = _seeded(student_cfg, seed)
  method = str(method or cfg.distill.method)
  cfg.distill.method = method
  data_dir = data_dir or os.path.join(workdir, "data_root")
  ds = _subset(_datasets(cfg, data_dir), subset, seed)
  s_fns, t_fns = loop.detector_fns(cfg), loop.detector_fns(teacher_cfg)
  t_vars, _, _ = restore_variables(teacher_workdir)
  sampler = loop.StepSampler(ds, int(cfg.train.batch_size), seed=seed)
  total = loop.total_train_steps(cfg.train, sampler.steps_per_epoch)
  ex = ds.get_batch(list(range(int(cfg.train.batch_size))))
  rng = jax.random.PRNGKey(seed)
  s_vars = s_fns.init(rng, ex)
  lr = loop.lr_schedule(cfg.train, total)
  extra_info: Dict[str, Any] = {}
  if method == "none":
    state = loop.create_state(cfg.train, s_vars, total, jax.random.PRNGKey(seed + 1))
    step = jax.jit(loop.make_train_step(s_fns, lr))
    args: tuple = ()
  elif method == "ours":
    from mambakd_jax.distill import step as dstep
    from mambakd_jax.distill.projectors import make_projector
    proj = make_projector(str(cfg.distill.projector), int(teacher_cfg.model.backbone3d.feature_dim), cfg.model)
    p_params = dstep.init_projector(proj, s_fns.apply, s_vars, ex, jax.random.fold_in(rng, 7),
                                    str(cfg.distill.feature_source))
    state = loop.create_state(cfg.train, s_vars, total, jax.random.PRNGKey(seed + 1),
                              extra_params={"projector": p_params})
    spec = dstep.DistillSpec.from_config(cfg)
    step = jax.jit(dstep.make_distill_step(s_fns, t_fns, proj, spec, lr))
    args = (t_vars,)
  elif method in bl.BASELINES:
    kb = cfg.distill.baseline
    if method == "sparsekd" and bool(kb.sparsekd_tgi):
      s_vars, counts = bl.sparsekd_init(t_vars, s_vars, teacher_cfg.model, cfg.model)
      extra_info["tgi"] = counts
    kd = bl.make_baseline(cfg, method)
    kd_vars = bl.init_baseline(kd, s_fns, s_vars, t_fns, t_vars, ex, jax.random.fold_in(rng, 7))
    state = loop.create_state(cfg.train, s_vars, total, jax.random.PRNGKey(seed + 1),
                              extra_params={"kd": kd_vars})
    thr = None
    if method == "sparsekd" and bool(kb.sparsekd_label_kd):
      thr = [float(kb.sparsekd_score_thresh)] * len(cfg.data.class_names)
    step = jax.jit(bl.make_baseline_distill_step(s_fns, t_fns, kd, lr, thr))
    args = (t_vars,)
  else:
    raise ValueError(f"unknown distillation method {method!r}")
  save_config(cfg, workdir)
  res = loop.run_loop(workdir=workdir, train_config=cfg.train, state=state, step_fn=step, sampler=sampler,
                      total_steps=total, step_args=args, desc=f"{cfg.name}+{method}", progress=progress)
  out = {"workdir": workdir, "steps": total, "method": method,
         "last_loss": float(res.last_metrics.get("loss", float("nan")))}
  out.update(extra_info)
  return out


def _points_in_box_count(points, box) -> int:
  import numpy as np
  c, s = math.cos(box[6]), math.sin(box[6])
  d = points[:, :3] - box[:3]
  lx = d[:, 0] * c + d[:, 1] * s
  ly = -d[:, 0] * s + d[:, 1] * c
  return int(np.sum((np.abs(lx) <= box[3] / 2) & (np.abs(ly) <= box[4] / 2) & (np.abs(d[:, 2]) <= box[5] / 2)))


def _to_box_array(sample_ids, boxes, labels, scores=None, points=None):
  import numpy as np
  from mambakd_jax.eval import nuscenes_metrics as nm
  boxes = np.asarray(boxes, np.float64).reshape(-1, 9)
  num_pts = None
  if points is not None:
    num_pts = np.array([_points_in_box_count(points[i], b) for i, b in zip(sample_ids, boxes)], np.int64)
  return nm.make_boxes(np.asarray(sample_ids), boxes[:, :3], boxes[:, [4, 3, 5]], np.asarray(labels),
                       yaw=boxes[:, 6], velocity=boxes[:, 7:9], score=scores,
                       ego_dist=np.hypot(boxes[:, 0], boxes[:, 1]), num_pts=num_pts)


def evaluate(config, workdir: str, *, data_dir: Optional[str] = None, max_samples: Optional[int] = None,
             batch_size: int = 1) -> Dict[str, Any]:
  """nuScenes detection metrics of `<workdir>`'s latest checkpoint on the validation split.

  In-memory, in the LiDAR frame (ego distance = |xy|, GT point counts from the sample's points),
  with the devkit's class ranges and filters (`eval/nuscenes_metrics.evaluate_boxes`).
  """
  import jax
  import numpy as np
  from mambakd_jax.eval import nuscenes_metrics as nm
  from mambakd_jax.train import loop
  if list(config.data.class_names) != list(nm.DetectionConfig().class_names):
    raise ValueError("evaluate() computes nuScenes metrics: it needs the 10 nuScenes classes")
  data_dir = data_dir or os.path.join(workdir, "data_root")
  ds = _datasets(config, data_dir, train=False)
  fns = loop.detector_fns(config)
  variables, step, _ = restore_variables(workdir)
  fwd = jax.jit(lambda v, b: fns.decode(fns.apply(v, b, False, jax.random.PRNGKey(0))[0]))
  n = len(ds) if max_samples is None else min(len(ds), int(max_samples))
  gts, preds = [], []
  for start in range(0, n, batch_size):
    idx = list(range(start, min(n, start + batch_size)))
    b = ds.get_batch(idx + [idx[-1]] * (batch_size - len(idx)))
    det = jax.device_get(fwd(variables, b))
    for j, sid in enumerate(idx):
      pts = b["points"][j][b["point_mask"][j]]
      gm = b["gt_mask"][j]
      gts.append(_to_box_array(np.full(gm.sum(), sid), b["gt_boxes"][j][gm], b["gt_labels"][j][gm],
                               points={sid: pts} if gm.any() else None))
      pm = np.asarray(det.mask[j], bool)
      preds.append(_to_box_array(np.full(pm.sum(), sid), np.asarray(det.boxes[j])[pm],
                                 np.asarray(det.labels[j])[pm], np.asarray(det.scores[j])[pm]))
  gt, pred = np.concatenate(gts), np.concatenate(preds)
  s = nm.evaluate_boxes(gt, pred)
  tp = s["tp_errors"]
  return {"mAP": float(s["mean_ap"]), "NDS": float(s["nd_score"]), "mATE": float(tp["trans_err"]),
          "mASE": float(tp["scale_err"]), "mAOE": float(tp["orient_err"]), "mAVE": float(tp["vel_err"]),
          "mAAE": float(tp["attr_err"]), "per_class_ap": {k: float(v) for k, v in s["mean_dist_aps"].items()},
          "num_samples": n, "checkpoint_step": step}


def predict(config, workdir: str, batch) -> Dict[str, Any]:
  """Decoded detections of sample 0 of a host batch (numpy boxes/scores/labels, valid rows)."""
  import jax
  import numpy as np
  from mambakd_jax.train import loop
  fns = loop.detector_fns(config)
  variables, _, _ = restore_variables(workdir)
  det = jax.device_get(jax.jit(lambda v, b: fns.decode(fns.apply(v, b, False, jax.random.PRNGKey(0))[0]))(
      variables, batch))
  m = np.asarray(det.mask[0], bool)
  return {"boxes": np.asarray(det.boxes[0])[m], "scores": np.asarray(det.scores[0])[m],
          "labels": np.asarray(det.labels[0])[m]}
