"""Livox AP by centre distance vs two independent references: the devkit's accumulate / calc_ap and
a plain greedy-matching loop written here."""

from __future__ import annotations

import numpy as np
import pytest

from mambakd_jax.eval import livox

try:
  from nuscenes.eval.common.data_classes import EvalBoxes
  from nuscenes.eval.common.utils import center_distance
  from nuscenes.eval.detection import algo as dk
  from nuscenes.eval.detection.data_classes import DetectionBox
  HAVE_DEVKIT = True
except ImportError:  # the naive reference below still runs
  HAVE_DEVKIT = False
needs_devkit = pytest.mark.skipif(not HAVE_DEVKIT, reason="nuscenes-devkit not installed")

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


@needs_devkit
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


def _naive_ap(gb, gl, pb, ps, pl, cls, th, min_recall, min_precision):
  """Greedy matching by descending score, each GT used once, a match when the BEV centre distance
  is < th; precision sampled at 101 recall points (0 beyond the last recall), the points up to
  min_recall dropped, min_precision subtracted and renormalised (nuScenes calc_ap)."""
  preds = [(ps[i][j], i, j) for i in range(len(pb)) for j in range(len(pb[i])) if pl[i][j] == cls]
  preds.sort(key=lambda p: -p[0])
  npos = sum(int(np.sum(np.asarray(l) == cls)) for l in gl)
  if npos == 0 or not preds:
    return 0.0
  taken = set()
  tp, fp = [], []
  for _, i, j in preds:
    best, best_d = None, np.inf
    for k in range(len(gb[i])):
      if gl[i][k] != cls or (i, k) in taken:
        continue
      d = float(np.hypot(gb[i][k][0] - pb[i][j][0], gb[i][k][1] - pb[i][j][1]))
      if d < best_d:
        best, best_d = k, d
    if best is not None and best_d < th:
      taken.add((i, best))
      tp.append(1), fp.append(0)
    else:
      tp.append(0), fp.append(1)
  ctp, cfp = np.cumsum(tp), np.cumsum(fp)
  prec, rec = ctp / (ctp + cfp), ctp / npos
  samples = []
  for r in np.linspace(0, 1, 101):
    if r > rec[-1]:
      samples.append(0.0)
    else:
      samples.append(float(np.interp(r, rec, prec)))
  kept = [max(p - min_precision, 0.0) for p in samples[int(round(100 * min_recall)) + 1:]]
  return float(np.mean(kept)) / (1.0 - min_precision)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("th,mr,mp", [(2.0, 0.1, 0.1), (2.0, 0.0, 0.0), (0.5, 0.1, 0.1)])
def test_ap_matches_naive_loop(seed, th, mr, mp):
  rng = np.random.default_rng(100 + seed)
  gb, gl, pb, ps, pl = _scene(rng, 8)
  ps = [rng.permutation(len(s)) / max(1, len(s)) + rng.uniform(0, 1e-3, len(s)) + i
        for i, s in enumerate(ps)]   # distinct scores (tie order is the devkit's convention)
  r = livox.evaluate_livox(gb, gl, pb, ps, pl, CLASSES, dist_th=th, min_recall=mr, min_precision=mp)
  for c, name in enumerate(CLASSES):
    assert r["ap"][name] == pytest.approx(_naive_ap(gb, gl, pb, ps, pl, c, th, mr, mp), abs=1e-9), name
  assert r["mAP"] == pytest.approx(np.mean([r["ap"][n] for n in CLASSES]))


def test_two_metre_threshold_by_hand():
  """One car GT at the origin; predictions at 1.9 m (score 0.9) and 0.1 m (0.5): the greedy loop
  matches the higher score first (1.9 m < 2 m), so the closer one is a false positive."""
  gb, gl = [np.array([[0, 0, 0, 4, 2, 1.5, 0]])], [np.array([1])]
  pb = [np.array([[1.9, 0, 0, 4, 2, 1.5, 0], [0.1, 0, 0, 4, 2, 1.5, 0]])]
  r = livox.evaluate_livox(gb, gl, pb, [np.array([0.9, 0.5])], [np.array([1, 1])], CLASSES,
                           min_recall=0.0, min_precision=0.0)
  # P/R points (1, 1) and (1, 1/2): precision 1 at the recall points 0.01 .. 0.99 and, at recall
  # 1, that of the last prediction there (1/2, numpy interpolation as in the devkit).
  assert r["ap"]["Car"] == pytest.approx((99 + 0.5) / 100)
  pb2 = [np.array([[2.0, 0, 0, 4, 2, 1.5, 0], [0.1, 0, 0, 4, 2, 1.5, 0]])]   # 2.0 m: not < 2 m
  r2 = livox.evaluate_livox(gb, gl, pb2, [np.array([0.9, 0.5])], [np.array([1, 1])], CLASSES,
                            min_recall=0.0, min_precision=0.0)
  # P/R points (recall 0, precision 0) and (1, 1/2): precision r / 2 at recall r, averaged over
  # the 100 recall points 0.01 .. 1.
  assert r2["ap"]["Car"] == pytest.approx(np.mean(np.arange(1, 101) / 100 / 2))
  assert r2["ap"]["Pedestrian"] == 0.0 and r2["num_gt"]["Pedestrian"] == 0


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


