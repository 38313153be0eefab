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
METRICS = ("mATE", "mASE", "mAOE", "mAVE", "mAAE", "mAP", "NDS")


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
  t_cfg.data.subset = a.labelled
  s_base = common.configure(a.student, a)
  if a.teacher_ckpt:
    from mambakd_jax import pipeline
    teacher_dir = pipeline.builtin_path(a.teacher_ckpt)
    if not os.path.isfile(os.path.join(teacher_dir, "config.json")):
      p.error(f"--teacher-ckpt {a.teacher_ckpt}: no config.json in {teacher_dir}")
    diffs = pipeline.shipped_differences(pipeline.teacher_config(s_base), teacher_dir)
    if diffs:
      p.error(f"--teacher-ckpt {a.teacher_ckpt} was trained with another model / data config: {', '.join(diffs[:6])}")
    teacher = common.cached(os.path.join(a.workdir, "teacher", "loaded"), lambda: dict(
        common.evaluate_workdir(t_cfg, teacher_dir, data_dir, a.eval_samples), seed=0, config=t_cfg.name,
        checkpoint=a.teacher_ckpt))
  else:
    teacher_dir = os.path.join(a.workdir, "teacher", "seed0")
    teacher = common.train_and_eval(t_cfg, teacher_dir, a, 0, data_dir)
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
  rows, summary = [], {}
  for key in ["teacher"] + arms:
    stats = {k: common.mean_std([r[k] for r in results[key]]) for k in METRICS}
    summary[key] = stats
    label = ("Teacher (seed 0), " + ("--teacher-ckpt " + a.teacher_ckpt if a.teacher_ckpt else "labelled frames only")
             if key == "teacher" else LABELS[key])
    rows.append([label] + [common.pm(stats[k], 100.0 if k in ("mAP", "NDS") else 1.0,
                                     ".2f" if k in ("mAP", "NDS") else ".3f") for k in METRICS])
  md = common.header_lines("KD on frames without labels", argv)
  md += (f"\nStudent: {a.student}; scale {a.scale}; labelled fraction {a.labelled}; seeds {seeds} "
         f"(mean ± std over seeds; teacher: one run).\n\n")
  md += common.markdown_table(["Run"] + [f"{k} {'↑' if k in ('mAP', 'NDS') else '↓'}" for k in METRICS], rows)
  paths = common.write_results(a.workdir, "kd_unlabelled", {
      "machine": common.machine(), "date": common.now(), "argv": argv or sys.argv, "scale": a.scale,
      "labelled": a.labelled, "seeds": seeds, "student": a.student, "teacher_ckpt": a.teacher_ckpt,
      "runs": results, "summary": summary}, md)
  print(md)
  print("wrote", paths)
  return 0


if __name__ == "__main__":
  sys.exit(main())
