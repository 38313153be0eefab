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
  --allow_changed_run  resume checkpoints written with other model / data / schedule settings (by
              default such a resume stops and names what differs).
List-valued keys take a Python literal: --config.data.voxel_size='[0.2, 0.2, 0.5]'.
Every mode prints its machine-readable result as one JSON line on stdout (logs go to stderr). Errors
in the inputs (flags, config keys, files, checkpoints) print one line `error: ...` on stderr and exit
with status 2; MAMBAKD_TRACEBACK=1 shows the traceback instead.
Environment: MAMBAKD_XLA_CACHE (persistent compilation cache dir, "" = off), MAMBAKD_NO_PROGRESS=1
(no progress bars); JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID (or a SLURM / Open MPI
launch) run it as one process of a multi-process job (README "Multi-host"; `python -m
mambakd_jax.launch --processes N -- ...` starts N on this machine).

Where a mode finds its model: `train` trains the config's detector in <workdir>/train; `distill` uses
the teacher of config.teacher.ckpt or <workdir>/teacher (training it first when absent) and distils into
<workdir>/student_kd; `eval`, `predict` and `export` use the newest checkpoint of <workdir>/checkpoints,
else <workdir>/student_kd, <workdir>/train, <workdir>/student (the first that exists).
"""

from __future__ import annotations

import ast
import json
import os
import sys
import warnings
from typing import Any, Dict, List, Optional, Tuple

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
_ALLOW_CHANGED = flags.DEFINE_bool("allow_changed_run", False,
                                   "Resume checkpoints written with other model / data / schedule settings.")
# The input errors main reports as one line (a traceback with MAMBAKD_TRACEBACK=1).
_USER_ERRORS = (ValueError, OSError, FloatingPointError)
_HINT = "(python -m mambakd_jax.main --helpshort lists the flags)"


def _fail(msg: str) -> None:
  print(f"error: {' '.join(str(msg).split())}", file=sys.stderr, flush=True)
  sys.exit(2)


def _config_path(argv: List[str]) -> Optional[str]:
  for i, a in enumerate(argv):
    if a == "--config" and i + 1 < len(argv):
      return argv[i + 1]
    if a.startswith("--config="):
      return a[len("--config="):]
  return None


def _split_list_overrides(argv: List[str]) -> Tuple[List[str], List[Tuple[str, Any]]]:
  """Takes `--config.a.b=[...]` / `=(...)` overrides out of argv (ml_collections cannot override
  list-valued fields); `main` applies them once the config is loaded."""
  rest, lists = [], []
  for a in argv:
    if a.startswith("--config.") and "=" in a:
      key, val = a[len("--config."):].split("=", 1)
      v = val.strip()
      if v[:1] in "[(" and v[-1:] in "])":
        try:
          lists.append((key, ast.literal_eval(v)))
          continue
        except (ValueError, SyntaxError):
          _fail(f"--config.{key}: cannot parse {val!r} as a list {_HINT}")
    rest.append(a)
  return rest, lists


_LIST_OVERRIDES: List[Tuple[str, Any]] = []


def _unquote(e: Exception) -> str:
  """ml_collections wraps a KeyError's repr (quotes, escaped newline) in its AttributeError."""
  msg = str(e.args[0]) if e.args else str(e)
  for _ in range(2):
    try:
      v = ast.literal_eval(msg)
    except (ValueError, SyntaxError):
      break
    if not isinstance(v, str):
      break
    msg = v
  return msg


def parse_flags(argv: List[str]) -> List[str]:
  """absl's flag parsing with one-line errors for a missing config file or an unknown config key."""
  path = _config_path(argv)
  if path is not None and not os.path.isfile(path.split(":", 1)[0]):
    _fail(f"config file {path.split(':', 1)[0]} not found {_HINT}")
  argv, lists = _split_list_overrides(argv)
  _LIST_OVERRIDES[:] = lists
  sys.argv = list(argv)   # config_flags picks the override flags to define from sys.argv
  try:
    return flags.FLAGS(argv)
  except flags.Error as e:
    _fail(f"{e} {_HINT}")
  except (AttributeError, KeyError) as e:   # ml_collections: an unknown key, with "Did you mean"
    msg = _unquote(e)
    key = msg.split("'")[1] if msg.count("'") >= 2 else ""
    flag = next((a.split("=", 1)[0] for a in argv if a.startswith("--config.") and key
                 and a.split("=", 1)[0].endswith("." + key)), None)
    _fail(f"unknown config key{' ' + flag if flag else ''}: {msg} {_HINT}")
  except OSError as e:
    _fail(f"cannot load the config: {e} {_HINT}")
  return argv


