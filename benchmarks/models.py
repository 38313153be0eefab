"""Model complexity benchmark: the paper's Table "Model Compression Results", ours beside theirs.

For the teacher and every student (and optionally the LION / CenterPoint baselines) at nuScenes
geometry: parameters (jax.eval_shape, all models), activations (output elements of every conv /
linear layer, sparse layers over valid rows: `mambakd_jax.bench.complexity.count_activations`)
and forward latency (median of --runs after --warmup, batch 1, block_until_ready) on one real
nuScenes key frame stacked into a 10-sweep-sized cloud (`stack_sweeps`: sweep k shifted by
0.5 k m along x, time lag 0.05 k s). Prints the table with latency ratios student / teacher and
writes it to --out (default /tmp/bench_models.txt); the parameter table alone also goes to
--params-out (default /tmp/params_table.md).

  python benchmarks/models.py                                   # parameter table of all (seconds)
  python benchmarks/models.py --models teacher,student_d,student_g,student_h --sweeps 10 --runs 5
  python benchmarks/models.py --params-only

CPU note: a nuScenes-size teacher forward takes ~67 s on a loaded 2-core CPU (compile several
minutes), so nothing is timed by default; `--models teacher,student_h --sweeps 1` took ~24 min
here. Use --sweeps 10 (the paper's input size) on an accelerator.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


from mambakd_jax.bench import complexity as cx  # noqa: E402
from mambakd_jax.bench import host  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
FRAME = os.path.join(ROOT, "tests", "data", "mmdet3d_demo_nuscenes",
                     "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin")
# The paper's Table (width 3DB/BB/DH, depth 3DB; params M, activations M, latency ms on an A4000).
PAPER = {
    "teacher": (1.00, 1.00, 1.00, 1.00, 23.52, 339.2, 199),
    "student_a": (1.00, 0.50, 0.50, 1.00, 11.60, 238.4, 158),
    "student_b": (0.75, 0.50, 0.50, 1.00, 7.40, 189.7, 147),
    "student_c": (0.50, 0.25, 0.25, 1.00, 3.18, 112.6, 105),
    "student_d": (1.00, 1.00, 1.00, 0.50, 11.04, 315.4, 108),
    "student_e": (0.75, 0.50, 0.50, 0.50, 4.44, 172.3, 77),
    "student_f": (0.50, 0.25, 0.25, 0.50, 1.74, 107.6, 51),
    "student_g": (1.00, 1.00, 1.00, 0.25, 10.50, 297.7, 97),
    "student_h": (0.75, 0.50, 0.50, 0.25, 4.11, 161.0, 71),
    "lion": (None, None, None, None, 16.52, None, 185),
    "centerpoint": (None, None, None, None, 5.98, None, 26),
}


PARAM_NOTES = """Depth mapping (config.apply_pruning): depth 0.5 -> 2 MBBs (teacher blocks 0 and 2, dow z-strides 4, 4,
so the BEV input is unchanged), LION depth 1, 1 shallow Mamba layer; depth 0.25 -> the same 2 MBBs with
the shallow branch reduced to Conv3D + LayerNorm. Mamba layers (x + y passes, incl. linear_out):
teacher 21, depth 0.5: 7, depth 0.25: 5. Keeping 4 blocks and only thinning them leaves student-d
at >= 14.9 M (paper 11.04 M).

