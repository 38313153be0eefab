"""Where a detector's time goes: forward and forward+backward, stage by stage (a script, not a test).

  python benchmarks/train_step.py --config teacher --scale tiny
  python benchmarks/train_step.py --config teacher --scale demo --stages full   # the whole detector only
  python benchmarks/train_step.py --scale demo --stages full --set model.backbone3d.stack_directions=False

For one training batch of the synthetic dataset (generated into --workdir once), jits the detector
cut after each stage (VFE, 3D backbone, BEV backbone, head) and times the forward in train mode and
the gradient of a sum of squares of that stage's output w.r.t. the parameters (what a train step
costs up to there, without the loss / optimizer). Prints compile and run times (best of --repeats)
and the eval-mode forward of the whole detector. Stage costs are the differences between rows.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from mambakd_jax.bench import host  # noqa: E402

STAGES = ("vfe", "backbone3d", "bev", "full")


def _floats(tree):
  return [x for x in jax.tree.leaves(tree) if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)]


def _time(fn, args, repeats):
  t = time.perf_counter()
  jax.block_until_ready(fn(*args))
  compile_s = time.perf_counter() - t
  best = float("inf")
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - t)
  return compile_s, best


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--config", default="teacher", help="configs/<name>.py")
  ap.add_argument("--scale", default="tiny")
  ap.add_argument("--stages", default=",".join(STAGES), help="comma list out of " + ",".join(STAGES))
  ap.add_argument("--repeats", type=int, default=3)
  ap.add_argument("--workdir", default="/tmp/mambakd_bench_train_step")
  ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                  help="config override, repeatable (as in experiments/)")
  args = ap.parse_args()
  sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "experiments"))
  from common import apply_override
  from mambakd_jax.compile_cache import enable_compilation_cache
  from mambakd_jax.data.batch import BATCH_KEYS
  from mambakd_jax.models.detector import build_detector, init_detector
  from mambakd_jax.ops.bev import height_compress
  from mambakd_jax.pipeline import datasets, load_config_file

  enable_compilation_cache()
  stages = [s.strip() for s in args.stages.split(",") if s.strip()]
  bad = [s for s in stages if s not in STAGES]
  if bad:
    ap.error(f"unknown stages {bad}; choose from {STAGES}")
  cfg = load_config_file(args.config, args.scale)
  for item in args.set:
    apply_override(cfg, item)
  train_ds, _ = datasets(cfg, os.path.join(args.workdir, args.scale))
  bs = int(cfg.train.batch_size)
  batch = train_ds.get_batch(list(range(bs)), 0)
  batch = {k: jnp.asarray(batch[k]) for k in BATCH_KEYS if k in batch}
  variables = init_detector(cfg, jax.random.PRNGKey(0), batch)
  model = build_detector(cfg)
  rngs = {"dropout": jax.random.PRNGKey(1)}
  print(f"machine: {host.describe()} | jax {jax.__version__} on "
        f"{jax.devices()[0].platform} | load avg {os.getloadavg()[0]:.1f}")
  print(f"{args.config} @ {args.scale} {' '.join(args.set)}: batch {bs}, voxel capacity {cfg.data.max_voxels} per sample, "
        f"{int(jnp.sum(batch['voxel_mask']))} real voxels in this batch")

  def upto(m, b, stage):
    vox = m.vfe(b["points"], b["point_mask"], b["point_voxel"], b["voxel_coords"], b["voxel_mask"], True)
    if stage == "vfe":
      return vox.features
    final = m.backbone3d(vox, True)[0]
    if stage == "backbone3d":
      return final.features
    bev = m.backbone2d(height_compress(final), True)
    return bev if stage == "bev" else m.head(bev, True)

  def apply(p, s, b, stage):
    return model.apply({"params": p, "batch_stats": s}, b, stage, method=upto, rngs=rngs,
                       mutable=["batch_stats"])[0]

  def sq_loss(p, s, b, stage):
    return sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in _floats(apply(p, s, b, stage))) * 1e-6

  v_args = (variables["params"], variables["batch_stats"], batch)
  print(f"{'up to':<12}{'fwd s':>9}{'compile s':>11}{'fwd+bwd s':>11}{'compile s':>11}")
  for stage in stages:
    fwd = jax.jit(lambda p, s, b, stage=stage: apply(p, s, b, stage))
    grad = jax.jit(jax.grad(lambda p, s, b, stage=stage: sq_loss(p, s, b, stage)))
    fc, ft = _time(fwd, v_args, args.repeats)
    gc, gt = _time(grad, v_args, args.repeats)
    print(f"{stage:<12}{ft:9.3f}{fc:11.1f}{gt:11.3f}{gc:11.1f}", flush=True)
  ev = jax.jit(lambda p, s, b: _floats(model.apply({"params": p, "batch_stats": s}, b, False)))
  ec, et = _time(ev, v_args, args.repeats)
  print(f"{'eval fwd':<12}{et:9.3f}{ec:11.1f}")


if __name__ == "__main__":
  main()
