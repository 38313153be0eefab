"""The paper's Table "Comparison of Knowledge Distillation Methods" (student-d, 20 % of the data).

    python experiments/kd_methods.py --workdir runs/kd --scale demo --seeds 3
    python experiments/kd_methods.py --workdir runs/kd --scale nuscenes --data-root /data/nuscenes --subset 0.2
  python experiments/kd_methods.py --workdir runs/kd --scale demo --teacher-ckpt builtin:teacher_demo

One teacher (seed 0) is trained (or, with --teacher-ckpt, loaded: a checkpoint folder or `builtin:<name>`
of `mambakd_jax/assets/`, which must have been trained on this run's model and data config), then student-d without KD and with every KD method
(FitNet, Mimic, FG, SparseKD, PointDistiller, itKD, ours, and ours on every common voxel instead of the
box-aware ones: `ours_all`) for each seed; all on the same data
subset. Writes `kd_methods.json` / `kd_methods.md` (mATE ... mAAE, mAP, NDS as mean ± std over
seeds) into the workdir. Finished runs are cached in `<workdir>/<run>/seed<k>/result.json`, so an
interrupted sweep resumes.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

METHODS = ("none", "fitnet", "mimic", "fg", "sparsekd", "pointdistiller", "itkd", "ours", "ours_all")
# Rows that are a KD method with other distill settings: name -> (method, config.distill overrides).
VARIANTS = {"ours_all": ("ours", {"box_aware": False})}   # the naive variant: every common voxel
LABELS = {"none": "Student model w/o KD", "fitnet": "Student model + FitNet", "mimic": "Student model + Mimic",
          "fg": "Student model + FG", "sparsekd": "Student model + SparseKD",
          "pointdistiller": "Student model + PointDistiller", "itkd": "Student model + itKD",
          "ours": "Student model + Ours",
          "ours_all": "Student model + Ours, all common voxels (not box-aware)"}


def main(argv: Optional[List[str]] = None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  common.add_common_args(p)
  p.add_argument("--student", default="student_d")
  p.add_argument("--methods", default=",".join(METHODS), help="comma list out of " + ",".join(METHODS))
  p.add_argument("--teacher-ckpt", default="", help="use this teacher instead of training one: a folder "
                 "with checkpoints/ and config.json, or builtin:<name>")
  a = p.parse_args(argv)
  methods = [m.strip() for m in a.methods.split(",") if m.strip()]
  bad = [m for m in methods if m not in METHODS]
  if bad:
    p.error(f"unknown methods {bad}; choose from {METHODS}")
  seeds = common.parse_seeds(a.seeds)
  if a.subset is None:
    a.subset = 0.2 if a.scale == "nuscenes" else 1.0
  data_dir = a.workdir   # the synthetic set is generated once into <workdir>/data
  t_cfg = common.configure("teacher", a)
  s_cfg = common.configure(a.student, a)
  teacher_dir, teacher = common.frozen_teacher(p, a, t_cfg, s_cfg, data_dir)
  results = {"teacher": [teacher]}
  results.update({m: [] for m in methods})
  for s in seeds:   # seed-major: an interrupted sweep leaves complete, paired seeds behind
    for m in methods:
      run = os.path.join(a.workdir, f"{a.student}_{m}", f"seed{s}")
      method, overrides = VARIANTS.get(m, (m, {}))
      cfg = s_cfg
      if overrides:
        cfg = s_cfg.copy_and_resolve_references()
        cfg.distill.update(overrides)
      results[m].append(common.distill_and_eval(cfg, t_cfg, teacher_dir, run, a, s, data_dir, method))
      print(f"{m} seed {s}: mAP {results[m][-1]['mAP']:.4f} NDS {results[m][-1]['NDS']:.4f}", flush=True)
  rows, summary, header = common.metric_rows(
      results, {"teacher": "Teacher model w/o KD (seed 0)", **{m: LABELS[m] for m in methods}})
  md = common.header_lines("Comparison of knowledge distillation methods", argv)
  md += (f"\nStudent: {a.student}; scale {a.scale}; training subset {a.subset}; seeds {seeds} "
         f"(mean ± std over seeds; teacher: one run).\n\n")
  md += common.markdown_table(["KD scheme"] + header, rows)
  paths = common.write_results(a.workdir, "kd_methods", {
      "machine": common.machine(), "date": common.now(), "argv": argv or sys.argv, "scale": a.scale,
      "subset": a.subset, "seeds": seeds, "student": a.student, "runs": results, "summary": summary}, md)
  print(md)
  print("wrote", paths)
  return 0


if __name__ == "__main__":
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  sys.exit(main())
