"""Benchmark of the selective-scan methods (a script, not a test).

  python benchmarks/scan.py      # B=8, L in (4096, 1024), D=256, N=16, fwd and fwd+bwd
  python benchmarks/scan.py --modes fwd --lengths 4096

Every (length, mode, method) runs in its own subprocess so that the process peak RSS
(`resource.getrusage(...).ru_maxrss`) belongs to that method alone; XLA's own temp-buffer size
(`compiled.memory_analysis().temp_size_in_bytes`) is reported too. Times are after a warm-up
(compile + one run): min and median wall clock over the repeats, and the min process CPU time
(all threads; less sensitive than wall time to other processes sharing the cores). The "floor"
row is the memory-traffic floor of a fused forward scan: bytes of u, delta, B, C read + y
written, divided by the copy bandwidth measured here. The table goes to stdout and to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

from mambakd_jax.bench import host  # noqa: E402

METHODS = ("sequential", "associative", "fused", "native", "auto")


def _worker(args: argparse.Namespace) -> None:
  import jax
  import jax.numpy as jnp
  import numpy as np

  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  from mambakd_jax.ops.scan import default_method, selective_scan

  b, length, d, n = args.batch, args.length, args.d_inner, args.d_state
  rng = np.random.default_rng(0)
  u = jnp.asarray(rng.standard_normal((b, length, d)), jnp.float32)
  delta = jnp.asarray(rng.uniform(-4.0, -1.0, (b, length, d)), jnp.float32)
  bm = jnp.asarray(rng.standard_normal((b, length, n)), jnp.float32)
  cm = jnp.asarray(rng.standard_normal((b, length, n)), jnp.float32)
  a = -jnp.asarray(np.tile(np.arange(1, n + 1, dtype=np.float32), (d, 1)))
  dsk = jnp.ones((d,), jnp.float32)
  z = jnp.asarray(rng.standard_normal((b, length, d)), jnp.float32)
  bias = jnp.zeros((d,), jnp.float32)
  inputs = (u, delta, a, bm, cm, dsk, z, bias)

  def fwd(*xs):
    return selective_scan(*xs, delta_softplus=True, method=args.method)

  if args.mode == "fwd":
    fn = fwd
  else:
    def loss(*xs):
      return jnp.sum(fwd(*xs) * xs[0])
    fn = jax.grad(loss, argnums=tuple(range(8)))
  compiled = jax.jit(fn).lower(*inputs).compile()
  try:
    temp_mb = compiled.memory_analysis().temp_size_in_bytes / 2**20
  except Exception:  # memory analysis is optional per backend
    temp_mb = float("nan")
  jax.block_until_ready(compiled(*inputs))  # warm-up
  times, cpu_times = [], []
  while True:
    t0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(compiled(*inputs))
    times.append(time.perf_counter() - t0)
    cpu_times.append(time.process_time() - c0)
    reps = max(2, min(args.reps, int(args.budget_s / max(times[0], 1e-3))))
    if len(times) >= reps:
      break
  rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
  resolved = default_method() if args.method == "auto" else args.method
  print(json.dumps({"min_s": min(times), "median_s": statistics.median(times), "reps": len(times),
                    "cpu_s": min(cpu_times),
                    "temp_mb": temp_mb, "peak_rss_mb": rss_mb, "resolved": resolved,
                    "device": str(jax.devices()[0].device_kind)}))


def _floor(args: argparse.Namespace, length: int) -> float:
  """Memory-traffic floor (s) of one fused forward pass, from measured copy bandwidth."""
  import jax
  import jax.numpy as jnp
  x = jnp.ones((64 * 2**20 // 4,), jnp.float32)  # 64 MiB
  copy = jax.jit(lambda v: v * 1.0001)
  jax.block_until_ready(copy(x))
  best = float("inf")
  for _ in range(5):
    t0 = time.perf_counter()
    jax.block_until_ready(copy(x))
    best = min(best, time.perf_counter() - t0)
  bandwidth = 2 * x.nbytes / best  # read + write
  b, d, n = args.batch, args.d_inner, args.d_state
  traffic = 4 * b * length * (2 * d + 2 * n + d)  # u, delta, B, C in; y out
  return traffic / bandwidth, bandwidth


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--batch", type=int, default=8)
  p.add_argument("--lengths", type=int, nargs="+", default=[4096, 1024])
  p.add_argument("--d-inner", type=int, default=256)
  p.add_argument("--d-state", type=int, default=16)
  p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
  p.add_argument("--modes", nargs="+", default=["fwd", "fwd+bwd"], choices=["fwd", "fwd+bwd"])
  p.add_argument("--reps", type=int, default=5)
  p.add_argument("--budget-s", type=float, default=8.0, help="time budget per measurement")
  p.add_argument("--out", default="/tmp/bench_scan.txt")
  p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--method", default="auto", help=argparse.SUPPRESS)
  p.add_argument("--length", type=int, default=1024, help=argparse.SUPPRESS)
  p.add_argument("--mode", default="fwd", help=argparse.SUPPRESS)
  args = p.parse_args()
  if args.worker:
    _worker(args)
    return

  import jax
  lines = []

  def emit(s: str = "") -> None:
    print(s, flush=True)
    lines.append(s)

  load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
  emit(f"selective_scan benchmark  B={args.batch} D={args.d_inner} N={args.d_state} float32")
  emit(f"machine: {host.describe()}, "
       f"jax {jax.__version__} backend={jax.default_backend()} "
       f"({jax.devices()[0].device_kind}), load avg at start {load[0]:.1f}")
  header = (f"{'L':>5} {'mode':8} {'method':22} {'min ms':>9} {'med ms':>9} {'x vs seq':>8} "
            f"{'cpu ms':>9} {'x cpu':>6} {'XLA temp MB':>11} {'peak RSS MB':>11}")
  for mode in args.modes:
    for length in args.lengths:
      emit()
      emit(header)
      results = {}
      for method in args.methods:
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--method", method,
               "--length", str(length), "--mode", mode, "--batch", str(args.batch),
               "--d-inner", str(args.d_inner), "--d-state", str(args.d_state),
               "--reps", str(args.reps), "--budget-s", str(args.budget_s)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
          emit(f"{length:>5} {mode:8} {method:22} FAILED: {proc.stderr.strip().splitlines()[-1:]}")
          continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        results[method] = r
        base = results.get("sequential", r)
        name = method if method != "auto" else f"auto (= {r['resolved']})"
        emit(f"{length:>5} {mode:8} {name:22} {r['min_s'] * 1e3:9.1f} {r['median_s'] * 1e3:9.1f} "
             f"{base['min_s'] / r['min_s']:8.2f} {r['cpu_s'] * 1e3:9.1f} "
             f"{base['cpu_s'] / r['cpu_s']:6.2f} {r['temp_mb']:11.1f} {r['peak_rss_mb']:11.0f}")
      if mode == "fwd":
        floor_s, bw = _floor(args, length)
        best = min(r["min_s"] for r in results.values()) if results else float("nan")
        emit(f"{length:>5} {mode:8} {'floor (traffic/copy bw)':22} {floor_s * 1e3:9.1f} "
             f"{'':9} {'':8}   copy bw {bw / 1e9:.1f} GB/s; best method = {floor_s / best:.0%} "
             f"of floor speed")
  load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
  emit()
  emit(f"load avg at end {load[0]:.1f} (other processes on this machine inflate the times)")
  with open(args.out, "w") as f:
    f.write("\n".join(lines) + "\n")
  print(f"written to {args.out}")


if __name__ == "__main__":
  main()
