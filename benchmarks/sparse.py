"""Benchmark of the sparse voxel core on this machine (a script, not a test).

  python benchmarks/sparse.py [--repeats 5] [--out /tmp/bench_sparse.txt] [--quick]

1. `voxelize` on the real nuScenes frame (1 sweep) and on a 10-sweep cloud made of that frame
   plus 9 jittered copies (~350k points), range [-54,-54,-5,54,54,3], voxel [0.3,0.3,0.25], vs a
   naive per-point Python loop (run on the 1-sweep frame only; it is slow) and the spconv 2.3.8
   `PointToVoxel` CPU figure measured for the issue (~12 ms on 300k points).
2. `subm_conv3d` (jitted) at ~20k and ~30k voxels of that cloud in the 32x360x360 grid,
   C = 64 and 128, with the neighbour table built inside and cached: both implementations in
   the same run, repeats interleaved ("gather": all 27 offsets per voxel + one GEMM, the old
   path; "pairs": compacted rulebook tiles, the CPU default), forward and forward+backward
   (grad of a sum of squares w.r.t. features and kernel), vs a naive numpy
   gather-GEMM-scatter over a dense lookup table (spconv's rulebook algorithm, on real pairs
   only) and spconv's quoted CPU figures (~25-30 ms with rulebook, ~15 ms cached, C=64, 20k).
   Unless --quick: the evidence for the "auto" rule (small N, a solid block where every
   neighbour exists) and for `pair_tile_rows` (tile sizes 256..2048 at C = 16, 64, 128).

3. LION window grouping of the whole 10-sweep voxel set (one direction, identity-like fn).

Peak memory: `tracemalloc` for host numpy code; XLA's compiled memory analysis
(arguments + outputs + temporaries) for jitted code.
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import time
import tracemalloc
import warnings
from typing import Callable, List, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from mambakd_jax.bench.complexity import jittered_sweeps
from mambakd_jax.data.voxelize import voxelize, voxelize_jax
from mambakd_jax.ops import sparse, window
from mambakd_jax.bench import host  # noqa: E402

PCR = [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
VS = [0.3, 0.3, 0.25]
SHAPE = (32, 360, 360)
# The real nuScenes frame kept in the repository (tests/data/README.md).
FRAME_GLOB = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "data", "mmdet3d_demo_nuscenes",
                          "*.pcd.bin")


def load_frame() -> np.ndarray:
  files = sorted(glob.glob(FRAME_GLOB))
  if not files:
    raise SystemExit("nuScenes demo frame not found under tests/data/mmdet3d_demo_nuscenes")
  return np.fromfile(files[0], np.float32).reshape(-1, 5)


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


def _compile(fn, args):
  compiled = jax.jit(fn).lower(*args).compile()
  mem = compiled.memory_analysis()
  mib = float("nan")
  if mem is not None:
    mib = (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes) / 2 ** 20
  jax.block_until_ready(compiled(*args))
  return compiled, mib


def jit_time(fn, args, repeats: int) -> Tuple[float, float]:
  """(best wall time in ms of the compiled fn, XLA peak estimate in MiB)."""
  (ms,), (mib,) = jit_times([fn], args, repeats)
  return ms, mib


def jit_times(fns, args, repeats: int) -> Tuple[List[float], List[float]]:
  """Best wall ms and XLA peak MiB of each fn, repeats interleaved (fair under a varying load)."""
  comp = [_compile(f, args) for f in fns]
  best = [math.inf] * len(fns)
  for _ in range(repeats):
    for i, (c, _) in enumerate(comp):
      t = time.perf_counter()
      jax.block_until_ready(c(*args))
      best[i] = min(best[i], time.perf_counter() - t)
  return [b * 1e3 for b in best], [m for _, m in comp]


def load_spconv():
  """(torch, spconv.pytorch, PointToVoxel) when spconv is installed (optional peer), else None."""
  try:
    import torch
    import spconv.pytorch as spconv_torch
    from spconv.pytorch.utils import PointToVoxel
  except ImportError:
    return None
  return torch, spconv_torch, PointToVoxel


def spconv_voxelize_ms(peer, points: np.ndarray, repeats: int, threads: int) -> float:
  """Best wall ms of spconv's `PointToVoxel.generate_voxel_with_id` (10 points per voxel kept)."""
  torch, _, point_to_voxel = peer
  torch.set_num_threads(threads)
  gen = point_to_voxel(vsize_xyz=VS, coors_range_xyz=PCR, num_point_features=points.shape[1],
                       max_num_voxels=200_000, max_num_points_per_voxel=10)
  pc = torch.from_numpy(points)
  ms, _ = host_time(lambda: gen.generate_voxel_with_id(pc), repeats)
  return ms


