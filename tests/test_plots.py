"""Pictures: valid PNGs whose pixels show GT (red) and predictions (blue) where the boxes are."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib import image as mpimg

from mambakd_jax.eval import plots


def _frac(img, rgb, tol=0.12):
  return float(np.mean(np.all(np.abs(img[..., :3] - np.asarray(rgb)) < tol, axis=-1)))


def _hex(c):
  return [int(c[i:i + 2], 16) / 255 for i in (1, 3, 5)]


def test_box_corners_against_rotation():
  b = np.array([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, np.pi / 2]])
  c = plots.box_corners_bev(b)[0]
  # Heading +y: the front edge (first two corners) is at y = 2 + dx / 2.
  np.testing.assert_allclose(c[:2, 1], [4.0, 4.0], atol=1e-12)
  np.testing.assert_allclose(sorted(c[:, 0]), [0.0, 0.0, 2.0, 2.0], atol=1e-12)


def test_bev_plot_colours(tmp_path):
  rng = np.random.default_rng(0)
  pts = np.c_[rng.uniform(-20, 20, (3000, 2)), rng.uniform(-2, 1, 3000)]
  gt = np.array([[-10.0, -10.0, 0, 6, 3, 1.6, 0.3, 0, 0]])
  pred = np.array([[10.0, 10.0, 0, 6, 3, 1.6, -0.5, 0, 0], [0.0, 0.0, 0, 4, 2, 1.6, 0, 0, 0]])
  p = plots.bev_plot(pts, gt, pred, str(tmp_path / "bev.png"), pred_scores=np.array([0.9, 0.05]),
                     score_thresh=0.3, pred_labels=np.array([0, 0]), class_names=["car"],
                     extent=(-20, 20, -20, 20))
  img = mpimg.imread(p)
  h, w = img.shape[:2]
  assert h > 300 and w > 300
  red, blue = _hex(plots.GT_COLOR), _hex(plots.PRED_COLOR)
  assert _frac(img, red) > 1e-4 and _frac(img, blue) > 1e-4
  # GT is lower-left, the kept prediction upper-right; the low-score one is hidden.
  ys, xs = np.nonzero(np.all(np.abs(img[..., :3] - red) < 0.12, -1))
  yb, xb = np.nonzero(np.all(np.abs(img[..., :3] - blue) < 0.12, -1))
  core = lambda a, b: (np.median(a), np.median(b))
  ry, rx = core(ys, xs)
  by, bx = core(yb, xb)
  assert rx < bx and ry > by  # image rows grow downwards
  with pytest.raises(ValueError):
    plots.bev_plot(np.zeros(3), None, None, str(tmp_path / "x.png"))


def test_other_plots(tmp_path):
  t = {"name": "teacher", "latency_ms": 199, "mAP": 60.68}
  s = [{"name": "student-d", "latency_ms": 108, "mAP": 58.54},
       {"name": "student-h", "latency_ms": 71, "mAP": 54.56},
       {"name": "student-a", "latency_ms": 158, "mAP": 56.70}]
  for p in (plots.cpr_tradeoff_plot(t, s, str(tmp_path / "cpr.png"), device="CPU"),
            plots.per_class_ap_bars({"ours": {"Car": .99, "Pedestrian": .47, "Motorcyclist": .61},
                                     "DSVT": {"Car": .92, "Pedestrian": .36, "Motorcyclist": .45}},
                                    str(tmp_path / "ap.png")),
            plots.validation_curve({"student-h": [(e, 0.7 * (1 - np.exp(-e / 8))) for e in
                                                  range(1, 37)],
                                    "DSVT": [(e, 0.58 * e / 36) for e in range(1, 37)]},
                                   str(tmp_path / "curve.png"))):
    img = mpimg.imread(p)
    assert img.shape[0] > 200 and img[..., :3].std() > 0.05
  with pytest.raises(ValueError):
    plots.validation_curve({}, str(tmp_path / "c.png"))


def test_plot_validation_curve_adapter(tmp_path):
  hist = [{"epoch": e, "mAP": 0.1 * e, "NDS": 0.12 * e} for e in range(1, 6)]
  p = plots.plot_validation_curve(hist, str(tmp_path / "v.png"), title="val")
  assert mpimg.imread(p).shape[0] > 200
  plots.plot_validation_curve({"a": hist, "b": hist[:3]}, str(tmp_path / "v2.png"))
  with pytest.raises(ValueError, match="no"):
    plots.plot_validation_curve([{"epoch": 1}], str(tmp_path / "v3.png"))
