"""Interleaved A/B of the CPU selective-scan methods "fused" (pure JAX) and "native" (C++ via XLA's
FFI, `ops/scan_cpu.py`) at the demo model's scan shapes (a script, not a test).

  python benchmarks/scan_ab.py

Rows (G, L, d_inner, d_state), 80 % of the rows unmasked, delta_softplus, per-row A; each method is
compiled once, then the two run alternately 5 times and the median wall time is printed, so both
see the same machine load.
"""

import statistics
import time

import jax
import jax.numpy as jnp

from mambakd_jax.ops import scan as S

SHAPES = [(76, 512, 48, 16), (40, 256, 48, 16), (20, 64, 48, 16), (64, 1024, 96, 16)]


def make(rows, length, d, n, method, frac=0.8, grad=True):
  k = jax.random.split(jax.random.PRNGKey(0), 6)
  args = (jax.random.normal(k[0], (rows, length, d)), jax.random.normal(k[1], (rows, length, d)),
          -jnp.exp(jax.random.normal(k[2], (rows, d, n))), jax.random.normal(k[3], (rows, length, n)),
          jax.random.normal(k[4], (rows, length, n)))
  mask = jnp.broadcast_to(jnp.arange(rows)[:, None] < int(rows * frac), (rows, length))
  f = lambda u, de, A, B, C: jnp.sum(
      S.selective_scan(u, de, A, B, C, delta_softplus=True, mask=mask, method=method) ** 2)
  fn = jax.jit(jax.grad(f, argnums=(0, 1, 2, 3, 4))) if grad else jax.jit(f)
  c = fn.lower(*args).compile()
  jax.block_until_ready(c(*args))
  return c, args


def main():
  for shp in SHAPES:
    for grad in (False, True):
      cs = {m: make(*shp, m, grad=grad) for m in ("fused", "native")}
      ts = {m: [] for m in cs}
      for _ in range(5):
        for m, (c, a) in cs.items():
          t = time.perf_counter()
          jax.block_until_ready(c(*a))
          ts[m].append(time.perf_counter() - t)
      med = {m: statistics.median(v) * 1e3 for m, v in ts.items()}
      print(shp, "fwd+bwd" if grad else "fwd", " ".join("%s %.1f ms" % kv for kv in med.items()),
            "speed-up %.2fx" % (med["fused"] / med["native"]), flush=True)


if __name__ == "__main__":
  main()