def spconv_conv_ms(peer, feats: np.ndarray, coords: np.ndarray, repeats: int, threads: int):
  """spconv `SubMConv3d` (Cin = Cout = C, no bias) best wall ms: (forward with the rulebook built,
  forward with it cached, forward + backward cached; NaN when spconv cannot run its backward: the
  2.3.8 CPU build asks for a CUDA stream in `indice_conv_backward`)."""
  torch, spc, _ = peer
  torch.set_num_threads(threads)
  c = feats.shape[1]
  conv = spc.SubMConv3d(c, c, 3, bias=False, indice_key="bench")
  f = torch.from_numpy(feats)
  ci = torch.from_numpy(np.ascontiguousarray(coords))

  def fresh():
    with torch.no_grad():
      return conv(spc.SparseConvTensor(f, ci, list(SHAPE), 1))

  x = spc.SparseConvTensor(f, ci, list(SHAPE), 1)
  with torch.no_grad():
    conv(x)                                   # builds the rulebook into x.indice_dict

  def cached():
    with torch.no_grad():
      return conv(x)

  fg = f.clone().requires_grad_(True)
  xg = spc.SparseConvTensor(fg, ci, list(SHAPE), 1)
  xg.indice_dict = x.indice_dict

  def fwd_bwd():
    conv.zero_grad(set_to_none=True)
    fg.grad = None
    (conv(xg).features ** 2).sum().backward()

  times = [host_time(fn, repeats)[0] for fn in (fresh, cached)]
  times.append(host_time(fwd_bwd, repeats)[0] if torch.cuda.is_available() else float("nan"))
  return tuple(times)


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


Emit = Callable[[str], None]


def describe_machine(emit: Emit) -> None:
  """Emits the machine / versions line."""
  load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
  emit(f"machine: {host.describe()} | "
       f"jax {jax.__version__} on {jax.devices()[0].platform} | numpy {np.__version__} | "
       f"load avg at start {load[0]:.1f}")


def describe_peer(emit: Emit):
  """Loads the spconv peer and emits what it is; returns it (or None)."""
  peer = load_spconv()
  if peer is not None:
    import spconv
    emit(f"peer: spconv {spconv.__version__} (torch {peer[0].__version__}) measured in this run; spconv 1 thread "
         "(its CPU conv gives wrong rows with more threads, upstream #679), ours on all cores")
  else:
    emit("peer: spconv not installed; spconv columns are the issue's quoted figures scaled by work "
         "(pip install torch==2.13.0 spconv==2.3.8 to measure them)")
  return peer


def bench_voxelize(emit: Emit, frame: np.ndarray, sweeps: np.ndarray, peer, repeats: int) -> None:
  """Section 1: host `voxelize` (vs the naive loop and spconv) and the jitted `voxelize_jax`."""
  emit("")
  emit("voxelize (host numpy), range [-54,-54,-5,54,54,3], voxel [0.3,0.3,0.25], max_voxels 200000")
  emit(f"{'input':<26}{'points':>9}{'voxels':>9}{'ours ms':>10}{'peak MiB':>10}{'naive ms':>11}"
       f"{'naive/ours':>11}{'spconv ms':>11}{'ours/spconv':>12}")
  for name, pts in (("nuScenes frame (1 sweep)", frame), ("10 sweeps (frame+jitter)", sweeps)):
    res = voxelize(pts, PCR, VS, 200_000)
    ms, mib = host_time(lambda: voxelize(pts, PCR, VS, 200_000), repeats)
    if len(pts) < 100_000:
      t = time.perf_counter()
      nv = naive_voxelize(pts)
      naive_ms = (time.perf_counter() - t) * 1e3
      assert nv == int(res.mask.sum()), (nv, int(res.mask.sum()))
      naive_s, ratio_s = f"{naive_ms:11.0f}", f"{naive_ms / ms:11.1f}"
    else:
      naive_s, ratio_s = f"{'-':>11}", f"{'-':>11}"
    if peer is not None:
      spc = spconv_voxelize_ms(peer, pts, repeats, threads=1)
    else:
      spc = 12.0 * len(pts) / 300_000  # the spconv figure, scaled linearly in points
    emit(f"{name:<26}{len(pts):9d}{int(res.mask.sum()):9d}{ms:10.1f}{mib:10.1f}{naive_s}{ratio_s}"
         f"{spc:11.1f}{ms / spc:12.2f}")

  vj = lambda p: voxelize_jax(p, None, tuple(PCR), tuple(VS), 200_000)
  for name, pts in (("voxelize_jax (jit), 1 sweep", frame), ("voxelize_jax (jit), 10 sw.", sweeps)):
    ms, mib = jit_time(vj, (jnp.asarray(pts),), repeats)
    emit(f"{name:<26}{len(pts):9d}{'':9}{ms:10.1f}{mib:10.1f}   (XLA estimate)")


