"""Batch-1 inference on a real frame: one static capacity vs capacity buckets, side by side.

  python benchmarks/inference.py                       # teacher + student-h at nuScenes geometry
  python benchmarks/inference.py --models student_h --scale demo --runs 5

For each model, the eval-mode forward (the latency `--mode complexity` reports) on the real nuScenes
key frame in tests/data, once padded to config.data.max_voxels ("static", the code before buckets)
and once cut to its capacity bucket ("bucketed", data/buckets.py), with the same random weights:
compile time, median latency over --runs after --warmup, voxel capacity, the detector's
`dropped_voxels` (real voxels that lost a slot inside the backbone: must be 0 for the bucket to be
exact), the largest difference of the head outputs between the two, and XLA's FLOPs / bytes of each
executable. Each (model, variant) runs in its own process.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
from mambakd_jax.bench import host  # noqa: E402
FRAME = os.path.join(ROOT, "tests", "data", "mmdet3d_demo_nuscenes",
                     "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin")


def frame_model(name: str, scale: str, points, seed: int = 0):
  """(config, the frame's batch as jax arrays, random variables of seed) of configs/<name>.py:scale."""
  import jax
  import jax.numpy as jnp
  from mambakd_jax.bench.complexity import frame_batch
  from mambakd_jax.models.detector import init_detector
  from mambakd_jax.pipeline import load_config_file
  cfg = load_config_file(name, scale)
  batch = frame_batch(cfg, points)
  return cfg, {k: jnp.asarray(v) for k, v in batch.items()}, init_detector(cfg, jax.random.PRNGKey(seed), batch)


def child(model: str, scale: str, variant: str, runs: int, warmup: int, out_npz: str) -> dict:
  import jax
  import jax.numpy as jnp
  import numpy as np
  from mambakd_jax.bench.complexity import frame_batch, load_points, time_fn
  from mambakd_jax.models.detector import build_detector, init_detector
  from mambakd_jax.pipeline import load_config_file
  cfg = load_config_file(model, scale)
  if variant == "static":
    cfg.data.capacity_buckets = []
  pts = load_points(FRAME)
  batch = frame_batch(cfg, pts)
  jb = {k: jnp.asarray(v) for k, v in batch.items()}
  variables = init_detector(cfg, jax.random.PRNGKey(0), frame_batch(cfg, pts))
  det = build_detector(cfg)
  fwd = jax.jit(lambda v, b: (lambda o: (o.head, o.stats["dropped_voxels"]))(det.apply(v, b, train=False)))
  t0 = time.perf_counter()
  compiled = fwd.lower(variables, jb).compile()
  compile_s = time.perf_counter() - t0
  head, dropped = compiled(variables, jb)
  times = time_fn(compiled, (variables, jb), runs, warmup)
  np.savez(out_npz, *[np.asarray(x) for x in jax.tree.leaves(head)])
  try:
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    flops, nbytes = float(ca.get("flops", 0.0)), float(ca.get("bytes accessed", 0.0))
  except Exception:
    flops = nbytes = 0.0
  lat = float(np.median(times)) / 1e3
  return {"model": model, "variant": variant, "capacity": int(batch["voxel_mask"].shape[1]),
          "real_voxels": int(batch["voxel_mask"].sum()), "dropped_voxels": int(dropped),
          "compile_s": round(compile_s, 1), "latency_s": round(lat, 3),
          "gflop": round(flops / 1e9, 1), "gbyte": round(nbytes / 1e9, 1),
          "achieved_gflops": round(flops / lat / 1e9, 2) if lat else 0.0}


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--models", default="teacher,student_h")
  ap.add_argument("--scale", default="nuscenes")
  ap.add_argument("--runs", type=int, default=3)
  ap.add_argument("--warmup", type=int, default=1)
  ap.add_argument("--json", default="")
  ap.add_argument("--child", default="", help=argparse.SUPPRESS)
  ap.add_argument("--npz", default="", help=argparse.SUPPRESS)
  args = ap.parse_args()
  if args.child:
    model, variant = args.child.split(":")
    print("RESULT " + json.dumps(child(model, args.scale, variant, args.runs, args.warmup, args.npz)), flush=True)
    return
  import jax
  import numpy as np
  print(f"machine: {host.describe()} | jax {jax.__version__} on "
        f"{jax.devices()[0].platform} | load avg {os.getloadavg()[0]:.1f} | frame {os.path.basename(FRAME)}",
        flush=True)
  env = dict(os.environ, MAMBAKD_XLA_CACHE="", MAMBAKD_NO_PROGRESS="1")
  rows, lat = [], {}
  for model in [m.strip() for m in args.models.split(",") if m.strip()]:
    heads = {}
    for variant in ("static", "bucketed"):
      npz = f"/tmp/mambakd_bench_inference_{model}_{variant}.npz"
      cmd = [sys.executable, os.path.abspath(__file__), "--child", f"{model}:{variant}", "--scale", args.scale,
             "--runs", str(args.runs), "--warmup", str(args.warmup), "--npz", npz]
      p = subprocess.run(cmd, env=env, capture_output=True, text=True)
      line = [l for l in p.stdout.splitlines() if l.startswith("RESULT ")]
      if p.returncode != 0 or not line:
        print(f"{model:10s} {variant:9s} FAILED (rc {p.returncode}): {p.stderr.strip().splitlines()[-1:]}", flush=True)
        continue
      r = json.loads(line[0][len("RESULT "):])
      with np.load(npz) as z:
        heads[variant] = [z[k] for k in sorted(z.files, key=lambda k: int(k.split("_")[1]))]
      rows.append(r)
      lat[(model, variant)] = r["latency_s"]
      print(f"{model:10s} {variant:9s} capacity {r['capacity']:6d} (real {r['real_voxels']}, dropped "
            f"{r['dropped_voxels']}) | compile {r['compile_s']:6.1f} s | latency {r['latency_s']:7.3f} s | "
            f"{r['gflop']:7.1f} GFLOP, {r['achieved_gflops']:6.2f} GFLOP/s", flush=True)
    if len(heads) == 2:
      diff = max(float(np.max(np.abs(a - b))) if a.size else 0.0 for a, b in zip(heads["static"], heads["bucketed"]))
      print(f"{model:10s} bucketed vs static: {lat[(model, 'static')] / lat[(model, 'bucketed')]:.2f}x faster, "
            f"max |head output difference| {diff:.2e}", flush=True)
      rows[-1]["max_head_diff_vs_static"] = diff
  for v in ("static", "bucketed"):
    if ("teacher", v) in lat and ("student_h", v) in lat:
      print(f"student-h / teacher latency ({v}): {lat[('student_h', v)] / lat[('teacher', v)]:.2f}")
  if args.json:
    from mambakd_jax.fileio import write_json
    write_json(args.json, rows, indent=1)


if __name__ == "__main__":
  main()
