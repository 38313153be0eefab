"""Shared helpers of the experiment scripts: config loading, seeds, JSON + Markdown results."""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
  sys.path.insert(0, REPO)
# The real LiDAR frames kept in the repository (sources and licences: tests/data/README.md).
SHARED_DATA = os.path.join(REPO, "tests", "data")


def enable_cache() -> None:
  """The persistent XLA cache of the main command (MAMBAKD_XLA_CACHE): seeds and methods share compiles."""
  from mambakd_jax.compile_cache import enable_compilation_cache
  enable_compilation_cache()


def load_config(name: str, scale: str = "demo"):
  """`configs/<name>.py:get_config(scale)` (name may also be a path); see pipeline.load_config_file."""
  from mambakd_jax.pipeline import load_config_file
  return load_config_file(name, scale)


def parse_seeds(s: str) -> List[int]:
  """"0,1,2" or "3" (= 0..2; a single seed k is "k,") -> list of ints, printed to stderr so a count
  is not mistaken for a seed."""
  s = str(s).strip()
  seeds = [int(v) for v in s.split(",") if v.strip()] if "," in s else list(range(int(s)))
  if not seeds or any(v < 0 for v in seeds):
    raise ValueError(f"--seeds needs a count >= 1 or a comma list of seeds >= 0, got {s!r}")
  print(f"[experiments] --seeds {s!r}: seeds {seeds} (a count N means 0..N-1; one seed k is 'k,')",
        file=sys.stderr, flush=True)
  return seeds


def machine() -> str:
  try:
    import jax
    dev = f"{jax.default_backend()} x{jax.device_count()} ({jax.devices()[0].device_kind})"
  except Exception:  # jax missing or no backend: still describe the host
    dev = "unknown accelerator"
  from mambakd_jax.bench import host
  return f"{platform.node()} | {host.describe()} | {dev}"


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
# Pipeline layer: thin wrappers over mambakd_jax.pipeline (train / distil / eval).
# ---------------------------------------------------------------------------------------------


def _seeded(config, seed: int):
  """Copy of `config` with train.seed = seed (model init, drop-path and batch order). The data
  subset (data.seed) stays fixed, so every method and seed sees the same training samples."""
  c = config.copy_and_resolve_references()
  c.train.seed = int(seed)
  return c


_DATASETS: Dict[Any, Any] = {}


def datasets(config, data_dir: str):
  """(train, val) datasets; the synthetic world lives once in `<data_dir>/data`. Cached per process."""
  from mambakd_jax import pipeline
  key = (os.path.abspath(data_dir), config.data.to_json_best_effort())
  if key not in _DATASETS:
    _DATASETS[key] = pipeline.datasets(config, data_dir)
  return _DATASETS[key]


def evaluate_workdir(config, workdir: str, data_dir: str, max_samples: Optional[int] = None) -> Dict[str, Any]:
  """nuScenes metrics (mAP, NDS, TP errors, per-class AP) of `<workdir>`'s latest checkpoint."""
  from mambakd_jax import pipeline
  step, variables = pipeline.restore_variables(workdir)
  _, val_ds = datasets(config, data_dir)
  m = pipeline.evaluate(config, variables, val_ds, max_samples)
  tp = m.get("tp_errors", {})
  for short, key in (("mATE", "trans_err"), ("mASE", "scale_err"), ("mAOE", "orient_err"),
                     ("mAVE", "vel_err"), ("mAAE", "attr_err")):
    m[short] = float(tp[key]) if key in tp else None
  m["checkpoint_step"] = int(step)
  return m


def train_and_eval(cfg, run_dir: str, args, seed: int, data_dir: str) -> Dict[str, Any]:
  """Trains `cfg` (seeded) in run_dir and evaluates it; cached in `<run_dir>/result.json`."""
  from mambakd_jax import pipeline

  def go():
    c = _seeded(cfg, seed)
    train_ds, val_ds = datasets(c, data_dir)
    t0 = time.time()
    _, res = pipeline.train_detector(c, run_dir, train_ds, val_ds, desc=c.name)
    ev = evaluate_workdir(c, run_dir, data_dir, args.eval_samples)
    return dict(ev, seed=seed, config=c.name, train_seconds=time.time() - t0,
                last_loss=float(res.last_metrics.get("loss", float("nan"))), history=res.history)
  return cached(run_dir, go)


