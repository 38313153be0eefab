"""The paper's Table "Effect of Shallow and Deep Mamba Branches in the Teacher Model".

    python experiments/ablation_branches.py --workdir runs/abl_branches --scale demo --seeds 3
    python experiments/ablation_branches.py --workdir runs/abl_branches --scale nuscenes --data-root /data/nuscenes

Trains the teacher with `config.model.backbone3d.branches` = ("shallow",), ("deep",) and
("shallow", "deep") (the paper: full training set) and reports mAP / NDS (mean ± std over seeds).
Writes `ablation_branches.json` / `.md`.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

VARIANTS = (("shallow", "Shallow Mamba only", ("shallow",)), ("deep", "Deep Mamba only", ("deep",)),
            ("both", "Shallow + Deep Mamba", ("shallow", "deep")))


def main(argv: Optional[List[str]] = None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  common.add_common_args(p)
  p.add_argument("--variants", default="shallow,deep,both")
  a = p.parse_args(argv)
  keys = [k.strip() for k in a.variants.split(",") if k.strip()]
  known = {v[0]: v for v in VARIANTS}
  bad = [k for k in keys if k not in known]
  if bad:
    p.error(f"unknown variants {bad}; choose from {list(known)}")
  seeds = common.parse_seeds(a.seeds)
  if a.subset is None:
    a.subset = 1.0
  data_dir = a.workdir   # the synthetic set is generated once into <workdir>/data
  results, table, summary = {}, [], {}
  for k in keys:
    _, label, branches = known[k]
    cfg = common.configure("teacher", a)
    cfg.model.backbone3d.branches = branches
    cfg.name = f"teacher_{k}"
    results[k] = [common.train_and_eval(cfg, os.path.join(a.workdir, k, f"seed{s}"), a, s, data_dir)
                  for s in seeds]
    st = {m: common.mean_std([r[m] for r in results[k]]) for m in ("mAP", "NDS")}
    summary[k] = st
    table.append([label, common.pm(st["mAP"], 100.0), common.pm(st["NDS"], 100.0)])
    print(f"{k}: mAP {common.pm(st['mAP'], 100.0)}", flush=True)
  md = common.header_lines("Shallow / deep Mamba branches of the teacher", argv)
  md += f"\nScale {a.scale}; subset {a.subset}; seeds {seeds}.\n\n"
  md += common.markdown_table(["Teacher configuration", "mAP (%) ↑", "NDS (%) ↑"], table)
  paths = common.write_results(a.workdir, "ablation_branches", {
      "machine": common.machine(), "date": common.now(), "argv": argv or sys.argv, "scale": a.scale,
      "subset": a.subset, "seeds": seeds, "runs": results, "summary": summary}, md)
  print(md)
  print("wrote", paths)
  return 0


if __name__ == "__main__":
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  sys.exit(main())