def first_voxels(sweeps: np.ndarray, n: int):
  """The first `n` voxels of the cloud: ((n, 4) batch-zyx coords, (n,) mask)."""
  with warnings.catch_warnings():  # capacity n is meant to cut the voxel set here
    warnings.simplefilter("ignore")
    res = voxelize(sweeps, PCR, VS, n)
  return np.concatenate([np.zeros((n, 1), np.int32), res.coords], axis=1), res.mask


def bench_subm_conv(emit: Emit, sweeps: np.ndarray, peer, repeats: int, rng: np.random.Generator) -> None:
  """Section 2: `subm_conv3d` gather vs pairs (fwd, fwd+bwd) at 20k / 30k voxels, vs numpy and spconv."""
  emit("")
  emit("subm_conv3d 3x3x3 (jit, float32) in a 32x360x360 grid; voxels = first N of the 10-sweep cloud")
  emit("  gather = old path (all 27 offsets, one GEMM); pairs = compacted rulebook (CPU default);")
  emit("  fwd / f+b = forward / forward+backward with the neighbour table cached; +table = forward")
  emit("  with the table built inside (auto path); speedup = gather / pairs")
  emit(f"{'N':>7}{'C':>5}{'nbr/vox':>8}{'table':>7}{'+table':>8}{'gather fwd':>11}{'pairs fwd':>10}"
       f"{'speedup':>8}{'gather f+b':>11}{'pairs f+b':>10}{'speedup':>8}{'MiB g/p':>10}{'naive np':>9}"
       f"{'spconv':>7}{'pairs/spconv':>13}{'max|err| g/p':>18}{'spc +rule':>10}{'spc 2thr':>9}{'p/spc2':>9}"
       f"{'spc f+b':>8}")
  for n in (20_000, 30_000):
    coords, mask = first_voxels(sweeps, n)
    cj, mj = jnp.asarray(coords), jnp.asarray(mask)
    tab_ms, _ = jit_time(lambda c, m: sparse.neighbor_table(c, m, SHAPE, 1), (cj, mj), repeats)
    nbr = jax.jit(lambda c, m: sparse.neighbor_table(c, m, SHAPE, 1))(cj, mj)
    per_vox = float(np.mean(np.sum(np.asarray(nbr) >= 0, axis=1)[mask]))
    for c in (64, 128):
      feats = rng.normal(size=(n, c)).astype(np.float32)
      kernel = (rng.normal(size=(3, 3, 3, c, c)) / math.sqrt(27 * c)).astype(np.float32)
      fj, kj = jnp.asarray(feats), jnp.asarray(kernel)
      full_ms, _ = jit_time(lambda f, k, cc, m: sparse.subm_conv3d(f, cc, m, k, SHAPE, 1), (fj, kj, cj, mj),
                            repeats)

      def conv(impl):
        return lambda f, k, nb: sparse.subm_conv3d(f, cj, mj, k, SHAPE, 1, neighbors=nb, impl=impl)

      def grad(impl):
        return jax.grad(lambda f, k, nb: jnp.sum(conv(impl)(f, k, nb) ** 2), argnums=(0, 1))

      (g_f, p_f, g_b, p_b), mibs = jit_times([conv("gather"), conv("pairs"), grad("gather"), grad("pairs")],
                                              (fj, kj, nbr), repeats)
      t = time.perf_counter()
      ref = naive_conv(feats, coords[mask], kernel)
      naive_ms = (time.perf_counter() - t) * 1e3
      errs = [float(np.max(np.abs(np.asarray(conv(i)(fj, kj, nbr))[mask] - ref))) for i in ("gather", "pairs")]
      if peer is not None:
        spc_rule, spc, spc_fb = spconv_conv_ms(peer, feats[mask], coords[mask], repeats, threads=1)
        spc2 = spconv_conv_ms(peer, feats[mask], coords[mask], repeats, threads=2)[1]
        extra = f"{spc_rule:10.1f}{spc2:9.1f}{p_f / spc2:9.2f}{spc_fb:8.1f}"
      else:
        spc = 15.0 * (n / 20_000) * (c / 64) ** 2  # cached spconv, scaled by work
        extra = ""
      emit(f"{n:7d}{c:5d}{per_vox:8.1f}{tab_ms:7.1f}{full_ms:8.1f}{g_f:11.1f}{p_f:10.1f}{g_f / p_f:8.2f}"
           f"{g_b:11.1f}{p_b:10.1f}{g_b / p_b:8.2f}{f'{mibs[0]:.0f}/{mibs[1]:.0f}':>10}{naive_ms:9.0f}"
           f"{spc:7.1f}{p_f / spc:13.2f}{f'{errs[0]:.1e}/{errs[1]:.1e}':>18}{extra}")
  emit("")


