"""Benchmark: our numpy nuScenes metrics vs nuscenes-devkit on the same in-memory input.

    python benchmarks/eval.py [--samples 500] [--boxes 300] [--out /tmp/bench_eval.txt]

Both sides get identical boxes (GT and perturbed predictions, `--boxes` of each per sample).
The devkit side runs DetectionEval.evaluate's body (accumulate / calc_ap / calc_tp for every
class and threshold, then DetectionMetrics) on EvalBoxes, since DetectionEval itself needs a
dataroot; ours runs `evaluate_boxes(..., apply_filter=False)`. Filtering is skipped on both
sides (it needs the database); it is compared against the devkit in tests/test_nuscenes_metrics.py.
The script asserts that every metric agrees to 1e-6 and prints both times and their ratio.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mambakd_jax.eval import nuscenes_metrics as nm  # noqa: E402
from mambakd_jax.bench import host  # noqa: E402


def make_input(num_samples: int, boxes: int, seed: int = 0):
  """GT and perturbed predictions (misses, FPs, ties, wrong classes) as BOX_DTYPE arrays."""
  rng = np.random.default_rng(seed)
  n = num_samples * boxes
  samp = np.repeat(np.arange(num_samples), boxes)
  label = rng.integers(0, 10, n)
  xy = rng.uniform(-50, 50, (n, 2))
  gt = nm.make_boxes(samp, np.c_[xy, rng.uniform(-1, 1, n)], rng.uniform(0.4, 5, (n, 3)), label,
                     yaw=rng.uniform(-np.pi, np.pi, n), velocity=rng.normal(0, 3, (n, 2)),
                     attribute=rng.integers(-1, 8, n), num_pts=rng.integers(1, 100, n))
  keep = rng.uniform(size=n) > 0.2
  sigma = rng.choice([0.1, 0.5, 1.5, 3.0], n)
  pxy = np.where(keep[:, None], xy + rng.normal(0, 1, (n, 2)) * sigma[:, None],
                 rng.uniform(-50, 50, (n, 2)))            # misses become false positives
  plabel = np.where(rng.uniform(size=n) < 0.05, rng.integers(0, 10, n), label)
  pred = nm.make_boxes(samp, np.c_[pxy, gt["translation"][:, 2]],
                       gt["size"] * rng.uniform(0.8, 1.25, (n, 3)), plabel,
                       yaw=nm.quaternion_yaw(gt["rotation"]) + rng.normal(0, 0.3, n),
                       velocity=gt["velocity"] + rng.normal(0, 0.7, (n, 2)),
                       attribute=rng.integers(-1, 8, n), score=np.round(rng.uniform(size=n), 3))
  return gt, pred


def devkit_eval(gt: np.ndarray, pred: np.ndarray, num_samples: int):
  """The devkit's evaluation on EvalBoxes built from the arrays (construction not timed)."""
  from nuscenes.eval.common.config import config_factory
  from nuscenes.eval.common.data_classes import EvalBoxes
  from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
  from nuscenes.eval.detection.constants import TP_METRICS
  from nuscenes.eval.detection.data_classes import DetectionBox, DetectionMetrics

  tokens = [f"sample{i}" for i in range(num_samples)]

  def to_eb(arr):
    eb = EvalBoxes()
    for t in tokens:
      eb.add_boxes(t, [])
    for b in arr:
      eb.add_boxes(tokens[b["sample"]], [DetectionBox(
          sample_token=tokens[b["sample"]], translation=tuple(b["translation"].tolist()),
          size=tuple(b["size"].tolist()), rotation=tuple(b["rotation"].tolist()),
          velocity=tuple(b["velocity"].tolist()), num_pts=int(b["num_pts"]),
          detection_name=nm.DETECTION_NAMES[b["label"]], detection_score=float(b["score"]),
          attribute_name=nm.ATTRIBUTE_NAMES[b["attribute"]] if b["attribute"] >= 0 else "")])
    return eb

  g_eb, p_eb = to_eb(gt), to_eb(pred)
  cfg = config_factory("detection_cvpr_2019")
  t0, c0 = time.perf_counter(), time.process_time()
  metrics = DetectionMetrics(cfg)
  mdl = {}
  for c in cfg.class_names:
    for th in cfg.dist_ths:
      mdl[(c, th)] = accumulate(g_eb, p_eb, c, cfg.dist_fcn_callable, th)
      metrics.add_label_ap(c, th, calc_ap(mdl[(c, th)], cfg.min_recall, cfg.min_precision))
    for m in TP_METRICS:
      if (c == "traffic_cone" and m in ("attr_err", "vel_err", "orient_err")) or (
          c == "barrier" and m in ("attr_err", "vel_err")):
        tp = np.nan
      else:
        tp = calc_tp(mdl[(c, cfg.dist_th_tp)], cfg.min_recall, m)
      metrics.add_label_tp(c, m, tp)
  out = metrics.serialize()
  return out, time.perf_counter() - t0, time.process_time() - c0


