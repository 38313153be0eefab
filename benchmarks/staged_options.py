"""XLA:CPU compiler options per executable of the staged inference forward (a script, not a test).

  python benchmarks/staged_options.py                        # teacher, nuScenes geometry, real frame
  python benchmarks/staged_options.py --models teacher,student_h --variants llvm_ir --rounds 7

Per model: one set of random weights (seed 0); in one process a `deploy.staged.StagedForward` with XLA's
defaults and one per variant (VARIANTS below: XLA options given to every executable through
`jax.jit(..., compiler_options=...)`). The default forward records every executable call (the VFE, each
block, named by its output rows, the tail); then each call is timed on the same inputs with the default
executable and each variant's, alternately, --rounds times (median). Printed per executable: the medians,
default / variant, the largest output difference; then per variant the forward's total and the total
with the faster of default and variant per executable kind (vfe / block / tail).

--profile DIR: then, per executable with XLA's default emitters, its GFLOP (XLA's cost analysis), the
achieved GFLOP/s, and the top ops of 2 traced runs (jax.profiler under DIR/<model>_<executable>, read
by benchmarks/steps.py's top_ops). --no-compare: only the profile.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from inference import FRAME, frame_model  # the real nuScenes key frame (benchmarks/inference.py also puts the repo on sys.path)

VARIANTS = {
    "llvm_ir": {"xla_cpu_use_fusion_emitters": False},   # what the training steps get (mambakd_jax/xla_flags.py)
    "onednn": {"xla_cpu_use_onednn": True},              # oneDNN thunks for matmul and convolution fusions
    "vec512": {"xla_cpu_prefer_vector_width": 512},      # LLVM's preferred vector width (default 256)
    "fast_compile": {"xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_COMPILE"},
    "fast_runtime": {"xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_RUNTIME"},
}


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


def _diff(a, b) -> float:
  import jax
  import jax.numpy as jnp
  return max((float(jnp.max(jnp.abs(jnp.asarray(x, jnp.float32) - jnp.asarray(y, jnp.float32))))
              for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))), default=0.0)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--models", default="teacher")
  ap.add_argument("--scale", default="nuscenes")
  ap.add_argument("--variants", default="llvm_ir", help=f"comma-separated, of {sorted(VARIANTS)}")
  ap.add_argument("--rounds", type=int, default=5)
  ap.add_argument("--profile", default="", help="trace each default executable into this folder")
  ap.add_argument("--no-compare", action="store_true", help="skip the comparison")
  args = ap.parse_args()
  variants = [v for v in args.variants.split(",") if v]
  unknown = [v for v in variants if v not in VARIANTS]
  if unknown:
    ap.error(f"unknown variants {unknown}; choose from {sorted(VARIANTS)}")
  from mambakd_jax import hostmem
  hostmem.reexec_with_malloc_tunables()
  import jax
  import jax.numpy as jnp
  from mambakd_jax.bench import host
  from mambakd_jax.bench.complexity import load_points
  from mambakd_jax.deploy.staged import StagedForward

  pts = load_points(FRAME)
  print(f"machine: {host.describe()} | {FRAME.split('/')[-1]} at {args.scale} geometry | "
        f"median of {args.rounds} alternating rounds per executable", flush=True)
  for name in args.models.split(","):
    cfg, jb, variables = frame_model(name, args.scale, pts)
    default = StagedForward(cfg)
    calls = []
    undo = _recorder(default, calls)
    t0 = time.perf_counter()
    jax.block_until_ready(default(variables, jb)[0])
    compile_s = {"default": time.perf_counter() - t0}
    undo()
    if args.profile:
      _profile(default, calls, os.path.join(args.profile, name), args.rounds)
    if args.no_compare:
      continue
    fwd = {"default": default}
    for v in variants:
      fwd[v] = StagedForward(cfg, compiler_options={k: VARIANTS[v] for k in ("vfe", "block", "tail")})
      t0 = time.perf_counter()
      jax.block_until_ready(fwd[v](variables, jb)[0])
      compile_s[v] = time.perf_counter() - t0
    print(f"{name}: first forward (compiles) " + ", ".join(f"{k} {s:.1f} s" for k, s in compile_s.items()) +
          f"; {len(calls)} executable calls")
    per_kind = {}   # kind -> {variant: ms}
    for kind, label, key, a in calls:
      fs = {k: _executable(sf, kind, key) for k, sf in fwd.items()}
      ref = fs["default"](*a)
      diffs = {k: _diff(ref, f(*a)) for k, f in fs.items() if k != "default"}
      ts = {k: [] for k in fs}
      for _ in range(args.rounds):
        for k, f in fs.items():
          t0 = time.perf_counter()
          jax.block_until_ready(f(*a))
          ts[k].append(time.perf_counter() - t0)
      med = {k: statistics.median(t) * 1e3 for k, t in ts.items()}
      acc = per_kind.setdefault(kind, {k: 0.0 for k in fs})
      for k in fs:
        acc[k] += med[k]
      print(f"  {label:>14}: default {med['default']:8.1f} ms  " +
            "  ".join(f"{k} {med[k]:8.1f} ms ({med['default'] / med[k]:4.2f}x, diff {diffs[k]:.1e})" for k in variants),
            flush=True)
    total = {k: sum(v[k] for v in per_kind.values()) for k in fwd}
    print(f"  sum of executables: " + ", ".join(f"{k} {t:.1f} ms" for k, t in total.items()))
    for v in variants:
      mixed = sum(min(d["default"], d[v]) for d in per_kind.values())
      pick = {kind: (v if d[v] < d["default"] else "default") for kind, d in per_kind.items()}
      print(f"  {v}: faster of default / {v} per kind {mixed:.1f} ms {pick}")
    print("  per kind (ms): " + "; ".join(kind + " " + " / ".join(f"{k} {t:.1f}" for k, t in d.items())
                                        for kind, d in per_kind.items()), flush=True)


if __name__ == "__main__":
  main()
