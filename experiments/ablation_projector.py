"""The paper's Table "Comparison of Different Feature-transfer Designs and Projection Modules".

    python experiments/ablation_projector.py --workdir runs/abl_proj --scale demo --seeds 3

student-d (20 % of the data at nuScenes scale) without KD, with naive all-voxel feature KD
(Mamba projector) and with box-aware KD through 1x1-conv, MLP, Transformer and Mamba projectors.
One teacher (seed 0). Writes `ablation_projector.json` / `.md` (mAP, NDS mean ± std over seeds).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

# (key, label, box_aware, projector); key "none" = no KD.
VARIANTS = (
    ("none", "Student w/o KD", None, None),
    ("naive_mamba", "Naive feature KD (all voxels)", False, "mamba"),
    ("box_conv1x1", "Box-aware KD + 1x1 Conv", True, "conv1x1"),
    ("box_mlp", "Box-aware KD + MLP", True, "mlp"),
    ("box_transformer", "Box-aware KD + Transformer", True, "transformer"),
    ("box_mamba", "Ours (box-aware KD + Mamba encoder)", True, "mamba"),
)


def main(argv: Optional[List[str]] = None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  common.add_common_args(p)
  p.add_argument("--student", default="student_d")
  p.add_argument("--variants", default=",".join(v[0] for v in VARIANTS))
  a = p.parse_args(argv)
  keys = [k.strip() for k in a.variants.split(",") if k.strip()]
  known = {v[0]: v for v in VARIANTS}
  bad = [k for k in keys if k not in known]
  if bad:
    p.error(f"unknown variants {bad}; choose from {list(known)}")
  seeds = common.parse_seeds(a.seeds)
  if a.subset is None:
    a.subset = 0.2 if a.scale == "nuscenes" else 1.0
  data_dir = a.workdir   # the synthetic set is generated once into <workdir>/data
  t_cfg = common.configure("teacher", a)
  teacher_dir = os.path.join(a.workdir, "teacher", "seed0")
  common.train_and_eval(t_cfg, teacher_dir, a, 0, data_dir)
  results, table, summary = {}, [], {}
  for k in keys:
    _, label, box_aware, proj = known[k]
    s_cfg = common.configure(a.student, a)
    if proj is not None:
      s_cfg.distill.box_aware = bool(box_aware)
      s_cfg.distill.projector = proj
    method = "none" if proj is None else "ours"
    results[k] = [common.distill_and_eval(s_cfg, t_cfg, teacher_dir, os.path.join(a.workdir, k, f"seed{s}"),
                                          a, s, data_dir, method) for s in seeds]
    st = {m: common.mean_std([r[m] for r in results[k]]) for m in ("mAP", "NDS")}
    summary[k] = st
    table.append([label, "-" if box_aware is None else ("✓" if box_aware else "✗"), proj or "-",
                  common.pm(st["mAP"], 100.0), common.pm(st["NDS"], 100.0)])
    print(f"{k}: mAP {common.pm(st['mAP'], 100.0)}", flush=True)
  md = common.header_lines("Feature-transfer designs and projection modules", argv)
  md += f"\nStudent {a.student}; scale {a.scale}; subset {a.subset}; seeds {seeds}.\n\n"
  md += common.markdown_table(["Method", "Box aware", "Projector", "mAP (%) ↑", "NDS (%) ↑"], table)
  paths = common.write_results(a.workdir, "ablation_projector", {
      "machine": common.machine(), "date": common.now(), "argv": argv or sys.argv, "scale": a.scale,
      "subset": a.subset, "seeds": seeds, "runs": results, "summary": summary}, md)
  print(md)
  print("wrote", paths)
  return 0


if __name__ == "__main__":
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  sys.exit(main())