def _naive_f1_at(gb, gl, pb, ps, pl, cls, th, thresh):
  """F1 of the detections of `cls` scoring >= thresh: greedy matching by descending score, each GT once."""
  preds = sorted([(ps[i][j], i, j) for i in range(len(pb)) for j in range(len(pb[i]))
                  if pl[i][j] == cls and ps[i][j] >= thresh], key=lambda p: -p[0])
  npos = sum(int(np.sum(np.asarray(l) == cls)) for l in gl)
  taken, tp = set(), 0
  for _, i, j in preds:
    cand = [(float(np.hypot(*(gb[i][k][:2] - pb[i][j][:2]))), k) for k in range(len(gb[i]))
            if gl[i][k] == cls and (i, k) not in taken]
    d, k = min(cand, default=(np.inf, None))
    if d < th:
      taken.add((i, k))
      tp += 1
  return 2 * tp / (len(preds) + npos) if len(preds) + npos else 0.0


@pytest.mark.parametrize("seed", range(5))
def test_operating_point_is_near_the_best_f1_threshold(seed):
  """The best-F1 threshold keeps detections whose F1, recomputed by a naive loop, is the best F1 over
  every possible threshold."""
  rng = np.random.default_rng(300 + seed)
  gb, gl, pb, ps, pl = _scene(rng, 12)
  ps = [rng.permutation(len(s)) / max(1, len(s)) + rng.uniform(0, 1e-3, len(s)) for s in ps]
  r = livox.evaluate_livox(gb, gl, pb, ps, pl, CLASSES, dist_th=2.0)
  for c, name in enumerate(CLASSES):
    op = r["operating_points"][name]
    scores = sorted({float(s[j]) for i, s in enumerate(ps) for j in range(len(s)) if pl[i][j] == c})
    best = max([_naive_f1_at(gb, gl, pb, ps, pl, c, 2.0, t) for t in scores] + [0.0])
    got = _naive_f1_at(gb, gl, pb, ps, pl, c, 2.0, op["score"]) if op["f1"] > 0 else 0.0
    assert got == pytest.approx(best, abs=1e-12), name
    assert op["f1"] == pytest.approx(best, abs=1e-12), name
    assert 0.0 <= op["precision"] <= 1.0 and 0.0 <= op["recall"] <= 1.0


def test_operating_point_separates_true_from_false_detections():
  """True detections score 0.6-0.9, false ones 0.1-0.5: the threshold keeps exactly the true ones."""
  gb = [np.array([[0, 0, 0, 1, 1, 1, 0], [10, 0, 0, 1, 1, 1, 0], [0, 10, 0, 1, 1, 1, 0]], float)]
  gl = [np.zeros(3, np.int64)]
  pb = [np.r_[gb[0] + [0.3, 0, 0, 0, 0, 0, 0], [[20, 20, 0, 1, 1, 1, 0], [-20, 5, 0, 1, 1, 1, 0]]]]
  ps = [np.array([0.9, 0.75, 0.6, 0.5, 0.1])]
  pl = [np.zeros(5, np.int64)]
  op = livox.evaluate_livox(gb, gl, pb, ps, pl, ("Pedestrian",))["operating_points"]["Pedestrian"]
  assert op == pytest.approx({"score": 0.6, "precision": 1.0, "recall": 1.0, "f1": 1.0})
  none = livox.evaluate_livox(gb, gl, [np.zeros((0, 7))], [np.zeros(0)], [np.zeros(0, np.int64)], ("Pedestrian",))
  assert none["operating_points"]["Pedestrian"] == {"score": 1.0, "precision": 0.0, "recall": 0.0, "f1": 0.0}