def bench_conv_rule_checks(emit: Emit, sweeps: np.ndarray, repeats: int, rng: np.random.Generator) -> None:
  """The evidence for `subm_conv3d`'s "auto" rule: small N and a solid block, gather vs pairs."""
  emit("subm_conv3d rule checks (cached table, fwd / f+b ms, gather vs pairs at the default tile rows)")
  emit(f"{'set':<22}{'N':>7}{'C':>5}{'nbr/vox':>8}{'gather fwd':>11}{'pairs fwd':>10}{'gather f+b':>11}"
       f"{'pairs f+b':>10}")
  cases = []
  for n in (256, 1024, 4096):
    coords, mask = first_voxels(sweeps, n)
    cases.append((f"nuScenes first {n}", coords, mask, SHAPE))
  s3 = 27  # a solid 27^3 block: every neighbour present (worst case for the rulebook)
  g = np.stack(np.meshgrid(*[np.arange(s3)] * 3, indexing="ij"), -1).reshape(-1, 3)
  cases.append(("solid 27^3 block", np.concatenate([np.zeros((len(g), 1), int), g], 1).astype(np.int32),
                np.ones(len(g), bool), (s3, s3, s3)))
  for name, coords, mask, shape in cases:
    cj, mj = jnp.asarray(coords), jnp.asarray(mask)
    nbr = jax.jit(lambda c, m, shape=shape: sparse.neighbor_table(c, m, shape, 1))(cj, mj)
    per_vox = float(np.mean(np.sum(np.asarray(nbr) >= 0, axis=1)[mask]))
    for c in (16, 64):
      fj = jnp.asarray(rng.normal(size=(len(mask), c)).astype(np.float32))
      kj = jnp.asarray((rng.normal(size=(3, 3, 3, c, c)) / math.sqrt(27 * c)).astype(np.float32))

      def conv(impl, cj=cj, mj=mj, shape=shape):
        return lambda f, k, nb: sparse.subm_conv3d(f, cj, mj, k, shape, 1, neighbors=nb, impl=impl)

      fns = [conv("gather"), conv("pairs")]
      fns += [jax.grad(lambda f, k, nb, fn=fn: jnp.sum(fn(f, k, nb) ** 2), argnums=(0, 1)) for fn in fns]
      (a, b, cc, d), _ = jit_times(fns, (fj, kj, nbr), repeats)
      emit(f"{name:<22}{len(mask):7d}{c:5d}{per_vox:8.1f}{a:11.1f}{b:10.1f}{cc:11.1f}{d:10.1f}")
  emit("")


