"""XLA:CPU's fusion emitters per executable of the staged inference forward (a script, not a test).

  python benchmarks/staged_emitters.py                       # teacher, nuScenes geometry, real frame
  python benchmarks/staged_emitters.py --models teacher,student_h --rounds 7

Per model: one set of random weights (seed 0); two `deploy.staged.StagedForward`s in one process, one with
XLA's default (MLIR) fusion emitters, one with `xla_cpu_use_fusion_emitters=False` (the LLVM IR emitter,
what the training steps get: `mambakd_jax/xla_flags.py`). The first forward of each records every
executable call (the VFE, each block at its rows, the tail); then each call is timed on the same inputs
with both executables (a block is named by its output rows), alternately, --rounds times (median). Printed per executable: both medians, the
ratio, the largest output difference; then the forward's total with each emitter and with the faster
one per executable kind (vfe / block / tail).

--profile DIR: then, per executable with XLA's default emitters, its GFLOP (XLA's cost analysis), the
achieved GFLOP/s, and the top ops of 2 traced runs (jax.profiler under DIR/<model>_<executable>, read
by benchmarks/steps.py's top_ops). --no-compare: only the profile.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from inference import FRAME  # the real nuScenes key frame (benchmarks/inference.py also puts the repo on sys.path)

LLVM_IR = {"xla_cpu_use_fusion_emitters": False}


def _recorder(sf, calls):
  """Wrap sf's executables so that each call appends (kind, name, key, args); returns the undo."""
  vfe, tail, block = sf._vfe, sf._tail, sf._block

  def wrap(kind, name, key, f):
    def g(*a):
      calls.append((kind, name, key, a))
      return f(*a)
    return g
  sf._vfe = wrap("vfe", "vfe", None, vfe)
  sf._tail = wrap("tail", "tail", None, tail)
  sf._block = lambda i, rows: wrap("block", f"block{i}->{rows}", (i, rows), block(i, rows))

  def undo():
    sf._vfe, sf._tail = vfe, tail
    del sf._block   # the class's method again
  return undo


def _executable(sf, kind, key):
  if kind == "vfe":
    return sf._vfe
  if kind == "tail":
    return sf._tail
  return sf._block(*key)


def _profile(sf, calls, out_dir, rounds):
  import jax
  from steps import top_ops
  for kind, label, key, a in calls:
    f = _executable(sf, kind, key)
    compiled = f.lower(*a).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    ts = []
    for _ in range(rounds):
      t0 = time.perf_counter()
      jax.block_until_ready(f(*a))
      ts.append(time.perf_counter() - t0)
    t = statistics.median(ts)
    out = os.path.join(out_dir, label.replace("->", "_"))
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "hlo_0.txt"), "w") as fh:
      fh.write(compiled.as_text())
    with jax.profiler.trace(out, create_perfetto_trace=True):
      for _ in range(2):
        jax.block_until_ready(f(*a))
    ops = top_ops(out, top=10)
    gflop = float(cost.get("flops", 0.0)) / 1e9
    print(f"  {label}: {t * 1e3:.1f} ms, {gflop:.2f} GFLOP, {gflop / t:.1f} GFLOP/s achieved; "
          f"traced op time {ops.get('op_ms', 0) / 2:.1f} ms per run", flush=True)
    for k, ms, n in ops.get("by_source", [])[:14]:
      print(f"      {ms / 2:8.1f} ms {n // 2:6d}x  {k}")


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--models", default="teacher")
  ap.add_argument("--scale", default="nuscenes")
  ap.add_argument("--rounds", type=int, default=5)
  ap.add_argument("--profile", default="", help="trace each default-emitter executable into this folder")
  ap.add_argument("--no-compare", action="store_true", help="skip the emitter comparison")
  args = ap.parse_args()
  from mambakd_jax import hostmem
  hostmem.reexec_with_malloc_tunables()
  import jax
  import jax.numpy as jnp
  from mambakd_jax.bench import host
  from mambakd_jax.bench.complexity import frame_batch, load_points
  from mambakd_jax.deploy.staged import StagedForward
  from mambakd_jax.models.detector import init_detector
  from mambakd_jax.pipeline import load_config_file

  pts = load_points(FRAME)
  print(f"machine: {host.describe()} | {FRAME.split('/')[-1]} at {args.scale} geometry | "
        f"median of {args.rounds} alternating rounds per executable", flush=True)
  for name in args.models.split(","):
    cfg = load_config_file(name, args.scale)
    batch = frame_batch(cfg, pts)
    jb = {k: jnp.asarray(v) for k, v in batch.items()}
    variables = init_detector(cfg, jax.random.PRNGKey(0), batch)
    mlir = StagedForward(cfg)
    llvm = StagedForward(cfg, compiler_options={k: LLVM_IR for k in ("vfe", "block", "tail")})
    calls = []
    undo = _recorder(mlir, calls)
    t0 = time.perf_counter()
    jax.block_until_ready(mlir(variables, jb)[0])
    c_mlir = time.perf_counter() - t0
    undo()
    if args.profile:
      _profile(mlir, calls, os.path.join(args.profile, name), args.rounds)
    if args.no_compare:
      continue
    t0 = time.perf_counter()
    jax.block_until_ready(llvm(variables, jb)[0])
    c_llvm = time.perf_counter() - t0
    print(f"{name}: first forward (compiles) MLIR {c_mlir:.1f} s, LLVM IR {c_llvm:.1f} s; {len(calls)} executable calls")
    best = {"mlir": 0.0, "llvm": 0.0}
    per_kind = {}
    for kind, label, key, a in calls:
      fm, fl = _executable(mlir, kind, key), _executable(llvm, kind, key)
      om, ol = fm(*a), fl(*a)
      diff = max((float(jnp.max(jnp.abs(jnp.asarray(x, jnp.float32) - jnp.asarray(y, jnp.float32))))
                  for x, y in zip(jax.tree.leaves(om), jax.tree.leaves(ol))), default=0.0)
      tm, tl = [], []
      for _ in range(args.rounds):
        t0 = time.perf_counter()
        jax.block_until_ready(fm(*a))
        tm.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        jax.block_until_ready(fl(*a))
        tl.append(time.perf_counter() - t0)
      m, l = statistics.median(tm), statistics.median(tl)
      best["mlir"] += m
      best["llvm"] += l
      acc = per_kind.setdefault(kind, [0.0, 0.0])
      acc[0] += m
      acc[1] += l
      print(f"  {label:>14}: MLIR {m * 1e3:8.1f} ms  LLVM IR {l * 1e3:8.1f} ms  MLIR/LLVM IR {m / l:5.2f}  "
            f"largest difference {diff:.1e}", flush=True)
    mixed = sum(min(v) for v in per_kind.values())
    pick = {k: ("LLVM IR" if v[1] < v[0] else "MLIR") for k, v in per_kind.items()}
    print(f"  sum of executables: MLIR {best['mlir'] * 1e3:.1f} ms, LLVM IR {best['llvm'] * 1e3:.1f} ms, "
          f"faster per kind {mixed * 1e3:.1f} ms ({pick})")
    print(f"  per kind (MLIR / LLVM IR ms): " +
          ", ".join(f"{k} {v[0] * 1e3:.1f} / {v[1] * 1e3:.1f}" for k, v in per_kind.items()), flush=True)


if __name__ == "__main__":
  main()
