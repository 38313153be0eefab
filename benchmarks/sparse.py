"""Benchmark of the sparse voxel core on this machine (a script, not a test).

  python benchmarks/sparse.py [--repeats 5] [--out /tmp/bench_sparse.txt]

1. `voxelize` on the real nuScenes frame (1 sweep) and on a 10-sweep cloud made of that frame
   plus 9 jittered copies (~350k points), range [-54,-54,-5,54,54,3], voxel [0.3,0.3,0.25], vs a
   naive per-point Python loop (run on the 1-sweep frame only; it is slow) and the spconv 2.3.8
   `PointToVoxel` CPU figure measured for the issue (~12 ms on 300k points).
2. `subm_conv3d` (jitted) at ~20k and ~30k voxels of that cloud in the 32x360x360 grid,
   C = 64 and 128, with the neighbour table built inside and cached, vs a naive numpy
   gather-GEMM-scatter over a dense lookup table (spconv's rulebook algorithm, on real pairs
   only) and spconv's quoted CPU figures (~25-30 ms with rulebook, ~15 ms cached, C=64, 20k).

3. LION window grouping of the whole 10-sweep voxel set (one direction, identity-like fn).

Peak memory: `tracemalloc` for host numpy code; XLA's compiled memory analysis
(arguments + outputs + temporaries) for jitted code.
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import platform
import time
import tracemalloc
import warnings
from typing import Callable, List, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from mambakd_jax.data.voxelize import voxelize, voxelize_jax
from mambakd_jax.ops import sparse, window

PCR = [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
VS = [0.3, 0.3, 0.25]
SHAPE = (32, 360, 360)
FRAME_GLOB = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "mmdet3d_demo_nuscenes",
                          "*.pcd.bin")
FRAME_FALLBACK = "/work/shared/data/mmdet3d_demo_nuscenes/*.pcd.bin"


def load_frame() -> np.ndarray:
  files = sorted(glob.glob(FRAME_GLOB)) or sorted(glob.glob(FRAME_FALLBACK))
  if not files:
    raise SystemExit("nuScenes demo frame not found under ../shared/data/mmdet3d_demo_nuscenes")
  return np.fromfile(files[0], np.float32).reshape(-1, 5)


def ten_sweeps(frame: np.ndarray, seed: int = 0) -> np.ndarray:
  """The frame + 9 copies with 0.3 m Gaussian xyz jitter and a time-lag column (0.05 s apart)."""
  rng = np.random.default_rng(seed)
  out = []
  for s in range(10):
    p = frame.copy()
    if s:
      p[:, :3] += rng.normal(0.0, 0.3, (len(p), 3)).astype(np.float32)
    p[:, 4] = 0.05 * s
    out.append(p)
  return np.concatenate(out)


def naive_voxelize(points: np.ndarray) -> int:
  """Per-point Python loop with a dict (first-appearance order); returns the voxel count."""
  slots = {}
  lo = np.asarray(PCR[:3], np.float32)
  vs = np.asarray(VS, np.float32)
  grid = (360, 360, 32)
  for p in points:
    i = np.floor((p[:3] - lo) / vs)
    if not np.all(np.isfinite(p)) or np.any(i < 0) or i[0] >= grid[0] or i[1] >= grid[1] or i[2] >= grid[2]:
      continue
    key = (int(i[2]), int(i[1]), int(i[0]))
    if key not in slots:
      slots[key] = len(slots)
  return len(slots)


def host_time(fn: Callable[[], object], repeats: int) -> Tuple[float, float]:
  """(best wall time in ms, peak traced host memory in MiB)."""
  fn()
  best = math.inf
  for _ in range(repeats):
    t = time.perf_counter()
    fn()
    best = min(best, time.perf_counter() - t)
  tracemalloc.start()
  fn()
  _, peak = tracemalloc.get_traced_memory()
  tracemalloc.stop()
  return best * 1e3, peak / 2 ** 20


def jit_time(fn, args, repeats: int) -> Tuple[float, float]:
  """(best wall time in ms of the compiled fn, XLA peak estimate in MiB)."""
  jf = jax.jit(fn)
  compiled = jf.lower(*args).compile()
  mem = compiled.memory_analysis()
  mib = float("nan")
  if mem is not None:
    mib = (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes) / 2 ** 20
  jax.block_until_ready(compiled(*args))
  best = math.inf
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    best = min(best, time.perf_counter() - t)
  return best * 1e3, mib


def naive_conv(feats: np.ndarray, coords: np.ndarray, kernel: np.ndarray) -> np.ndarray:
  """spconv-style rulebook in numpy: dense lookup table, then per offset gather-GEMM-scatter."""
  lut = np.full(SHAPE, -1, np.int64)
  lut[coords[:, 1], coords[:, 2], coords[:, 3]] = np.arange(len(coords))
  out = np.zeros((len(coords), kernel.shape[-1]), np.float32)
  for kz in range(3):
    for ky in range(3):
      for kx in range(3):
        z, y, x = coords[:, 1] + kz - 1, coords[:, 2] + ky - 1, coords[:, 3] + kx - 1
        ok = (z >= 0) & (z < SHAPE[0]) & (y >= 0) & (y < SHAPE[1]) & (x >= 0) & (x < SHAPE[2])
        i = np.flatnonzero(ok)
        j = lut[z[i], y[i], x[i]]
        hit = j >= 0
        i, j = i[hit], j[hit]
        out[i] += feats[j] @ kernel[kz, ky, kx]
  return out


def main() -> None:
  ap = argparse.ArgumentParser()
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--out", default="/tmp/bench_sparse.txt")
  args = ap.parse_args()
  rows: List[str] = []

  def emit(line: str = "") -> None:
    print(line, flush=True)
    rows.append(line)

  load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
  emit(f"machine: {platform.machine()} {platform.processor() or ''} | {os.cpu_count()} CPUs | "
       f"jax {jax.__version__} on {jax.devices()[0].platform} | numpy {np.__version__} | "
       f"load avg at start {load[0]:.1f}")
  frame = load_frame()
  sweeps = ten_sweeps(frame)

  emit("")
  emit("voxelize (host numpy), range [-54,-54,-5,54,54,3], voxel [0.3,0.3,0.25], max_voxels 200000")
  emit(f"{'input':<26}{'points':>9}{'voxels':>9}{'ours ms':>10}{'peak MiB':>10}{'naive ms':>11}"
       f"{'naive/ours':>11}{'spconv ms':>11}{'ours/spconv':>12}")
  for name, pts in (("nuScenes frame (1 sweep)", frame), ("10 sweeps (frame+jitter)", sweeps)):
    res = voxelize(pts, PCR, VS, 200_000)
    ms, mib = host_time(lambda: voxelize(pts, PCR, VS, 200_000), args.repeats)
    if len(pts) < 100_000:
      t = time.perf_counter()
      nv = naive_voxelize(pts)
      naive_ms = (time.perf_counter() - t) * 1e3
      assert nv == int(res.mask.sum()), (nv, int(res.mask.sum()))
      naive_s, ratio_s = f"{naive_ms:11.0f}", f"{naive_ms / ms:11.1f}"
    else:
      naive_s, ratio_s = f"{'-':>11}", f"{'-':>11}"
    spc = 12.0 * len(pts) / 300_000  # the spconv figure, scaled linearly in points
    emit(f"{name:<26}{len(pts):9d}{int(res.mask.sum()):9d}{ms:10.1f}{mib:10.1f}{naive_s}{ratio_s}"
         f"{spc:11.1f}{ms / spc:12.2f}")

  vj = lambda p: voxelize_jax(p, None, tuple(PCR), tuple(VS), 200_000)
  for name, pts in (("voxelize_jax (jit), 1 sweep", frame), ("voxelize_jax (jit), 10 sw.", sweeps)):
    ms, mib = jit_time(vj, (jnp.asarray(pts),), args.repeats)
    emit(f"{name:<26}{len(pts):9d}{'':9}{ms:10.1f}{mib:10.1f}   (XLA estimate)")

  emit("")
  emit("subm_conv3d 3x3x3 (jit, float32) in a 32x360x360 grid; voxels = first N of the 10-sweep cloud")
  emit(f"{'N':>7}{'C':>5}{'nbr/vox':>8}{'table ms':>10}{'conv+table ms':>14}{'conv cached ms':>15}"
       f"{'peak MiB':>9}{'naive np ms':>12}{'naive/ours':>11}{'spconv ms':>10}{'cached/spconv':>14}{'max|err|':>10}")
  rng = np.random.default_rng(0)
  for n in (20_000, 30_000):
    with warnings.catch_warnings():  # capacity N is meant to cut the voxel set here
      warnings.simplefilter("ignore")
      res = voxelize(sweeps, PCR, VS, n)
    coords = np.concatenate([np.zeros((n, 1), np.int32), res.coords], axis=1)
    mask = res.mask
    cj, mj = jnp.asarray(coords), jnp.asarray(mask)
    tab_ms, _ = jit_time(lambda c, m: sparse.neighbor_table(c, m, SHAPE, 1), (cj, mj), args.repeats)
    nbr = jax.jit(lambda c, m: sparse.neighbor_table(c, m, SHAPE, 1))(cj, mj)
    per_vox = float(np.mean(np.sum(np.asarray(nbr) >= 0, axis=1)[mask]))
    for c in (64, 128):
      feats = rng.normal(size=(n, c)).astype(np.float32)
      kernel = (rng.normal(size=(3, 3, 3, c, c)) / math.sqrt(27 * c)).astype(np.float32)
      fj, kj = jnp.asarray(feats), jnp.asarray(kernel)
      full_ms, full_mib = jit_time(lambda f, k, cc, m: sparse.subm_conv3d(f, cc, m, k, SHAPE, 1),
                                   (fj, kj, cj, mj), args.repeats)
      cached_ms, cached_mib = jit_time(
          lambda f, k, cc, m, nb: sparse.subm_conv3d(f, cc, m, k, SHAPE, 1, neighbors=nb),
          (fj, kj, cj, mj, nbr), args.repeats)
      ours = np.asarray(sparse.subm_conv3d(fj, cj, mj, kj, SHAPE, 1, neighbors=nbr))
      t = time.perf_counter()
      ref = naive_conv(feats, coords[mask], kernel)
      naive_ms = (time.perf_counter() - t) * 1e3
      err = float(np.max(np.abs(ours[mask] - ref)))
      spc = 15.0 * (n / 20_000) * (c / 64) ** 2  # cached spconv, scaled by work
      emit(f"{n:7d}{c:5d}{per_vox:8.1f}{tab_ms:10.1f}{full_ms:14.1f}{cached_ms:15.1f}{max(full_mib, cached_mib):9.0f}"
           f"{naive_ms:12.0f}{naive_ms / cached_ms:11.2f}{spc:10.1f}{cached_ms / spc:14.2f}{err:10.2e}")
  emit("")
  emit("LION window grouping (jit): window_sort_order + make_groups + gather + scatter, C=128, one direction")
  emit(f"{'N':>7}{'window (x,y,z)':>16}{'G':>6}{'groups':>8}{'ms':>9}{'peak MiB':>10}")
  res = voxelize(sweeps, PCR, VS, 200_000)
  n = int(res.mask.sum())
  coords = jnp.asarray(np.concatenate([np.zeros((len(res.mask), 1), np.int32), res.coords], axis=1))
  mask = jnp.asarray(res.mask)
  feats = jnp.asarray(rng.normal(size=(len(res.mask), 128)).astype(np.float32))
  for win, g in (((13, 13, 32), 4096), ((13, 13, 8), 1024)):
    def one_pass(f, c, m, win=win, g=g):
      return window.lion_layer_apply(f, c, m, SHAPE, 1, win, g, "x", True, lambda x, mk: x * 2.0)
    ms, mib = jit_time(one_pass, (feats, coords, mask), args.repeats)
    ng = window.default_num_groups(len(res.mask), g, 1)
    emit(f"{n:7d}{str(win):>16}{g:6d}{ng:8d}{ms:9.1f}{mib:10.0f}")
  emit("")
  emit("spconv columns: the issue's spconv 2.3.8 CPU figures (PointToVoxel 12 ms / 300k points; SubMConv3d "
       "C=64, 20k voxels ~15 ms cached), scaled linearly in points, voxels and C^2; not re-measured here.")
  load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
  emit(f"load avg at end {load[0]:.1f} (timings on a shared machine scale with it)")
  with open(args.out, "w") as f:
    f.write("\n".join(rows) + "\n")
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
