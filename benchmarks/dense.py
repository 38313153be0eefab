"""The loop's demo train step with autodiff's Dense VJP vs `ops.linear.dense_dot_general`, side by
side in one process (a script, not a test).

  python benchmarks/dense.py --step student
  python benchmarks/dense.py --step teacher --rounds 6

The jitted train step (optimizer included, first batch of the demo sampler, as
`benchmarks/steps.py`) is traced once inside `ops.linear.autodiff_vjp()` (every Dense with
autodiff's VJP: the code before `ops/linear.py`) and once as is; both are compiled in this process
and timed alternately, best of --repeats per round, so a drift of the machine's speed hits both
alike. It runs with `mambakd_jax.hostmem`'s malloc tunables, as the main job does (the script
re-executes itself with them).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def train_step_ab(step: str, scale: str, rounds: int, repeats: int, workdir: str) -> None:
  import jax
  import jax.numpy as jnp
  import numpy as np
  from mambakd_jax.ops import linear
  from mambakd_jax.pipeline import datasets, example_batch, load_config_file
  from mambakd_jax.train import loop
  from mambakd_jax.train import step as train_step
  cfg = load_config_file("teacher" if step == "teacher" else "student_h", scale)
  train_ds, _ = datasets(cfg, os.path.join(workdir, scale))
  sampler = loop.StepSampler(train_ds, int(cfg.train.batch_size), seed=int(cfg.train.seed))
  hb = sampler.batch(0)[1]
  jb = {k: jnp.asarray(x) for k, x in hb.items()}
  fns = loop.detector_fns(cfg)
  rng = jax.random.PRNGKey(0)
  state = loop.create_state(cfg.train, fns.init(rng, example_batch(train_ds)), 1000, rng)
  compiled, compile_s = {}, {}
  for name in ("autodiff", "ops.linear"):
    # a new function per version: jit's trace cache does not see autodiff_vjp()
    fn = jax.jit(train_step.make_step(fns, loop.lr_schedule(cfg.train, 1000)))
    t = time.perf_counter()
    with linear.autodiff_vjp() if name == "autodiff" else contextlib.nullcontext():
      lowered = fn.lower(state, jb)
    compiled[name] = lowered.compile()
    compile_s[name] = time.perf_counter() - t
    jax.block_until_ready(compiled[name](state, jb))
  print(f"{step} @ {scale}: batch {int(cfg.train.batch_size)}, {int(np.asarray(hb['voxel_mask']).sum())} real voxels, "
        f"capacity {int(hb['voxel_coords'].shape[1])} per sample; trace + compile autodiff "
        f"{compile_s['autodiff']:.0f} s, ops.linear {compile_s['ops.linear']:.0f} s")
  times = {k: [] for k in compiled}
  for r in range(rounds):
    for name in (("autodiff", "ops.linear") if r % 2 == 0 else ("ops.linear", "autodiff")):
      best = float("inf")
      for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled[name](state, jb))
        best = min(best, time.perf_counter() - t)
      times[name].append(best)
    print(f"  round {r}: autodiff {times['autodiff'][-1]:.3f} s, ops.linear {times['ops.linear'][-1]:.3f} s -> "
          f"{times['autodiff'][-1] / times['ops.linear'][-1]:.2f}x", flush=True)
  a, b = float(np.median(times["autodiff"])), float(np.median(times["ops.linear"]))
  ratios = [x / y for x, y in zip(times["autodiff"], times["ops.linear"])]
  print(f"  median autodiff {a:.3f} s, ops.linear {b:.3f} s: {a / b:.2f}x; median of the rounds' ratios "
        f"{float(np.median(ratios)):.2f}x, ops.linear faster in {sum(r > 1 for r in ratios)} of {len(ratios)} rounds")


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--repeats", type=int, default=3)
  ap.add_argument("--step", default="student", help="teacher | student")
  ap.add_argument("--scale", default="demo")
  ap.add_argument("--rounds", type=int, default=6)
  ap.add_argument("--workdir", default=os.path.join("runs", "bench_dense"))
  args = ap.parse_args()
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  from mambakd_jax.bench.host import describe
  print(describe())
  train_step_ab(args.step, args.scale, args.rounds, args.repeats, args.workdir)


if __name__ == "__main__":
  main()