def distill_and_eval(student_cfg, teacher_cfg, teacher_dir: str, run_dir: str, args, seed: int,
                     data_dir: str, method: str) -> Dict[str, Any]:
  """Distils (or, for method "none", trains) the student from the teacher checkpoint; cached."""
  from mambakd_jax import pipeline

  def go():
    c = _seeded(student_cfg, seed)
    c.distill.method = method
    train_ds, val_ds = datasets(c, data_dir)
    _, t_vars = pipeline.restore_variables(teacher_dir)
    t0 = time.time()
    _, res = pipeline.distill_student(c, _seeded(teacher_cfg, 0), t_vars, run_dir, train_ds, val_ds)
    ev = evaluate_workdir(c, run_dir, data_dir, args.eval_samples)
    return dict(ev, seed=seed, config=c.name, method=method, train_seconds=time.time() - t0,
                last_loss=float(res.last_metrics.get("loss", float("nan"))), history=res.history)
  return cached(run_dir, go)


def frozen_teacher(parser, args, t_cfg, s_cfg, data_dir: str) -> Tuple[str, Dict[str, Any]]:
  """(checkpoint dir, evaluation) of the teacher the KD scripts distil from: `--teacher-ckpt` (a folder
  with checkpoints/ and config.json, or builtin:<name>), which must match the student's model / data
  config, else `t_cfg` trained (seed 0) in `<workdir>/teacher/seed0`. Bad values end in parser.error."""
  if not args.teacher_ckpt:
    teacher_dir = os.path.join(args.workdir, "teacher", "seed0")
    return teacher_dir, train_and_eval(t_cfg, teacher_dir, args, 0, data_dir)
  from mambakd_jax import pipeline
  teacher_dir = pipeline.builtin_path(args.teacher_ckpt)
  if not os.path.isfile(os.path.join(teacher_dir, "config.json")):
    parser.error(f"--teacher-ckpt {args.teacher_ckpt}: no config.json in {teacher_dir}")
  diffs = pipeline.shipped_differences(pipeline.teacher_config(s_cfg), teacher_dir)
  if diffs:
    parser.error(f"--teacher-ckpt {args.teacher_ckpt} was trained with another model / data config: "
                 f"{', '.join(diffs[:6])}")
  return teacher_dir, cached(os.path.join(args.workdir, "teacher", "loaded"), lambda: dict(
      evaluate_workdir(t_cfg, teacher_dir, data_dir, args.eval_samples), seed=0, config=t_cfg.name,
      checkpoint=args.teacher_ckpt))


DETECTION_METRICS = ("mATE", "mASE", "mAOE", "mAVE", "mAAE", "mAP", "NDS")


def metric_rows(results: Mapping[str, Sequence[Mapping[str, Any]]], labels: Mapping[str, str]
                ) -> Tuple[List[List[str]], Dict[str, Any], List[str]]:
  """(table rows, {key: {metric: mean_std}}, header) over the runs of each key of `labels` (in order):
  mAP / NDS in %, TP errors as they are."""
  rows, summary = [], {}
  for key, label in labels.items():
    stats = {k: mean_std([r[k] for r in results[key]]) for k in DETECTION_METRICS}
    summary[key] = stats
    rows.append([label] + [pm(stats[k], 100.0 if k in ("mAP", "NDS") else 1.0,
                              ".2f" if k in ("mAP", "NDS") else ".3f") for k in DETECTION_METRICS])
  header = [f"{k} {'↑' if k in ('mAP', 'NDS') else '↓'}" for k in DETECTION_METRICS]
  return rows, summary, header


