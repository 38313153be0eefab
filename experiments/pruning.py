"""The paper's Table "Model Compression Results" (teacher and students a-h, CPR).

    python experiments/pruning.py --workdir runs/pruning --scale demo --seeds 1
    python experiments/pruning.py --workdir runs/pruning --scale nuscenes --data-root /data/nuscenes --subset 0.2

Trains the teacher and students a-h without KD (the table that selects d, g and h for
distillation), measures params, activations and batch-1 latency (`mambakd_jax.bench.complexity`,
on this machine) and computes CPR = 0.5 (1 - lat_s / lat_t) + 0.5 (mAP_s / mAP_t)^3
(`mambakd_jax.eval.cpr`). mAP is the mean over seeds. Writes `pruning.json` / `pruning.md`.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

MODELS = ("teacher",) + tuple(f"student_{c}" for c in "abcdefgh")


def complexity(cfg, run_dir: str, runs: int, warmup: int):
  from mambakd_jax.bench.complexity import measure_complexity
  return common.cached(os.path.join(run_dir, "complexity"),
                       lambda: measure_complexity(cfg, None, runs=runs, warmup=warmup))


def main(argv: Optional[List[str]] = None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  common.add_common_args(p)
  p.add_argument("--models", default=",".join(MODELS))
  p.add_argument("--latency-runs", type=int, default=10)
  p.add_argument("--latency-warmup", type=int, default=2)
  a = p.parse_args(argv)
  models = [m.strip() for m in a.models.split(",") if m.strip()]
  if "teacher" not in models:
    p.error("--models must include the teacher (CPR is relative to it)")
  seeds = common.parse_seeds(a.seeds)
  if a.subset is None:
    a.subset = 0.2 if a.scale == "nuscenes" else 1.0
  data_dir = a.workdir   # the synthetic set is generated once into <workdir>/data
  rows = {}
  for name in models:
    cfg = common.configure(name, a)
    runs = [common.train_and_eval(cfg, os.path.join(a.workdir, name, f"seed{s}"), a, s, data_dir) for s in seeds]
    cx = complexity(cfg, os.path.join(a.workdir, name), a.latency_runs, a.latency_warmup)
    pr = cfg.model.pruning
    rows[name] = {
        "name": name, "widths": [pr.width_3db, pr.width_bb, pr.width_dh], "depth_3db": pr.depth_3db,
        "params_m": cx["params"] / 1e6, "activations_m": cx["activations"] / 1e6,
        "latency_ms": cx["latency_ms"], "device": cx["device"],
        "mAP": 100.0 * common.mean_std([r["mAP"] for r in runs])["mean"],
        "mAP_stats": common.mean_std([r["mAP"] for r in runs]), "runs": runs,
    }
    print(f"{name}: mAP {rows[name]['mAP']:.2f}, latency {cx['latency_ms']:.1f} ms, params {cx['params']}", flush=True)
  from mambakd_jax.eval import cpr as cpr_lib
  teacher = rows["teacher"]
  students = [rows[m] for m in models if m != "teacher"]
  table = []
  ranked = {r["name"]: r for r in cpr_lib.rank_students(teacher, students)} if teacher["mAP"] > 0 else {}
  for m in models:
    r = rows[m]
    c = ranked.get(m, {}).get("cpr")
    table.append([m, *[f"{w:.2f}" for w in r["widths"]], f"{r['depth_3db']:.2f}", "1.00",
                  f"{r['params_m']:.2f}", f"{r['activations_m']:.1f}", f"{r['latency_ms']:.1f}",
                  common.pm(r["mAP_stats"], 100.0), "-" if c is None else f"{c:.3f}"])
  md = common.header_lines("Model compression results (pruning) and CPR", argv)
  md += (f"\nScale {a.scale}; training subset {a.subset}; seeds {seeds}; latency: batch 1 on "
         f"{teacher['device']} (median of {a.latency_runs}). Students trained without KD.")
  if not ranked:
    md += " CPR is undefined: the teacher's mAP is 0 (train longer)."
  md += "\n\n" + common.markdown_table(
      ["Detector", "W 3DB", "W BB", "W DH", "D 3DB", "D BB", "Params (M)", "Activations (M)",
       "Latency (ms)", "mAP", "CPR"], table)
  paths = common.write_results(a.workdir, "pruning", {
      "machine": common.machine(), "date": common.now(), "argv": argv or sys.argv, "scale": a.scale,
      "subset": a.subset, "seeds": seeds, "rows": rows, "cpr": ranked}, md)
  print(md)
  print("wrote", paths)
  return 0


if __name__ == "__main__":
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  sys.exit(main())
