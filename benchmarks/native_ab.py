"""The native CPU kernels (`ops/csrc/scan_cpu.cc`) of a base commit and of the working tree, side by
side in one process (a script, not a test).

  python benchmarks/native_ab.py --base c703850
  python benchmarks/native_ab.py --base c703850 --shapes 23x1024x256x16,2x4096x256x16 --rounds 7

Both sources are compiled with their own commit's flags (`_FLAGS` of `ops/scan_cpu.py`) and
registered with XLA under the prefixes "base_" and "head_", so the two versions of the selective
scan's forward and backward and of the depthwise conv1d + SiLU run on the same inputs, alternately,
--rounds times (median wall time). Shapes are (rows, length, d_inner, d_state); the defaults are
scan shapes of the nuScenes-geometry teacher's forward (`jax.profiler`) and of the demo teacher.
Also printed: the largest difference of each output between the two versions (the forward is
expected to be bit-identical; backward sums over channels may be grouped differently).
"""

from __future__ import annotations

import argparse
import ast
import ctypes
import os
import statistics
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
SRC = "mambakd_jax/ops/csrc/scan_cpu.cc"
PY = "mambakd_jax/ops/scan_cpu.py"


def _flags(py_source: str):
  for node in ast.walk(ast.parse(py_source)):
    if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "_FLAGS" for t in node.targets):
      return tuple(ast.literal_eval(node.value))
  raise ValueError("no _FLAGS in ops/scan_cpu.py")


def build(prefix: str, src: str, flags, out_dir: str) -> None:
  import jax
  from mambakd_jax.ops import scan_cpu
  cc = os.path.join(out_dir, f"{prefix}.cc")
  so = os.path.join(out_dir, f"{prefix}.so")
  with open(cc, "w") as f:
    f.write(src)
  cxx = os.environ.get("CXX", "c++")
  p = subprocess.run([cxx, *flags, "-I", jax.ffi.include_dir(), cc, "-o", so], capture_output=True, text=True)
  if p.returncode != 0:
    raise SystemExit(f"building the {prefix} kernels failed: {p.stderr.strip().splitlines()[-1:]}")
  lib = ctypes.cdll.LoadLibrary(so)
  for name, sym in scan_cpu._TARGETS.items():
    jax.ffi.register_ffi_target(f"{prefix}_{name}", jax.ffi.pycapsule(getattr(lib, sym)), platform="cpu")


def calls(prefix: str, r: int, l: int, d: int, n: int):
  import jax
  import jax.numpy as jnp
  import numpy as np
  chunks = -(-l // 64)
  f32 = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)
  attrs = dict(reverse=np.int64(0), softplus=np.int64(1))
  fwd = jax.jit(lambda *a: jax.ffi.ffi_call(f"{prefix}_mambakd_scan_fwd", (f32(r, l, d), f32(r, chunks, n, d)))(
      *a, **attrs))
  bwd = jax.jit(lambda *a: jax.ffi.ffi_call(f"{prefix}_mambakd_scan_bwd", (
      f32(r, l, d), f32(r, l, d), f32(r, n, d), f32(r, l, n), f32(r, l, n), f32(r, d)))(*a, **attrs))
  cfwd = jax.jit(lambda *a: jax.ffi.ffi_call(f"{prefix}_mambakd_conv_fwd", f32(r, l, 2 * d))(
      *a, anti_causal=np.int64(0)))
  cbwd = jax.jit(lambda *a: jax.ffi.ffi_call(f"{prefix}_mambakd_conv_bwd", (
      f32(r, l, 2 * d), f32(r, 4, 2 * d), f32(r, 2 * d)))(*a, anti_causal=np.int64(0)))
  return fwd, bwd, cfwd, cbwd


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--base", required=True, help="the commit whose kernels to compare against")
  ap.add_argument("--shapes", default="23x1024x256x16,90x256x256x16,2x4096x256x16,76x512x48x16")
  ap.add_argument("--rounds", type=int, default=5)
  args = ap.parse_args()
  import jax
  import jax.numpy as jnp
  from mambakd_jax.bench import host
  from mambakd_jax.ops import scan_cpu
  git = lambda *a: subprocess.run(["git", *a], cwd=REPO, check=True, capture_output=True, text=True).stdout
  base_src, base_py = git("show", f"{args.base}:{SRC}"), git("show", f"{args.base}:{PY}")
  with open(os.path.join(REPO, SRC)) as f:
    head_src = f.read()
  print(f"machine: {host.describe()} | base {args.base} flags {' '.join(_flags(base_py))} | head (working tree) "
        f"flags {' '.join(scan_cpu._FLAGS)} | median of {args.rounds} alternating rounds", flush=True)
  with tempfile.TemporaryDirectory() as tmp:
    build("base", base_src, _flags(base_py), tmp)
    build("head", head_src, scan_cpu._FLAGS, tmp)
    for shape in args.shapes.split(","):
      r, l, d, n = (int(v) for v in shape.split("x"))
      k = jax.random.split(jax.random.PRNGKey(0), 9)
      u, de, g = (jax.random.normal(k[i], (r, l, d)) for i in range(3))
      A = -jnp.exp(jax.random.normal(k[3], (r, n, d)))
      B, C = jax.random.normal(k[4], (r, l, n)), jax.random.normal(k[5], (r, l, n))
      ds, keep, live = jax.random.normal(k[6], (d,)), jnp.ones((r, l)), jnp.ones((r,), jnp.int32)
      x, gx = jax.random.normal(k[7], (r, l, 2 * d)), jax.random.normal(k[8], (r, l, 2 * d))
      kern, bias = jax.random.normal(k[0], (4, 2 * d)), jax.random.normal(k[1], (2 * d,))
      scan_args = (u, de, A, B, C, ds, keep, live)
      runs, outs = {}, {}
      for p in ("base", "head"):
        fwd, bwd, cfwd, cbwd = calls(p, r, l, d, n)
        y, st = fwd(*scan_args)
        runs[p] = {"scan fwd": (fwd, scan_args), "scan bwd": (bwd, scan_args + (g, st)),
                   "conv1d fwd": (cfwd, (x, kern, bias)), "conv1d bwd": (cbwd, (x, kern, bias, gx))}
        outs[p] = {name: jax.tree.leaves(fn(*a)) for name, (fn, a) in runs[p].items()}
      times = {p: {name: [] for name in runs[p]} for p in runs}
      for _ in range(args.rounds):
        for name in runs["base"]:
          for p in ("base", "head"):
            fn, a = runs[p][name]
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            times[p][name].append(time.perf_counter() - t0)
      for name in runs["base"]:
        tb, th = (statistics.median(times[p][name]) * 1e3 for p in ("base", "head"))
        rel = max(float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(b)) + 1e-30))
                  for a, b in zip(outs["head"][name], outs["base"][name]))
        print(f"{shape:>16} {name:<10}  base {tb:8.1f} ms  head {th:8.1f} ms  {tb / th:5.2f}x  "
              f"largest relative difference {rel:.1e}", flush=True)


if __name__ == "__main__":
  main()
