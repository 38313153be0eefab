"""Benchmark of `hungarian_assign` methods (a script, not a test).

  python benchmarks/assign.py       # (P, G, valid cols): (200, 128, 40), (64, 48, 16), (200, 128, 128)
  python benchmarks/assign.py --sizes 200,128,128 --batch 4

For every size and method: the compile time of `jit(vmap(hungarian_assign))` (XLA compile of the
lowered function; wall and process CPU time, the latter less sensitive to other processes on the
cores) and the wall time of one batched call after a warm-up (min and median over repeats), on two
cost kinds: "uniform" (i.i.d. U(0, 1)) and "geometric" (L1 distance between random 2-D points,
like TransFusion's centre cost, plus a little noise). All rows are valid, as in
`TransFusionHead.assign_targets`. The total cost of the two methods' assignments is checked to agree.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from mambakd_jax.ops.assign import METHODS, hungarian_assign  # noqa: E402


def _costs(kind: str, batch: int, p: int, g: int, rng: np.random.Generator) -> np.ndarray:
  """(batch, p, g) float32 cost matrices."""
  if kind == "uniform":
    return rng.uniform(size=(batch, p, g)).astype(np.float32)
  pred = rng.uniform(size=(batch, p, 1, 2))
  gt = rng.uniform(size=(batch, 1, g, 2))
  return (np.abs(pred - gt).sum(-1) + 0.05 * rng.uniform(size=(batch, p, g))).astype(np.float32)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--sizes", nargs="+", default=["200,128,40", "64,48,16", "200,128,128"],
                  help="P,G,valid_cols")
  ap.add_argument("--batch", type=int, default=2)
  ap.add_argument("--repeats", type=int, default=20)
  ap.add_argument("--kinds", nargs="+", default=["uniform", "geometric"])
  args = ap.parse_args()
  rng = np.random.default_rng(0)
  jax.jit(lambda x: x + 1)(jnp.zeros(3)).block_until_ready()  # one-time compiler start-up
  print(f"jax {jax.__version__} on {jax.devices()[0].platform}; load average {os.getloadavg()}")
  print(f"{'P,G,valid':>12} {'kind':>9} {'method':>6} {'compile_s':>9} {'cpu_s':>6} {'min_ms':>8} "
        f"{'med_ms':>8} {'ms/sample':>9}")
  for size in args.sizes:
    p, g, nv = (int(x) for x in size.split(","))
    for kind in args.kinds:
      cost = jnp.asarray(_costs(kind, args.batch, p, g, rng))
      col_mask = jnp.asarray(np.arange(g)[None, :] < nv).repeat(args.batch, 0)
      totals = {}
      for method in METHODS:
        fn = jax.jit(jax.vmap(lambda c, m, method=method: hungarian_assign(c, None, m, method=method)))
        lowered = fn.lower(cost, col_mask)
        t0, c0 = time.perf_counter(), time.process_time()
        compiled = lowered.compile()
        t_compile, c_compile = time.perf_counter() - t0, time.process_time() - c0
        out = compiled(cost, col_mask).block_until_ready()
        times = []
        for _ in range(args.repeats):
          t0 = time.perf_counter()
          compiled(cost, col_mask).block_until_ready()
          times.append(time.perf_counter() - t0)
        a = np.asarray(out)
        c = np.asarray(cost, np.float64)
        totals[method] = sum(c[b, np.nonzero(a[b] >= 0)[0], a[b][a[b] >= 0]].sum()
                             for b in range(args.batch))
        print(f"{size:>12} {kind:>9} {method:>6} {t_compile:9.3f} {c_compile:6.2f} {1e3 * min(times):8.2f} "
              f"{1e3 * statistics.median(times):8.2f} {1e3 * statistics.median(times) / args.batch:9.2f}")
      if abs(totals["jax"] - totals["scipy"]) > 1e-3 * (1 + abs(totals["scipy"])):
        print(f"  MISMATCH of total cost: {totals}")
  print(f"load average {os.getloadavg()}")


if __name__ == "__main__":
  main()