def predict(config, workdir: str, batch) -> Dict[str, Any]:
  """Decoded detections of sample 0 of a host batch (numpy boxes / scores / labels, valid rows)."""
  import jax
  import numpy as np
  from mambakd_jax import pipeline
  _, variables = pipeline.restore_variables(workdir)
  det = jax.device_get(pipeline.forward_fn(config)(variables, batch))
  m = np.asarray(det.mask[0], bool)
  return {"boxes": np.asarray(det.boxes[0])[m], "scores": np.asarray(det.scores[0])[m],
          "labels": np.asarray(det.labels[0])[m]}


# ---------------------------------------------------------------------------------------------
# CLI helpers shared by the table scripts.
# ---------------------------------------------------------------------------------------------


def add_common_args(p) -> None:
  p.add_argument("--scale", default="demo", help="demo (synthetic data) | nuscenes | tiny (smoke test)")
  p.add_argument("--subset", type=float, default=None,
                 help="fraction of the training set (the paper's tables: 0.2); default 1.0")
  p.add_argument("--seeds", default="3", help="number of seeds (N -> 0..N-1) or a comma list")
  p.add_argument("--workdir", required=True, help="runs, caches and the result tables go here")
  p.add_argument("--data-root", default="", help="nuScenes dataroot (with --scale nuscenes)")
  p.add_argument("--steps", type=int, default=None, help="override config.train.steps (quick runs)")
  p.add_argument("--epochs", type=int, default=None, help="override config.train.epochs")
  p.add_argument("--eval-samples", type=int, default=None, help="evaluate on the first N val samples")
  p.add_argument("--progress", action="store_true", help="show progress bars")
  p.add_argument("--teacher-steps", type=int, default=None,
                 help="override config.train.steps of the teacher only (default: --steps)")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="config override, repeatable, e.g. --set data.synthetic.scenes=10 "
                      "(VALUE is a Python literal, else a string)")


def configure(name: str, args) -> Any:
  """configs/<name>.py at args.scale with the CLI overrides applied (and the XLA cache switched on)."""
  enable_cache()
  cfg = load_config(name, args.scale)
  if args.data_root:
    cfg.data.root = args.data_root
    if cfg.data.name == "synthetic":
      cfg.data.name = "nuscenes"
  if args.subset is not None:
    cfg.data.subset = float(args.subset)
  if args.steps is not None:
    cfg.train.steps = int(args.steps)
  if args.epochs is not None:
    cfg.train.epochs = int(args.epochs)
  if name == "teacher" and getattr(args, "teacher_steps", None) is not None:
    cfg.train.steps = int(args.teacher_steps)
  for item in getattr(args, "set", None) or []:
    apply_override(cfg, item)
  return cfg


def apply_override(cfg, item: str) -> None:
  """Applies one "dotted.key=value" override to a ConfigDict (ValueError on unknown keys; ConfigDict's
  own type rules apply, e.g. an int for a float field becomes a float)."""
  import ast
  if "=" not in item:
    raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
  key, raw = (t.strip() for t in item.split("=", 1))
  try:
    value = ast.literal_eval(raw)
  except (ValueError, SyntaxError):
    value = raw
  node = cfg
  for k in key.split("."):
    if not hasattr(node, "keys") or k not in node:
      raise ValueError(f"--set {item!r}: unknown config key {key!r}")
    node = node[k]
  cfg.update_from_flattened_dict({key: value})


def cached(run_dir: str, fn) -> Dict[str, Any]:
  """Runs `fn()` once per run directory: its JSON result is kept in `<run_dir>/result.json`."""
  path = os.path.join(run_dir, "result.json")
  if os.path.isfile(path):
    with open(path) as f:
      return json.load(f)
  os.makedirs(run_dir, exist_ok=True)
  res = fn()
  with open(path, "w") as f:
    json.dump(res, f, indent=2, sort_keys=True, default=float)
  return res


def pm(stats: Mapping[str, Any], scale: float = 1.0, spec: str = ".2f") -> str:
  """"mean ± std (n)" of a mean_std dict."""
  if stats["mean"] is None:
    return "-"
  s = format(stats["mean"] * scale, spec)
  if stats["n"] > 1:
    s += " ± " + format(stats["std"] * scale, spec)
  return s