def _apply_list_overrides(config, overrides: List[Tuple[str, Any]]) -> None:
  for key, value in overrides:
    node, parts = config, key.split(".")
    try:
      for p in parts[:-1]:
        node = getattr(node, p)
      old = getattr(node, parts[-1])
    except AttributeError as e:
      msg = _unquote(e)
      _fail(f"unknown config key --config.{key}: {msg} {_HINT}")
    if not isinstance(old, (list, tuple)):
      _fail(f"--config.{key} is {type(old).__name__}, not a list {_HINT}")
    setattr(node, parts[-1], type(old)(value))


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
    step, variables = pipeline.restore_model(config, d)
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


def read_points(config, path: str):
  """The point file, validated (it must hold points); warns when no point lies inside the range."""
  import numpy as np
  from mambakd_jax.data import io as pio
  pts = pio.load_points(path, allow_empty=False)
  r = np.asarray(config.data.point_cloud_range, np.float32)
  inside = np.all((pts[:, :3] >= r[:3]) & (pts[:, :3] < r[3:]), axis=1)
  if not inside.any():
    warnings.warn(f"{path}: none of its {len(pts)} points lies inside the point-cloud range "
                  f"{[float(x) for x in r]} (config.data.point_cloud_range); expect no detections")
  return pts


def _output_file(workdir: str, name: str) -> Tuple[str, str]:
  """(final path, temporary path) in `workdir`, checking it is writable before any compute."""
  os.makedirs(workdir, exist_ok=True)
  tmp = os.path.join(workdir, f".{name}.{os.getpid()}.tmp")
  open(tmp, "w").close()   # raises here when the directory is not writable
  return os.path.join(workdir, name), tmp


def mode_complexity(config, points_path: Optional[str]) -> Dict[str, Any]:
  from mambakd_jax.bench.complexity import measure_complexity
  pts = read_points(config, points_path) if points_path else None
  r = measure_complexity(config, pts, runs=int(config.eval.latency_runs), warmup=int(config.eval.latency_warmup),
                         staged=bool(config.eval.get("complexity_staged", True)))
  return {"mode": "complexity", "config": config.name, **r}


def mode_train(config, workdir: str) -> Dict[str, Any]:
  from mambakd_jax import pipeline
  train_ds, val_ds = pipeline.datasets(config, workdir)
  d = os.path.join(workdir, "train")
  variables, res = pipeline.train_detector(config, d, train_ds, val_ds, desc="train")
  m = pipeline.cached_eval(config, variables, val_ds, d, "train")
  return {"mode": "train", "config": config.name, "workdir": d, "steps_run": res.steps_run,
          "resumed_from": res.resumed_from, "final_loss": res.last_metrics.get("loss"), **m}


def mode_distill(config, workdir: str) -> Dict[str, Any]:
  from mambakd_jax import pipeline
  train_ds, val_ds = pipeline.datasets(config, workdir)
  teacher = pipeline.teacher_stage(config, workdir, train_ds, val_ds)
  d = os.path.join(workdir, "student_kd")
  variables, res = pipeline.distill_student(config, teacher.config, teacher.variables, d, train_ds, val_ds)
  m = pipeline.cached_eval(config, variables, val_ds, d, "distill")
  return {"mode": "distill", "config": config.name, "method": str(config.distill.method), "workdir": d,
          "steps_run": res.steps_run, "resumed_from": res.resumed_from,
          "final_loss": res.last_metrics.get("loss"), "kd_feat": res.last_metrics.get("kd_feat"), **m}


def mode_eval(config, workdir: str) -> Dict[str, Any]:
  from mambakd_jax import pipeline
  variables, d, step = _load_variables(config, workdir, allow_fresh=False)
  _, val_ds = pipeline.datasets(config, workdir)
  m = pipeline.evaluate(config, variables, val_ds)
  return {"mode": "eval", "config": config.name, "checkpoint_dir": d, "step": step, **m}