def bench_pair_tile_rows(emit: Emit, sweeps: np.ndarray, repeats: int, rng: np.random.Generator) -> None:
  """The evidence for `pair_tile_rows`: the pairs path at tile sizes 256..2048, C = 16, 64, 128."""
  emit("pair tile rows T (20000 voxels, cached table): pairs fwd / f+b ms; default = pair_tile_rows(N, C, C)")
  coords, mask = first_voxels(sweeps, 20_000)
  cj, mj = jnp.asarray(coords), jnp.asarray(mask)
  nbr = jax.jit(lambda c, m: sparse.neighbor_table(c, m, SHAPE, 1))(cj, mj)
  tiles = (256, 512, 1024, 2048)
  emit(f"{'C':>5}{'default':>9}" + "".join(f"{f'T={t}':>16}" for t in tiles))
  for c in (16, 64, 128):
    fj = jnp.asarray(rng.normal(size=(20_000, c)).astype(np.float32))
    kj = jnp.asarray((rng.normal(size=(3, 3, 3, c, c)) / math.sqrt(27 * c)).astype(np.float32))
    fns = []
    for t in tiles:
      fw = lambda f, k, nb, t=t: sparse.subm_conv3d(f, cj, mj, k, SHAPE, 1, neighbors=nb, impl="pairs", tile_rows=t)
      fns += [fw, jax.grad(lambda f, k, nb, fw=fw: jnp.sum(fw(f, k, nb) ** 2), argnums=(0, 1))]
    ms, _ = jit_times(fns, (fj, kj, nbr), repeats)
    emit(f"{c:5d}{sparse.pair_tile_rows(20_000, c, c):9d}"
         + "".join(f"{f'{ms[2 * i]:.0f} / {ms[2 * i + 1]:.0f}':>16}" for i in range(len(tiles))))
  emit("")


def bench_window_grouping(emit: Emit, sweeps: np.ndarray, repeats: int, rng: np.random.Generator) -> None:
  """Section 3: one LION window-grouping pass over the whole 10-sweep voxel set."""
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
    ms, mib = jit_time(one_pass, (feats, coords, mask), repeats)
    ng = window.default_num_groups(len(res.mask), g, 1)
    emit(f"{n:7d}{str(win):>16}{g:6d}{ng:8d}{ms:9.1f}{mib:10.0f}")
  emit("")


def describe_peer_columns(emit: Emit, peer) -> None:
  """What the spconv columns are: quoted figures scaled by work, or measured in this process."""
  if peer is None:
    emit("spconv columns: the issue's spconv 2.3.8 CPU figures (PointToVoxel 12 ms / 300k points; SubMConv3d "
         "C=64, 20k voxels ~15 ms cached), scaled linearly in points, voxels and C^2; not re-measured here.")
  else:
    emit("spconv columns: measured above in this process (1 thread; voxelize keeps 10 points per voxel; "
         "spconv = forward with the rulebook cached, spc +rule = built each call, spc 2thr = cached\n"
         "with 2 threads (fast but its rows can be wrong, #679), spc f+b = forward + backward: nan, spconv's CPU build\n"
         "has no backward (indice_conv_backward asks for a CUDA stream).")


def main() -> None:
  ap = argparse.ArgumentParser()
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--out", default="/tmp/bench_sparse.txt")
  ap.add_argument("--quick", action="store_true", help="skip the rule-check and tile-size sections")
  args = ap.parse_args()
  rows: List[str] = []

  def emit(line: str = "") -> None:
    print(line, flush=True)
    rows.append(line)

  t_start = time.perf_counter()
  describe_machine(emit)
  frame = load_frame()
  sweeps = jittered_sweeps(frame, 10)  # frame + 9 copies, 0.3 m jitter, 0.05 s apart
  peer = describe_peer(emit)
  rng = np.random.default_rng(0)
  bench_voxelize(emit, frame, sweeps, peer, args.repeats)
  bench_subm_conv(emit, sweeps, peer, args.repeats, rng)
  if not args.quick:
    bench_conv_rule_checks(emit, sweeps, args.repeats, rng)
    bench_pair_tile_rows(emit, sweeps, args.repeats, rng)
  bench_window_grouping(emit, sweeps, args.repeats, rng)
  describe_peer_columns(emit, peer)
  load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
  emit(f"load avg at end {load[0]:.1f} (timings on a shared machine scale with it)")
  emit(f"total wall time {time.perf_counter() - t_start:.0f} s")
  with open(args.out, "w") as f:
    f.write("\n".join(rows) + "\n")
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
