"""KD regions without labels: the paper's stated limitation ("relies on ground-truth bounding boxes").

    python experiments/kd_unlabelled.py --workdir runs/kd_unlab --scale demo --seeds 1 --steps 200 \
        --teacher-steps 200

A fraction `--labelled` of the training frames keeps its labels (config.data.labelled_fraction; the
same frames `config.data.subset` picks). Per seed, the student is trained
  none_labelled  without KD, on the labelled frames only;
  gt_labelled    with the paper's KD (GT boxes as KD regions), on the labelled frames only;
  gt_all         with KD on every frame; the unlabelled ones add no detection loss, and with GT
                 regions they get head KD only (their box-aware term has no boxes);
  union_all      as gt_all, with KD regions = GT boxes plus the teacher's detections scoring >=
                 distill.teacher_box_score (config.distill.box_source = "union"), so the unlabelled
                 frames are box-aware distilled too.
The teacher is trained (seed 0) on the labelled frames only, so no arm sees a label of an unlabelled
frame; `--teacher-ckpt` (a folder or builtin:<name>) uses another teacher instead (the shipped demo
teacher was trained on every label). Writes `kd_unlabelled.json` / `.md` into the workdir; finished
runs are cached (`<workdir>/<arm>/seed<k>/result.json`), so an interrupted sweep resumes.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

# arm -> (KD method, data overrides, distill.box_source)
ARMS = {
    "none_labelled": ("none", "subset", "gt"),
    "gt_labelled": ("ours", "subset", "gt"),
    "gt_all": ("ours", "labelled_fraction", "gt"),
    "union_all": ("ours", "labelled_fraction", "union"),
}
LABELS = {"none_labelled": "Student w/o KD, labelled frames only",
          "gt_labelled": "Student + KD (GT regions), labelled frames only",
          "gt_all": "Student + KD (GT regions), all frames",
          "union_all": "Student + KD (GT + teacher regions), all frames"}


def main(argv: Optional[List[str]] = None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  common.add_common_args(p)
  p.add_argument("--student", default="student_h")
  p.add_argument("--labelled", type=float, default=0.5, help="fraction of training frames with labels")
  p.add_argument("--arms", default=",".join(ARMS), help="comma list out of " + ",".join(ARMS))
  p.add_argument("--teacher-ckpt", default="", help="use this teacher (a folder with checkpoints/ and "
                 "config.json, or builtin:<name>) instead of training one on the labelled frames")
  a = p.parse_args(argv)
  arms = [m.strip() for m in a.arms.split(",") if m.strip()]
  bad = [m for m in arms if m not in ARMS]
  if bad:
    p.error(f"unknown arms {bad}; choose from {tuple(ARMS)}")
  if not 0.0 < a.labelled < 1.0:
    p.error(f"--labelled {a.labelled}: must be in (0, 1)")
  if a.subset is not None:
    p.error("--subset is not used here: --labelled picks the labelled frames")
  seeds = common.parse_seeds(a.seeds)
  data_dir = a.workdir
  t_cfg = common.configure("teacher", a)
  if not a.teacher_ckpt:   # a teacher trained here sees the labelled frames only
    t_cfg.data.subset = a.labelled
  s_base = common.configure(a.student, a)
  teacher_dir, teacher = common.frozen_teacher(p, a, t_cfg, s_base, data_dir)
  results = {"teacher": [teacher]}
  results.update({m: [] for m in arms})
  for s in seeds:   # seed-major: an interrupted sweep leaves complete, paired seeds behind
    for arm in arms:
      method, which, source = ARMS[arm]
      c = s_base.copy_and_resolve_references()
      setattr(c.data, which, a.labelled)
      c.distill.box_source = source
      run = os.path.join(a.workdir, arm, f"seed{s}")
      results[arm].append(common.distill_and_eval(c, t_cfg, teacher_dir, run, a, s, data_dir, method))
      print(f"{arm} seed {s}: mAP {results[arm][-1]['mAP']:.4f} NDS {results[arm][-1]['NDS']:.4f}", flush=True)
  t_label = "Teacher (seed 0), " + ("--teacher-ckpt " + a.teacher_ckpt if a.teacher_ckpt else "labelled frames only")
  rows, summary, header = common.metric_rows(results, {"teacher": t_label, **{m: LABELS[m] for m in arms}})
  md = common.header_lines("KD on frames without labels", argv)
  md += (f"\nStudent: {a.student}; scale {a.scale}; labelled fraction {a.labelled}; seeds {seeds} "
         f"(mean ± std over seeds; teacher: one run).\n\n")
  md += common.markdown_table(["Run"] + header, rows)
  paths = common.write_results(a.workdir, "kd_unlabelled", {
      "machine": common.machine(), "date": common.now(), "argv": argv or sys.argv, "scale": a.scale,
      "labelled": a.labelled, "seeds": seeds, "student": a.student, "teacher_ckpt": a.teacher_ckpt,
      "runs": results, "summary": summary}, md)
  print(md)
  print("wrote", paths)
  return 0


if __name__ == "__main__":
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  sys.exit(main())
