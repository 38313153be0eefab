"""Turns a trained teacher run into the checkpoint shipped with the package (`mambakd_jax/assets/`).

    # 1. train the demo teacher from seed 0 on the main job's default synthetic data
    python -m mambakd_jax.main --config configs/teacher.py --mode train --workdir runs/teacher_demo \
        --config.train.steps=400 --config.train.eval_every_epochs=1000 --config.train.ckpt_every_steps=20
    # 2. ship its variables (no optimizer state) and record its validation metrics
    python experiments/ship_teacher.py --workdir runs/teacher_demo/train --out mambakd_jax/assets/teacher_demo

Writes `<out>/checkpoints/<step>/` (params + batch statistics only, restorable by
`pipeline.restore_model`), `<out>/config.json` (the teacher's config: the main job uses the shipped
teacher only when its model and data sections equal the run's) and `<out>/metrics.json`: the nuScenes
metrics on the whole validation split and on its first `--check-samples` samples (what
`tests/test_shipped_teacher.py` re-computes), with the commands, the date and the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402


def _commit() -> str:
  try:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=common.REPO, capture_output=True,
                          text=True, check=True).stdout.strip()
  except (OSError, subprocess.CalledProcessError):
    return "unknown"


def _strip_local_paths(root: str) -> None:
  """orbax's commit_success.txt markers name the absolute path they were written to; orbax only checks
  that they exist, so the shipped copies say no more than that."""
  for d, _, names in os.walk(root):
    if "commit_success.txt" in names:
      with open(os.path.join(d, "commit_success.txt"), "w") as f:
        f.write("Checkpoint commit was successful.\n")


# Metrics recorded from an evaluation: nuScenes (mAP, NDS) or the Livox AP on custom data (no NDS).
_RECORDED = ("metric", "mAP", "NDS", "per_class_ap", "num_samples")


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--workdir", required=True, help="the trained stage dir (holds checkpoints/ and config.json)")
  p.add_argument("--out", required=True)
  p.add_argument("--check-samples", type=int, default=10)
  p.add_argument("--data-dir", default=None, help="where the synthetic data lives / is written "
                 "(default: <workdir>/..)")
  a = p.parse_args(argv)
  common.enable_cache()
  import jax
  import ml_collections
  from mambakd_jax import pipeline
  from mambakd_jax.train import loop
  from mambakd_jax.train.checkpoint import Checkpointer

  with open(os.path.join(a.workdir, "config.json")) as f:
    cfg = ml_collections.ConfigDict(json.load(f))
  step, variables = pipeline.restore_model(cfg, a.workdir)
  variables = jax.device_get(variables)
  with Checkpointer(os.path.join(a.workdir, "checkpoints"), async_save=False) as ck:
    newest = ck.newest_meta()
  history = (newest[1].get("history") if newest else None) or []   # the run's periodic validations
  data_dir = a.data_dir or os.path.dirname(os.path.abspath(a.workdir))
  _, val_ds = pipeline.datasets(cfg, data_dir)
  t0 = time.time()
  full = pipeline.evaluate(cfg, variables, val_ds)
  check = pipeline.evaluate(cfg, variables, val_ds, max_samples=a.check_samples)
  tmp = a.out.rstrip("/") + ".tmp"
  shutil.rmtree(tmp, ignore_errors=True)
  os.makedirs(tmp)
  with Checkpointer(os.path.join(tmp, "checkpoints"), async_save=False) as ck:
    ck.save(step, variables, meta={"run": loop.run_signature(cfg, ("model",))})
  _strip_local_paths(tmp)
  with open(os.path.join(tmp, "config.json"), "w") as f:
    f.write(cfg.to_json_best_effort(indent=2, sort_keys=True) + "\n")
  record = {
      "step": int(step), "name": str(cfg.name), "scale": str(cfg.scale), "seed": int(cfg.train.seed),
      "commands": [
          f"python -m mambakd_jax.main --config configs/teacher.py{'' if cfg.scale == 'demo' else ':' + cfg.scale} "
          "--mode train --workdir "
          f"{os.path.dirname(a.workdir.rstrip('/'))} --config.train.steps={int(cfg.train.steps)} "
          f"--config.train.eval_every_epochs={int(cfg.train.eval_every_epochs)} "
          f"--config.train.ckpt_every_steps={int(cfg.train.ckpt_every_steps)}",
          "python experiments/ship_teacher.py " + " ".join(argv if argv is not None else sys.argv[1:])],
      "commit": _commit(), "date": common.now(), "machine": common.machine(),
      "eval_seconds": round(time.time() - t0, 1),
      "val": {k: full[k] for k in _RECORDED if k in full},
      "check": {"max_samples": a.check_samples, **{k: check[k] for k in _RECORDED if k in check}},
      "history": history,
  }
  with open(os.path.join(tmp, "metrics.json"), "w") as f:
    json.dump(record, f, indent=2, sort_keys=True)
    f.write("\n")
  shutil.rmtree(a.out, ignore_errors=True)
  os.replace(tmp, a.out)
  size = sum(os.path.getsize(os.path.join(r, n)) for r, _, ns in os.walk(a.out) for n in ns)
  print(json.dumps({"out": a.out, "step": int(step), "bytes": size, "val_mAP": full["mAP"],
                    "check_mAP": check["mAP"], "check_samples": a.check_samples}))
  return 0


if __name__ == "__main__":
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  sys.exit(main())
