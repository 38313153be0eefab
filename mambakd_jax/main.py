r"""Command line entry point (absl + ml_collections, in the style of the Flax examples).

  python -m mambakd_jax.main --config configs/student_h.py                 # whole pipeline (mode run)
  python -m mambakd_jax.main --config configs/student_h.py:tiny --workdir /tmp/w
  python -m mambakd_jax.main --config configs/teacher.py --mode params
  python -m mambakd_jax.main --config configs/student_h.py --mode train --config.train.steps=10
  python -m mambakd_jax.main --config configs/student_h.py --mode predict --points frame.pcd.bin

Flags:
  --config    a configs/*.py file, optionally `:scale` (demo | nuscenes | livox | tiny); any key can be
              overridden, e.g. --config.train.epochs=2 --config.data.root=/data/nuscenes.
  --workdir   output directory (default ./workdir/<config.name>); re-running resumes.
  --mode      run (default) | params | complexity | train | distill | eval | predict | export.
  --points    a point-cloud file (.pcd.bin, .bin, .npy, .csv) for predict / complexity.
Every mode prints its machine-readable result as one JSON line on stdout (logs go to stderr).
Environment: MAMBAKD_XLA_CACHE (persistent compilation cache dir, "" = off), MAMBAKD_NO_PROGRESS=1
(no progress bars).

Where a mode finds its model: `train` trains the config's detector in <workdir>/train; `distill` uses
the teacher of config.teacher.ckpt or <workdir>/teacher (training it first when absent) and distils into
<workdir>/student_kd; `eval`, `predict` and `export` use the newest checkpoint of <workdir>/checkpoints,
else <workdir>/student_kd, <workdir>/train, <workdir>/student (the first that exists).
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from typing import Any, Dict, Optional, Tuple

from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from mambakd_jax.compile_cache import enable_compilation_cache

MODES = ("run", "params", "complexity", "train", "distill", "eval", "predict", "export")

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file (configs/*.py[:scale]).",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Working directory (default ./workdir/<config name>).")
_MODE = flags.DEFINE_enum("mode", "run", MODES, "What to do.")
_POINTS = flags.DEFINE_string("points", None, "Point-cloud file for --mode predict / complexity.")


def _emit(result: Dict[str, Any]) -> None:
  print(json.dumps(result, default=_json_default), flush=True)


def _json_default(o: Any):
  import numpy as np
  if isinstance(o, (np.integer,)):
    return int(o)
  if isinstance(o, (np.floating,)):
    return float(o)
  if isinstance(o, np.ndarray):
    return o.tolist()
  return str(o)


def _model_dir(workdir: str) -> Optional[str]:
  """The directory whose checkpoints eval/predict/export use (see module docstring)."""
  for d in (workdir, os.path.join(workdir, "student_kd"), os.path.join(workdir, "train"),
            os.path.join(workdir, "student")):
    ck = os.path.join(d, "checkpoints")
    if os.path.isdir(ck) and any(n.isdigit() for n in os.listdir(ck)):
      return d
  return None


def _load_variables(config, workdir: str, allow_fresh: bool) -> Tuple[Dict[str, Any], Optional[str], int]:
  import jax
  from mambakd_jax import pipeline
  from mambakd_jax.bench.complexity import frame_batch
  from mambakd_jax.train import loop
  d = _model_dir(workdir)
  if d is not None:
    step, variables = pipeline.restore_variables(d)
    return variables, d, step
  if not allow_fresh:
    raise ValueError(f"no checkpoint under {workdir} (looked in ., student_kd/, train/, student/); "
                     "run --mode run / train / distill first")
  warnings.warn(f"no checkpoint under {workdir}: using freshly initialised weights")
  fns = loop.detector_fns(config)
  return fns.init(jax.random.PRNGKey(int(config.train.seed)), frame_batch(config, None)), None, 0


def mode_params(config) -> Dict[str, Any]:
  from mambakd_jax.bench.complexity import count_params
  total, by_module = count_params(config, by_module=True)
  return {"mode": "params", "config": config.name, "scale": config.scale, "params": int(total),
          "params_m": round(total / 1e6, 4), "by_module": {k: int(v) for k, v in by_module.items()}}


def mode_complexity(config, points_path: Optional[str]) -> Dict[str, Any]:
  from mambakd_jax.bench.complexity import load_points, measure_complexity
  pts = load_points(points_path) if points_path else None
  r = measure_complexity(config, pts, runs=int(config.eval.latency_runs), warmup=int(config.eval.latency_warmup))
  return {"mode": "complexity", "config": config.name, **r}


def mode_train(config, workdir: str) -> Dict[str, Any]:
  from mambakd_jax import pipeline
  train_ds, val_ds = pipeline.datasets(config, workdir)
  d = os.path.join(workdir, "train")
  variables, res = pipeline.train_detector(config, d, train_ds, val_ds, desc="train")
  m = pipeline._cached_eval(config, pipeline.loop.detector_fns(config), variables, val_ds, d, "train")
  return {"mode": "train", "config": config.name, "workdir": d, "steps_run": res.steps_run,
          "resumed_from": res.resumed_from, "final_loss": res.last_metrics.get("loss"), **m}


def mode_distill(config, workdir: str) -> Dict[str, Any]:
  from mambakd_jax import pipeline
  train_ds, val_ds = pipeline.datasets(config, workdir)
  t_cfg = pipeline.teacher_config(config)
  if str(config.teacher.ckpt):
    _, t_vars = pipeline.restore_variables(str(config.teacher.ckpt))
  else:
    t_vars, _ = pipeline.train_detector(t_cfg, os.path.join(workdir, "teacher"), train_ds, val_ds, desc="teacher")
  d = os.path.join(workdir, "student_kd")
  variables, res = pipeline.distill_student(config, t_cfg, t_vars, d, train_ds, val_ds)
  m = pipeline._cached_eval(config, pipeline.loop.detector_fns(config), variables, val_ds, d, "distill")
  return {"mode": "distill", "config": config.name, "method": str(config.distill.method), "workdir": d,
          "steps_run": res.steps_run, "resumed_from": res.resumed_from,
          "final_loss": res.last_metrics.get("loss"), "kd_feat": res.last_metrics.get("kd_feat"), **m}


def mode_eval(config, workdir: str) -> Dict[str, Any]:
  from mambakd_jax import pipeline
  variables, d, step = _load_variables(config, workdir, allow_fresh=False)
  _, val_ds = pipeline.datasets(config, workdir)
  m = pipeline.evaluate(config, pipeline.loop.detector_fns(config), variables, val_ds)
  return {"mode": "eval", "config": config.name, "checkpoint_dir": d, "step": step, **m}


def mode_predict(config, workdir: str, points_path: Optional[str]) -> Dict[str, Any]:
  import jax
  import numpy as np
  from mambakd_jax.bench.complexity import frame_batch, load_points
  from mambakd_jax.train import loop
  if not points_path:
    raise ValueError("--mode predict needs --points FILE (.pcd.bin, .bin, .npy or .csv)")
  variables, d, step = _load_variables(config, workdir, allow_fresh=True)
  pts = load_points(points_path)
  batch = frame_batch(config, pts)
  fns = loop.detector_fns(config)
  det = jax.device_get(jax.jit(lambda v, b: fns.decode(fns.apply(v, b, False, None)[0]))(variables, batch))
  names = list(config.data.class_names)
  boxes = []
  for b, s, lab, m in zip(det.boxes[0], det.scores[0], det.labels[0], det.mask[0]):
    if not m:
      continue
    b = np.asarray(b, np.float64)
    boxes.append({"center": b[:3].tolist(), "size": b[3:6].tolist(), "yaw": float(b[6]),
                  "velocity": b[7:9].tolist(), "label": int(lab), "class_name": names[int(lab)],
                  "score": float(s)})
  os.makedirs(workdir, exist_ok=True)
  base = os.path.basename(points_path)
  for suf in (".pcd.bin", ".bin", ".npy", ".csv"):
    if base.endswith(suf):
      base = base[:-len(suf)]
      break
  out = os.path.join(workdir, f"predictions_{base}.json")
  with open(out, "w") as f:
    json.dump({"points": os.path.abspath(points_path), "checkpoint_dir": d, "step": step,
               "num_points": int(len(pts)), "detections": boxes}, f, indent=2)
  return {"mode": "predict", "config": config.name, "points": points_path, "output": out,
          "checkpoint_dir": d, "fresh_weights": d is None, "num_detections": len(boxes)}


def mode_export(config, workdir: str) -> Dict[str, Any]:
  from mambakd_jax.deploy.export import export_detector
  variables, d, step = _load_variables(config, workdir, allow_fresh=False)
  out = export_detector(config, variables, os.path.join(workdir, "export"), checkpoint_step=int(step),
                        source=os.path.abspath(d))
  return {"mode": "export", "config": config.name, "checkpoint_dir": d, "step": step, "artifact": out}


def main(argv) -> None:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  absl_logging.set_verbosity(absl_logging.WARNING)   # orbax logs every save at INFO
  config = _CONFIG.value
  if config is None:
    raise app.UsageError("--config is required, e.g. --config configs/student_h.py")
  from mambakd_jax.config import check_pruning
  try:
    check_pruning(config)
  except ValueError as e:
    raise app.UsageError(str(e)) from e
  workdir = os.path.abspath(_WORKDIR.value or os.path.join("workdir", str(config.name)))
  mode = _MODE.value
  enable_compilation_cache()
  if mode == "params":
    result = mode_params(config)
  elif mode == "complexity":
    result = mode_complexity(config, _POINTS.value)
  elif mode == "run":
    from mambakd_jax import pipeline
    result = pipeline.run(config, workdir)
  elif mode == "train":
    result = mode_train(config, workdir)
  elif mode == "distill":
    result = mode_distill(config, workdir)
  elif mode == "eval":
    result = mode_eval(config, workdir)
  elif mode == "predict":
    result = mode_predict(config, workdir, _POINTS.value)
  else:
    result = mode_export(config, workdir)
  _emit(result)


if __name__ == "__main__":
  app.run(main)
