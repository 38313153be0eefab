"""Batch-1 inference on the real nuScenes frame: the staged forward (`deploy/staged.py`, every 3D
stage cut to a rung of its real voxels) vs the single-jit forward, side by side in one process (a
script, not a test).

  python benchmarks/staged.py                          # teacher and student-h, nuScenes geometry
  python benchmarks/staged.py --models teacher --rounds 7

Per model: one set of random weights; the single-jit eval forward (what `--mode complexity` timed
before) and the staged one, each compiled first (compile times printed), then run alternately
--rounds times (median latency of each); the rows each 3D stage ran on in both, the real voxels
per stage, and the largest difference of the head outputs.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from inference import FRAME, frame_model  # the real nuScenes key frame (benchmarks/inference.py also puts the repo on sys.path)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--models", default="teacher,student_h")
  ap.add_argument("--scale", default="nuscenes")
  ap.add_argument("--rounds", type=int, default=5)
  ap.add_argument("--growth", type=float, default=1.125)
  args = ap.parse_args()
  from mambakd_jax import hostmem
  hostmem.reexec_with_malloc_tunables()
  import jax
  import jax.numpy as jnp
  from mambakd_jax.bench import host
  from mambakd_jax.bench.complexity import load_points
  from mambakd_jax.deploy.staged import StagedForward
  from mambakd_jax.models.detector import build_detector

  pts = load_points(FRAME)
  print(f"machine: {host.describe()} | {FRAME.split('/')[-1]} at {args.scale} geometry | growth {args.growth} | "
        f"median of {args.rounds} alternating rounds", flush=True)
  for name in args.models.split(","):
    cfg, jb, variables = frame_model(name, args.scale, pts)
    det = build_detector(cfg)
    whole = lambda v, b: (lambda o: [x.mask for x in o.block_voxels] + [o.voxels.mask])(det.apply(v, b, train=False))
    t0 = time.perf_counter()
    single = jax.jit(lambda v, b: det.apply(v, b, train=False).head).lower(variables, jb).compile()
    c_single = time.perf_counter() - t0
    caps = [int(m.shape[0]) for m in jax.eval_shape(whole, variables, jb)]
    staged = StagedForward(cfg, args.growth)
    t0 = time.perf_counter()
    head_s, stats = staged(variables, jb)
    jax.block_until_ready(head_s)
    c_staged = time.perf_counter() - t0
    head_1 = single(variables, jb)
    diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(head_s), jax.tree.leaves(head_1)))
    big = max(float(jnp.max(jnp.abs(b))) for b in jax.tree.leaves(head_1))
    times = {"single": [], "staged": []}
    for _ in range(args.rounds):
      t0 = time.perf_counter()
      jax.block_until_ready(single(variables, jb))
      times["single"].append(time.perf_counter() - t0)
      t0 = time.perf_counter()
      jax.block_until_ready(staged(variables, jb)[0])
      times["staged"].append(time.perf_counter() - t0)
    a, b = statistics.median(times["single"]), statistics.median(times["staged"])
    print(f"{name}: real voxels per 3D stage {stats['stage_voxels']}, dropped {stats['dropped_voxels']}")
    print(f"  rows per stage: single-jit {caps}, staged {stats['stage_rows']}")
    print(f"  compile (first call): single-jit {c_single:.1f} s, staged {c_staged:.1f} s "
          f"({len(staged._blocks)} block executables)")
    print(f"  latency: single-jit {a * 1e3:.1f} ms, staged {b * 1e3:.1f} ms -> {a / b:.2f}x "
          f"(rounds single {[round(t * 1e3) for t in times['single']]}, staged {[round(t * 1e3) for t in times['staged']]})")
    print(f"  head outputs: largest difference {diff:.2e} (largest value {big:.2e})", flush=True)


if __name__ == "__main__":
  main()
