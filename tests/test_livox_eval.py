"""Livox AP by centre distance vs the devkit's accumulate / calc_ap (an independent reference)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("nuscenes")

from nuscenes.eval.common.data_classes import EvalBoxes  # noqa: E402
from nuscenes.eval.common.utils import center_distance  # noqa: E402
from nuscenes.eval.detection import algo as dk  # noqa: E402
from nuscenes.eval.detection.data_classes import DetectionBox  # noqa: E402

from mambakd_jax.eval import livox  # noqa: E402

CLASSES = ("Pedestrian", "Car", "Motorcyclist")
DK_NAME = ("pedestrian", "car", "motorcycle")  # stand-ins for the devkit's class check


def _scene(rng, n_samples=6):
  gb, gl, pb, ps, pl = [], [], [], [], []
  for _ in range(n_samples):
    m = int(rng.integers(0, 12))
    g = np.c_[rng.uniform(-30, 30, (m, 2)), rng.normal(0, 1, m), rng.uniform(0.5, 4, (m, 3)),
              rng.uniform(-3, 3, m)]
    lab = rng.integers(0, 3, m)
    keep = rng.uniform(size=m) > 0.25
    p = g[keep].copy()
    p[:, :2] += rng.normal(0, rng.choice([0.3, 1.0, 2.5]), (len(p), 2))
    plab = lab[keep].copy()
    flip = rng.uniform(size=len(p)) < 0.1
    plab[flip] = rng.integers(0, 3, flip.sum())
    nf = int(rng.integers(0, 4))
    p = np.r_[p, np.c_[rng.uniform(-30, 30, (nf, 2)), np.zeros(nf), np.ones((nf, 3)), np.zeros(nf)]]
    plab = np.r_[plab, rng.integers(0, 3, nf)]
    gb.append(g), gl.append(lab), pb.append(p), pl.append(plab)
    ps.append(np.round(rng.uniform(size=len(p)), 1))  # score ties
  return gb, gl, pb, ps, pl


def _devkit_ap(gb, gl, pb, ps, pl, cls, th, min_recall, min_precision):
  def eb(boxes, labels, scores):
    out = EvalBoxes()
    for i, (b, l) in enumerate(zip(boxes, labels)):
      out.add_boxes(str(i), [DetectionBox(
          sample_token=str(i), translation=tuple(x[:3]), size=(1.0, 1.0, 1.0),
          rotation=(1.0, 0.0, 0.0, 0.0), detection_name=DK_NAME[y],
          detection_score=float(scores[i][j]) if scores is not None else -1.0)
          for j, (x, y) in enumerate(zip(b, l))])
    return out
  md = dk.accumulate(eb(gb, gl, None), eb(pb, pl, ps), DK_NAME[cls], center_distance, th)
  return dk.calc_ap(md, min_recall, min_precision)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("th,mr,mp", [(2.0, 0.1, 0.1), (1.0, 0.0, 0.0)])
def test_ap_matches_devkit(seed, th, mr, mp):
  rng = np.random.default_rng(seed)
  gb, gl, pb, ps, pl = _scene(rng)
  r = livox.evaluate_livox(gb, gl, pb, ps, pl, CLASSES, dist_th=th, min_recall=mr, min_precision=mp)
  for c, name in enumerate(CLASSES):
    assert r["ap"][name] == pytest.approx(_devkit_ap(gb, gl, pb, ps, pl, c, th, mr, mp), abs=1e-12)
  assert r["mAP"] == pytest.approx(np.mean(list(r["ap"].values())))
  assert r["num_gt"]["Car"] == sum(int((l == 1).sum()) for l in gl)


def test_perfect_and_padded():
  boxes = np.zeros((2, 4, 9))
  boxes[0, :2, :7] = [[1, 2, 0, 4, 2, 1.5, 0.1], [10, -3, 0, 1, 1, 1.8, 0]]
  boxes[1, :1, :7] = [[-5, 5, 0, 2, 1, 1.6, 0]]
  labels = np.array([[1, 0, -1, -1], [2, -1, -1, -1]])
  mask = labels >= 0
  gb, gl = livox.from_padded(boxes, labels, mask)
  pb, pl, ps = livox.from_padded(boxes, labels, mask, np.full((2, 4), 0.5))
  r = livox.evaluate_livox(gb, gl, pb, ps, pl, CLASSES)
  assert r["ap"] == pytest.approx({"Pedestrian": 1.0, "Car": 1.0, "Motorcyclist": 1.0})
  # Shift the car by 2.5 m: beyond the 2 m threshold -> AP 0; inside 3 m -> AP 1.
  pb[0] = pb[0].copy()
  pb[0][0, 0] += 2.5
  assert livox.evaluate_livox(gb, gl, pb, ps, pl, CLASSES)["ap"]["Car"] == 0.0
  assert livox.evaluate_livox(gb, gl, pb, ps, pl, CLASSES, dist_th=3.0)["ap"]["Car"] == pytest.approx(1.0)
  with pytest.raises(ValueError, match="labels"):
    livox.evaluate_livox(gb, [np.array([5, 0]), gl[1]], pb, ps, pl, CLASSES)
  with pytest.raises(ValueError, match="GT samples"):
    livox.evaluate_livox(gb[:1], gl[:1], pb, ps, pl, CLASSES)


def test_records_interface():
  rng = np.random.default_rng(9)
  gb, gl, pb, ps, pl = _scene(rng, 3)
  recs = [{"gt_boxes": np.c_[b, np.zeros((len(b), 2))],
           "gt_names": [CLASSES[i] for i in l] + []} for b, l in zip(gb, gl)]
  recs[0]["gt_boxes"] = np.r_[recs[0]["gt_boxes"], np.ones((1, 9))]
  recs[0]["gt_names"] = recs[0]["gt_names"] + ["Tree"]  # ignored class
  preds = [{"boxes": b, "scores": s, "labels": l} for b, s, l in zip(pb, ps, pl)]
  a = livox.evaluate_livox_records(recs, preds, CLASSES)
  b = livox.evaluate_livox(gb, gl, pb, ps, pl, CLASSES)
  assert a["ap"] == b["ap"] and a["num_gt"] == b["num_gt"]


def test_table_format():
  rows = {"CenterPoint": {"latency_ms": 142, "ap": {"Car": .9255, "Pedestrian": .366,
                                                   "Motorcyclist": .3214}, "mAP": .5376},
          "Student-h (Ours)": {"latency_ms": 350, "ap": {"Car": .9948, "Pedestrian": .4703,
                                                        "Motorcyclist": .6112}, "mAP": .6921}}
  t = livox.livox_table(rows).splitlines()
  assert t[0] == ("| Method | Latency (ms) | Car (%) | Pedestrian (%) | Motorcyclist (%) | "
                  "mAP (%) |")
  assert t[2] == "| CenterPoint | **142** | 92.55 | 36.60 | 32.14 | 53.76 |"
  assert t[3] == "| Student-h (Ours) | 350 | **99.48** | **47.03** | **61.12** | **69.21** |"