def mode_predict(config, workdir: str, points_path: Optional[str]) -> Dict[str, Any]:
  if not points_path:
    raise ValueError("--mode predict needs --points FILE (.pcd.bin, .bin, .npy or .csv)")
  # Everything that can fail on the inputs is checked before the model is loaded or compiled.
  pts = read_points(config, points_path)
  base = os.path.basename(points_path)
  for suf in (".pcd.bin", ".bin", ".npy", ".csv"):
    if base.endswith(suf):
      base = base[:-len(suf)]
      break
  out, tmp = _output_file(workdir, f"predictions_{base}.json")
  try:
    return _predict(config, workdir, points_path, pts, out, tmp)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def _predict(config, workdir: str, points_path: str, pts, out: str, tmp: str) -> Dict[str, Any]:
  import jax
  import numpy as np
  from mambakd_jax import pipeline
  from mambakd_jax.bench.complexity import frame_batch
  variables, d, step = _load_variables(config, workdir, allow_fresh=True)
  batch = frame_batch(config, pts)
  det = jax.device_get(pipeline.forward_fn(config)(variables, batch))
  names = list(config.data.class_names)
  boxes = []
  for b, s, lab, m in zip(det.boxes[0], det.scores[0], det.labels[0], det.mask[0]):
    if not m:
      continue
    b = np.asarray(b, np.float64)
    boxes.append({"center": b[:3].tolist(), "size": b[3:6].tolist(), "yaw": float(b[6]),
                  "velocity": b[7:9].tolist(), "label": int(lab), "class_name": names[int(lab)],
                  "score": float(s)})
  with open(tmp, "w") as f:
    json.dump({"points": os.path.abspath(points_path), "checkpoint_dir": d, "step": step,
               "num_points": int(len(pts)), "detections": boxes}, f, indent=2)
  os.replace(tmp, out)
  from mambakd_jax.eval import plots
  r = [float(v) for v in config.data.point_cloud_range]
  pred = np.asarray([b["center"] + b["size"] + [b["yaw"]] for b in boxes], np.float64).reshape(-1, 7)
  picture = plots.bev_plot(pts, None, pred, out[:-len(".json")] + ".png",
                           pred_scores=np.asarray([b["score"] for b in boxes]),
                           pred_labels=np.asarray([b["label"] for b in boxes], np.int64), class_names=names,
                           extent=(r[0], r[3], r[1], r[4]), title=f"{config.name}: {os.path.basename(points_path)}")
  return {"mode": "predict", "config": config.name, "points": points_path, "output": out,
          "bev_picture": picture, "checkpoint_dir": d, "fresh_weights": d is None, "num_detections": len(boxes)}


def mode_export(config, workdir: str) -> Dict[str, Any]:
  from mambakd_jax.deploy.export import export_detector, operating_points_of
  variables, d, step = _load_variables(config, workdir, allow_fresh=False)
  out = export_detector(config, variables, os.path.join(workdir, "export"), checkpoint_step=int(step),
                        source=os.path.abspath(d), **operating_points_of(d, int(step)))
  return {"mode": "export", "config": config.name, "checkpoint_dir": d, "step": step, "artifact": out}


def main(argv) -> None:
  if len(argv) > 1:
    _fail(f"unexpected arguments {argv[1:]} {_HINT}")
  absl_logging.set_verbosity(absl_logging.WARNING)   # orbax logs every save at INFO
  try:
    config = _CONFIG.value
  except OSError as e:
    _fail(f"cannot load the config: {e} {_HINT}")
  if config is None:
    _fail(f"--config is required, e.g. --config configs/student_h.py {_HINT}")
  _apply_list_overrides(config, _LIST_OVERRIDES)
  from mambakd_jax.config import check_pruning
  try:
    check_pruning(config)
  except ValueError as e:
    _fail(f"{e} {_HINT}")
  if _ALLOW_CHANGED.value:
    from mambakd_jax.train.loop import ALLOW_CHANGED_RUN_ENV
    os.environ[ALLOW_CHANGED_RUN_ENV] = "1"
  workdir = os.path.abspath(_WORKDIR.value or os.path.join("workdir", str(config.name)))
  if os.environ.get("MAMBAKD_TRACEBACK", "") not in ("", "0"):
    _run(config, workdir, _MODE.value)
    return
  from mambakd_jax.train.checkpoint import NoRestorableCheckpointError
  try:
    _run(config, workdir, _MODE.value)
  except _USER_ERRORS + (NoRestorableCheckpointError,) as e:
    _fail(f"{e}")


def _run(config, workdir: str, mode: str) -> None:
  enable_compilation_cache()
  # Every mode joins a multi-process job the environment describes (before any device is touched).
  from mambakd_jax.train.sharding import maybe_initialize_distributed
  maybe_initialize_distributed()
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
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()   # before any work: glibc reads its tunables at process start
  app.run(main, flags_parser=parse_flags)