The depth rows (d-h) and LION land within 5 %; the width-only rows (teacher, a, b, c) cannot all
land within 15 % with a LION-structured teacher: teacher -> student-a halves only the BB / DH
widths and the paper loses 11.92 M, which under channel scaling (a layer loses at most 75 % of
its weights) needs BB + DH >= 15.9 M at full width; but student-d keeps BB / DH at full width and
has 11.04 M in total. With DSVT's BB + TransFusion head (6.1 M) and four LION-style MBBs (12.9 M:
LION's own 3D backbone is 10.0 M, the paper's LION row 16.52 M matches ours, 16.12 M) the teacher
is 18.97 M (0.81) and a / b / c are 1.22-1.25 x the paper's.
"""


def load_config(name: str, scale: str = "nuscenes"):
  """`configs/<name>.py:get_config(scale)` (name may also be a path); see pipeline.load_config_file."""
  from mambakd_jax.pipeline import load_config_file
  return load_config_file(name, scale)


def params_table(names) -> str:
  rows = ["| model | width 3DB/BB/DH | depth 3DB | MBBs x (deep depth, shallow layers) | params ours (M) | "
          "paper (M) | ours / paper |", "|---|---|---|---|---|---|---|"]
  for n in names:
    c = load_config(n)
    p = cx.count_params(c) / 1e6
    w3, wb, wd, d3, pp = PAPER[n][:5]
    b = c.model.backbone3d
    arch = (f"{b.num_blocks} x ({list(b.depths)}, {list(b.shallow_layers)})" if b.type == "multi_branch"
            else b.type)
    width = "-" if w3 is None else f"{w3:.2f}/{wb:.2f}/{wd:.2f}"
    depth = "-" if d3 is None else f"{d3:.2f}"
    rows.append(f"| {n} | {width} | {depth} | {arch} | {p:.2f} | {pp:.2f} | {p / pp:.2f} |")
  return "\n".join(rows)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--models", default="",
                  help="comma list of configs to time, e.g. teacher,student_d,student_g,student_h (default: none, "
                       "parameters only; a nuScenes-size teacher forward takes ~1 min on a 2-core CPU)")
  ap.add_argument("--param-models", default=",".join(k for k in PAPER),
                  help="configs whose parameters are counted (cheap)")
  ap.add_argument("--sweeps", type=int, default=1, help="sweeps stacked from the real frame (paper: 10)")
  ap.add_argument("--points", default=FRAME, help="point file (.pcd.bin / .bin / .npy)")
  ap.add_argument("--runs", type=int, default=3)
  ap.add_argument("--warmup", type=int, default=1)
  ap.add_argument("--params-only", action="store_true")
  ap.add_argument("--out", default="/tmp/bench_models.txt")
  ap.add_argument("--params-out", default="/tmp/params_table.md")
  args = ap.parse_args(argv)

  import jax
  lines = [f"# mambakd_jax model complexity ({time.strftime('%Y-%m-%d %H:%M')})",
           f"machine: {platform.node()} | {host.describe()}; "
           f"jax {jax.__version__} on {jax.devices()[0].platform}:{jax.devices()[0].device_kind}"]
  pnames = [n for n in args.param_models.split(",") if n]
  ptab = params_table(pnames)
  lines += ["", "## Parameters at nuScenes scale (ours vs the paper's Table)", "", ptab]
  with open(args.params_out, "w") as f:
    f.write("# Parameter counts: ours vs the paper\n\n" + ptab + "\n\n" + PARAM_NOTES)
  if not args.params_only:
    pts = cx.stack_sweeps(cx.load_points(args.points), num_sweeps=args.sweeps)
    lines += ["", f"## Complexity on {os.path.basename(args.points)} stacked x{args.sweeps} ({len(pts)} points), "
              f"batch 1, median of {args.runs} after {args.warmup} warm-up",
              "", "| model | params (M) | paper | activations (M) | paper | latency ms (median / p90) | "
              "paper | latency ratio vs teacher | paper ratio | voxels | device |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    res = {}
    for n in [m for m in args.models.split(",") if m]:
      t0 = time.time()
      r = cx.measure_complexity(load_config(n), pts, runs=args.runs, warmup=args.warmup)
      r["wall_s"] = round(time.time() - t0, 1)
      res[n] = r
      print(json.dumps({n: r}), flush=True)
    t = res.get("teacher")
    for n, r in res.items():
      pp = PAPER[n]
      ratio = f"{r['latency_ms'] / t['latency_ms']:.2f}" if t else "-"
      pratio = f"{pp[6] / PAPER['teacher'][6]:.2f}"
      pact = "-" if pp[5] is None else f"{pp[5]:.1f}"
      lines.append(f"| {n} | {r['params'] / 1e6:.2f} | {pp[4]:.2f} | {r['activations'] / 1e6:.1f} | {pact} | "
                   f"{r['latency_ms']:.1f} / {r['latency_p90_ms']:.1f} | {pp[6]} | {ratio} | {pratio} | "
                   f"{r['num_voxels']} | {r['device']} |")
    lines += ["", "Paper latency: NVIDIA RTX A4000 (PyTorch/CUDA); ours: the device above (XLA), so compare "
              "ratios, not milliseconds."]
  text = "\n".join(lines)
  print(text)
  with open(args.out, "w") as f:
    f.write(text + "\n")


if __name__ == "__main__":
  main()