def max_abs_diff(ours, theirs) -> float:
  diffs = [abs(ours["mean_ap"] - theirs["mean_ap"]), abs(ours["nd_score"] - theirs["nd_score"])]
  for c, d in theirs["label_aps"].items():
    diffs += [abs(ours["label_aps"][c][th] - v) for th, v in d.items()]
  for c, d in theirs["label_tp_errors"].items():
    for m, v in d.items():
      o = ours["label_tp_errors"][c][m]
      if math.isnan(v) != math.isnan(o):
        return float("inf")
      if not math.isnan(v):
        diffs.append(abs(o - v))
  return max(diffs)


def main() -> None:
  p = argparse.ArgumentParser()
  p.add_argument("--samples", type=int, default=250)
  p.add_argument("--boxes", type=int, default=300)
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--out", default="/tmp/bench_eval.txt")
  a = p.parse_args()
  gt, pred = make_input(a.samples, a.boxes)
  ours_t, ours_c = [], []
  for _ in range(a.repeats):
    t0, c0 = time.perf_counter(), time.process_time()
    ours = nm.evaluate_boxes(gt, pred, apply_filter=False)
    ours_t.append(time.perf_counter() - t0)
    ours_c.append(time.process_time() - c0)
  theirs, dk_t, dk_c = devkit_eval(gt, pred, a.samples)
  diff = max_abs_diff(ours, theirs)
  ours_best, ours_cpu = min(ours_t), min(ours_c)
  lines = [
      f"nuScenes detection metrics: {a.samples} samples x {a.boxes} GT + {a.boxes} predictions",
      f"machine: {host.describe()}, "
      f"Python {platform.python_version()}, numpy {np.__version__}",
      "",
      f"| {'implementation':<32} | {'wall (s)':>9} | {'CPU (s)':>9} | {'speed-up wall':>13} | "
      f"{'speed-up CPU':>12} |",
      f"|{'-' * 34}|{'-' * 11}|{'-' * 11}|{'-' * 15}|{'-' * 14}|",
      f"| {'nuscenes-devkit 1.2.0':<32} | {dk_t:9.3f} | {dk_c:9.3f} | {1.0:13.1f} | {1.0:12.1f} |",
      f"| {'mambakd_jax (numpy, best of ' + str(a.repeats) + ')':<32} | {ours_best:9.3f} | "
      f"{ours_cpu:9.3f} | {dk_t / ours_best:13.1f} | {dk_c / ours_cpu:12.1f} |",
      "(CPU = process time; it is the steadier number on a shared machine)",
      "",
      f"mAP  ours {ours['mean_ap']:.6f}  devkit {theirs['mean_ap']:.6f}",
      f"NDS  ours {ours['nd_score']:.6f}  devkit {theirs['nd_score']:.6f}",
      f"max |difference| over every AP / TP error / mAP / NDS: {diff:.3g}",
  ]
  text = "\n".join(lines)
  print(text)
  with open(a.out, "w") as f:
    f.write(text + "\n")
  assert diff <= 1e-6, f"metrics differ from the devkit by {diff}"


if __name__ == "__main__":
  main()
