"""Host-side numpy reimplementation of the nuScenes detection evaluation (`DetectionEval`).

The algorithm follows nuscenes-devkit 1.2.0 with the `detection_cvpr_2019` config (nutonomy/nuscenes-devkit
`python-sdk/nuscenes/eval/detection/` `evaluate.py`, `algo.py`, `data_classes.py`): range / zero-point / bike-rack filtering, greedy centre-distance
matching per class and threshold, 101-point plain linear interpolation of precision, AP with
min_recall / min_precision clipping, TP errors at 2 m with the class exceptions, and NDS.

Boxes are flat numpy record arrays of `BOX_DTYPE` (one row per box, `sample` = index into a list of
sample tokens). Row order matters exactly where it matters to the devkit: ties of scores are broken
by the *later* row first, ties of distances by the *earlier* GT row of the sample.

The hot path is vectorised: greedy matching is resolved in rounds over all predictions at once
(see `greedy_match`), there are no per-box Python loops; only classes and thresholds are looped.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

DETECTION_NAMES = ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian",
                   "motorcycle", "bicycle", "traffic_cone", "barrier")
ATTRIBUTE_NAMES = ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing",
                   "cycle.with_rider", "cycle.without_rider", "vehicle.moving", "vehicle.parked",
                   "vehicle.stopped")
TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
NELEM = 101

# nuScenes category -> detection class (devkit `category_to_detection_name`).
CATEGORY_TO_DETECTION = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
BIKE_RACK_CATEGORY = "static_object.bicycle_rack"

BOX_DTYPE = np.dtype([
    ("sample", np.int64),             # index into the sample-token list
    ("translation", np.float64, 3),   # box centre, global frame (m)
    ("size", np.float64, 3),          # (w, l, h) (m)
    ("rotation", np.float64, 4),      # quaternion (w, x, y, z)
    ("velocity", np.float64, 2),      # (vx, vy) m/s, may be NaN
    ("label", np.int64),              # index into config.class_names
    ("attribute", np.int64),          # index into ATTRIBUTE_NAMES, -1 = '' (none)
    ("score", np.float64),            # detection score (-1 for GT)
    ("ego_dist", np.float64),         # xy distance to the ego pose of the sample (m)
    ("num_pts", np.int64),            # lidar + radar points (GT), -1 for predictions
])


@dataclasses.dataclass(frozen=True)
class DetectionConfig:
  """Evaluation settings (`detection_cvpr_2019` by default); `class_range` is per class name."""

  class_names: Tuple[str, ...] = DETECTION_NAMES
  class_range: Tuple[float, ...] = (50, 50, 50, 50, 50, 40, 40, 40, 30, 30)
  dist_ths: Tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
  dist_th_tp: float = 2.0
  min_recall: float = 0.1
  min_precision: float = 0.1
  max_boxes_per_sample: int = 500
  mean_ap_weight: int = 5
  # (class, metric) pairs whose TP error is not defined (NaN), as in `DetectionEval.evaluate`.
  tp_skip: Tuple[Tuple[str, str], ...] = (
      ("traffic_cone", "attr_err"), ("traffic_cone", "vel_err"), ("traffic_cone", "orient_err"),
      ("barrier", "attr_err"), ("barrier", "vel_err"))
  # Classes whose orientation is only defined up to pi.
  half_period_classes: Tuple[str, ...] = ("barrier",)
  # Classes removed when their centre lies in a bicycle rack.
  bike_rack_classes: Tuple[str, ...] = ("bicycle", "motorcycle")

  def __post_init__(self):
    if len(self.class_range) != len(self.class_names):
      raise ValueError(f"class_range has {len(self.class_range)} entries for "
                       f"{len(self.class_names)} classes")
    if self.dist_th_tp not in self.dist_ths:
      raise ValueError(f"dist_th_tp={self.dist_th_tp} must be one of dist_ths={self.dist_ths}")
    if not (0 <= self.min_precision < 1 and 0 <= self.min_recall <= 1):
      raise ValueError("min_precision must be in [0, 1) and min_recall in [0, 1]")

  def range_of(self) -> np.ndarray:
    """(K,) float64 class ranges indexed by label."""
    return np.asarray(self.class_range, np.float64)

  def serialize(self) -> Dict[str, Any]:
    """The devkit's `DetectionConfig.serialize()` layout."""
    return {
        "class_range": {n: r for n, r in zip(self.class_names, self.class_range)},
        "dist_fcn": "center_distance",
        "dist_ths": list(self.dist_ths),
        "dist_th_tp": self.dist_th_tp,
        "min_recall": self.min_recall,
        "min_precision": self.min_precision,
        "max_boxes_per_sample": self.max_boxes_per_sample,
        "mean_ap_weight": self.mean_ap_weight,
    }

  @classmethod
  def from_dict(cls, content: Mapping[str, Any]) -> "DetectionConfig":
    """Reads a devkit-format config dict (e.g. detection_cvpr_2019.json)."""
    if content.get("dist_fcn", "center_distance") != "center_distance":
      raise ValueError(f"unsupported dist_fcn {content['dist_fcn']!r}; only center_distance")
    cr = dict(content["class_range"])
    return cls(class_names=tuple(cr.keys()), class_range=tuple(cr.values()),
               dist_ths=tuple(content["dist_ths"]), dist_th_tp=content["dist_th_tp"],
               min_recall=content["min_recall"], min_precision=content["min_precision"],
               max_boxes_per_sample=content["max_boxes_per_sample"],
               mean_ap_weight=content["mean_ap_weight"])


# --------------------------------------------------------------------------------------------
# Geometry helpers.
# --------------------------------------------------------------------------------------------


def yaw_to_quaternion(yaw: np.ndarray) -> np.ndarray:
  """(N,) yaw about +z -> (N, 4) quaternions (w, x, y, z)."""
  yaw = np.asarray(yaw, np.float64)
  q = np.zeros(yaw.shape + (4,), np.float64)
  q[..., 0] = np.cos(yaw / 2)
  q[..., 3] = np.sin(yaw / 2)
  return q


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
  """(N, 4) quaternions (w, x, y, z), normalised first -> (N, 3, 3) rotation matrices."""
  q = np.asarray(q, np.float64)
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  r = np.empty(q.shape[:-1] + (3, 3), np.float64)
  r[..., 0, 0] = w * w + x * x - y * y - z * z
  r[..., 0, 1] = 2 * (x * y - w * z)
  r[..., 0, 2] = 2 * (x * z + w * y)
  r[..., 1, 0] = 2 * (x * y + w * z)
  r[..., 1, 1] = w * w - x * x + y * y - z * z
  r[..., 1, 2] = 2 * (y * z - w * x)
  r[..., 2, 0] = 2 * (x * z - w * y)
  r[..., 2, 1] = 2 * (y * z + w * x)
  r[..., 2, 2] = w * w - x * x - y * y + z * z
  return r


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
  """(N, 4) quaternions -> (N,) yaw = atan2 of the rotated x axis (devkit `quaternion_yaw`)."""
  q = np.asarray(q, np.float64)
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  return np.arctan2(2 * (x * y + w * z), w * w + x * x - y * y - z * z)


def angle_diff(x: np.ndarray, y: np.ndarray, period: np.ndarray) -> np.ndarray:
  """Signed smallest difference x - y with the given period, shifted into (-pi, pi]."""
  diff = np.mod(x - y + period / 2, period) - period / 2
  return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def centres_in_boxes(points: np.ndarray, centre: np.ndarray, size_wlh: np.ndarray,
                     rotation: np.ndarray) -> np.ndarray:
  """Row-wise test of point i in box i, boundary included (devkit `points_in_box` geometry).

  points (N, 3), centre (N, 3), size_wlh (N, 3), rotation (N, 4) -> (N,) bool.
  """
  rot = quaternion_to_matrix(rotation)
  w, l, h = size_wlh[:, 0] / 2, size_wlh[:, 1] / 2, size_wlh[:, 2] / 2

  def corner(sx, sy, sz):
    local = np.stack([sx * l, sy * w, sz * h], axis=-1)
    return np.einsum("nij,nj->ni", rot, local) + centre

  p1 = corner(1, 1, 1)
  axes = [corner(-1, 1, 1) - p1, corner(1, -1, 1) - p1, corner(1, 1, -1) - p1]
  v = points - p1
  inside = np.ones(len(points), bool)
  for a in axes:
    av = np.sum(a * v, axis=-1)
    inside &= (av >= 0) & (av <= np.sum(a * a, axis=-1))
  return inside


# --------------------------------------------------------------------------------------------
# Box arrays.
# --------------------------------------------------------------------------------------------


def make_boxes(sample: np.ndarray, translation: np.ndarray, size: np.ndarray, label: np.ndarray,
               *, rotation: Optional[np.ndarray] = None, yaw: Optional[np.ndarray] = None,
               velocity: Optional[np.ndarray] = None, attribute: Optional[np.ndarray] = None,
               score: Optional[np.ndarray] = None, ego_dist: Optional[np.ndarray] = None,
               num_pts: Optional[np.ndarray] = None) -> np.ndarray:
  """Builds a `BOX_DTYPE` array of N boxes; give either `rotation` (N, 4) or `yaw` (N,).

  size is (w, l, h). Defaults: velocity 0, attribute -1, score -1, ego_dist = |translation_xy|,
  num_pts -1.
  """
  sample = np.asarray(sample, np.int64).reshape(-1)
  n = len(sample)
  out = np.zeros(n, BOX_DTYPE)
  out["sample"] = sample
  out["translation"] = np.asarray(translation, np.float64).reshape(n, 3)
  out["size"] = np.asarray(size, np.float64).reshape(n, 3)
  if (rotation is None) == (yaw is None):
    raise ValueError("make_boxes needs exactly one of rotation (N, 4) or yaw (N,)")
  out["rotation"] = (yaw_to_quaternion(np.asarray(yaw).reshape(n)) if rotation is None
                     else np.asarray(rotation, np.float64).reshape(n, 4))
  out["velocity"] = 0.0 if velocity is None else np.asarray(velocity, np.float64).reshape(n, 2)
  out["label"] = np.asarray(label, np.int64).reshape(n)
  out["attribute"] = -1 if attribute is None else np.asarray(attribute, np.int64).reshape(n)
  out["score"] = -1.0 if score is None else np.asarray(score, np.float64).reshape(n)
  if ego_dist is None:
    t = out["translation"]
    out["ego_dist"] = np.sqrt(t[:, 0] ** 2 + t[:, 1] ** 2)
  else:
    out["ego_dist"] = np.asarray(ego_dist, np.float64).reshape(n)
  out["num_pts"] = -1 if num_pts is None else np.asarray(num_pts, np.int64).reshape(n)
  return out


def ego_distance(translation: np.ndarray, ego_translation: np.ndarray) -> np.ndarray:
  """(N, 3) box centres and (N, 3) ego positions -> (N,) xy distance (devkit `ego_dist`)."""
  d = np.asarray(translation, np.float64) - np.asarray(ego_translation, np.float64)
  return np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)


def filter_boxes(boxes: np.ndarray, cfg: DetectionConfig,
                 bike_racks: Optional[np.ndarray] = None) -> np.ndarray:
  """Devkit `filter_eval_boxes`: range (strict), num_pts != 0, not centred in a bike rack.

  boxes: BOX_DTYPE (N,); bike_racks: BOX_DTYPE (R,) rack annotations (sample, translation, size,
  rotation used). Returns the kept rows, order preserved.
  """
  _check_labels(boxes, cfg)
  keep = boxes["ego_dist"] < cfg.range_of()[boxes["label"]]
  keep &= boxes["num_pts"] != 0
  bike_labels = [cfg.class_names.index(c) for c in cfg.bike_rack_classes if c in cfg.class_names]
  if bike_racks is not None and len(bike_racks) and bike_labels:
    is_bike = np.isin(boxes["label"], bike_labels) & keep
    idx = np.nonzero(is_bike)[0]
    if len(idx):
      order = np.argsort(bike_racks["sample"], kind="stable")
      racks = bike_racks[order]
      lo = np.searchsorted(racks["sample"], boxes["sample"][idx], side="left")
      hi = np.searchsorted(racks["sample"], boxes["sample"][idx], side="right")
      counts = hi - lo
      box_rep = np.repeat(idx, counts)
      rack_idx = np.repeat(lo - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
      inside = centres_in_boxes(boxes["translation"][box_rep], racks["translation"][rack_idx],
                                racks["size"][rack_idx], racks["rotation"][rack_idx])
      in_rack = np.zeros(len(boxes), bool)
      in_rack[box_rep[inside]] = True
      keep &= ~in_rack
  return boxes[keep]


def _check_labels(boxes: np.ndarray, cfg: DetectionConfig) -> None:
  if boxes.dtype != BOX_DTYPE:
    raise ValueError(f"boxes must have dtype BOX_DTYPE, got {boxes.dtype}")
  lab = boxes["label"]
  if len(lab) and (lab.min() < 0 or lab.max() >= len(cfg.class_names)):
    raise ValueError(f"box labels must be in [0, {len(cfg.class_names)}), got "
                     f"[{lab.min()}, {lab.max()}]")


# --------------------------------------------------------------------------------------------
# Matching and accumulation.
# --------------------------------------------------------------------------------------------


def candidate_pairs(pred_sample: np.ndarray, pred_xy: np.ndarray, gt_sample: np.ndarray,
                    gt_xy: np.ndarray, max_dist: float
                    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
  """All same-sample (pred, GT) pairs with xy distance < max_dist, sorted by (pred, dist, GT).

  pred_sample (P,), pred_xy (P, 2), gt_sample (G,), gt_xy (G, 2) ->
  (pred row (E,), GT row (E,), distance (E,)).
  """
  empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
  p_n, g_n = len(pred_sample), len(gt_sample)
  if p_n == 0 or g_n == 0:
    return empty
  g_order = np.argsort(gt_sample, kind="stable")
  gs = gt_sample[g_order]
  lo = np.searchsorted(gs, pred_sample, side="left")
  counts = np.searchsorted(gs, pred_sample, side="right") - lo
  total = int(counts.sum())
  if total == 0:
    return empty
  pp = np.repeat(np.arange(p_n), counts)
  gg = g_order[np.repeat(lo - (np.cumsum(counts) - counts), counts) + np.arange(total)]
  dx = pred_xy[pp, 0] - gt_xy[gg, 0]
  dy = pred_xy[pp, 1] - gt_xy[gg, 1]
  dd = np.sqrt(dx * dx + dy * dy)
  close = dd < max_dist
  pp, gg, dd = pp[close], gg[close], dd[close]
  o = np.lexsort((gg, dd, pp))
  return pp[o], gg[o], dd[o]


def greedy_resolve(pp: np.ndarray, gg: np.ndarray, dd: np.ndarray, num_pred: int, num_gt: int,
                   dist_th: float) -> Tuple[np.ndarray, np.ndarray]:
  """Devkit greedy matching on candidate pairs sorted by (pred, dist, GT), vectorised.

  Predictions are rows in processing order (descending score). Each one in turn takes the
  nearest still-unmatched GT of its sample (ties: lowest GT row) and is a TP iff that distance is
  < dist_th. Only pairs closer than dist_th can ever match, so the sequential loop equals rounds
  in which a prediction is settled when it is the earliest unsettled prediction among all that
  still hold its proposed (nearest free) GT as a candidate: no earlier prediction can take that
  GT any more, and later matches only remove other options.

  Returns (match (P,) GT row or -1, distance to the match (P,) or inf).
  """
  match = np.full(num_pred, -1, np.int64)
  dist_out = np.full(num_pred, np.inf)
  keep = dd < dist_th
  pp, gg, dd = pp[keep], gg[keep], dd[keep]
  settled = np.zeros(num_pred, bool)
  gt_free = np.ones(num_gt, bool)
  earliest = np.empty(num_gt, np.int64)
  while len(pp):
    act = ~settled[pp] & gt_free[gg]
    pp, gg, dd = pp[act], gg[act], dd[act]   # dropped pairs can never become active again
    if not len(pp):
      break
    first = np.ones(len(pp), bool)
    first[1:] = pp[1:] != pp[:-1]
    prop_p, prop_g, prop_d = pp[first], gg[first], dd[first]
    earliest.fill(num_pred)
    np.minimum.at(earliest, gg, pp)
    win = earliest[prop_g] == prop_p
    wp, wg = prop_p[win], prop_g[win]
    match[wp] = wg
    dist_out[wp] = prop_d[win]
    settled[wp] = True
    gt_free[wg] = False
  return match, dist_out


def greedy_match(pred_sample: np.ndarray, pred_xy: np.ndarray, gt_sample: np.ndarray,
                 gt_xy: np.ndarray, dist_th: float) -> Tuple[np.ndarray, np.ndarray]:
  """Devkit greedy matching of predictions (in processing order) to GT; see `greedy_resolve`."""
  pp, gg, dd = candidate_pairs(pred_sample, pred_xy, gt_sample, gt_xy, dist_th)
  return greedy_resolve(pp, gg, dd, len(pred_sample), len(gt_sample), dist_th)


def _cummean(x: np.ndarray) -> np.ndarray:
  """NaN-aware cumulative mean; all-NaN -> ones (devkit `cummean`)."""
  nan = np.isnan(x)
  if nan.all():
    return np.ones(len(x))
  s = np.nancumsum(x.astype(float))
  c = np.cumsum(~nan)
  return np.divide(s, c, out=np.zeros_like(s), where=c != 0)


def no_predictions() -> Dict[str, np.ndarray]:
  """Metric data of a class without GT or without any match."""
  out = {"recall": np.linspace(0, 1, NELEM), "precision": np.zeros(NELEM),
         "confidence": np.zeros(NELEM)}
  for m in TP_METRICS:
    out[m] = np.ones(NELEM)
  return out


@dataclasses.dataclass
class _ClassData:
  """One class's boxes as plain columns (predictions in processing order) + candidate pairs."""
  n_gt: int
  gt: Dict[str, np.ndarray]
  pred: Dict[str, np.ndarray]
  pairs: Tuple[np.ndarray, np.ndarray, np.ndarray]


_COLS = ("sample", "translation", "size", "rotation", "velocity", "attribute", "score")


def _prepare_class(gt: np.ndarray, pred: np.ndarray, label: int, max_dist: float) -> _ClassData:
  gi = np.nonzero(gt["label"] == label)[0]
  pi = np.nonzero(pred["label"] == label)[0]
  # Descending score, ties: later row first (devkit sorts (score, index) tuples and reverses).
  pi = pi[np.lexsort((-pi, -pred["score"][pi]))]
  g = {c: gt[c][gi] for c in _COLS}
  p = {c: pred[c][pi] for c in _COLS}
  pairs = candidate_pairs(p["sample"], p["translation"][:, :2], g["sample"],
                          g["translation"][:, :2], max_dist)
  return _ClassData(len(gi), g, p, pairs)


def _accumulate_prepared(cd: _ClassData, dist_th: float, half_period: bool
                         ) -> Dict[str, np.ndarray]:
  if cd.n_gt == 0:
    return no_predictions()
  n = len(cd.pred["score"])
  match, dist = greedy_resolve(*cd.pairs, n, cd.n_gt, dist_th)
  is_tp = match >= 0
  if not is_tp.any():
    return no_predictions()
  tp = np.cumsum(is_tp).astype(float)
  fp = np.cumsum(~is_tp).astype(float)
  conf = cd.pred["score"]
  prec = tp / (fp + tp)
  rec = tp / float(cd.n_gt)
  rec_i = np.linspace(0, 1, NELEM)
  prec_i = np.interp(rec_i, rec, prec, right=0)
  conf_i = np.interp(rec_i, rec, conf, right=0)

  pm = {c: v[is_tp] for c, v in cd.pred.items()}
  gm = {c: v[match[is_tp]] for c, v in cd.gt.items()}
  errs = {"trans_err": dist[is_tp]}
  errs["vel_err"] = np.sqrt(np.sum((pm["velocity"] - gm["velocity"]) ** 2, axis=-1))
  inter = np.prod(np.minimum(gm["size"], pm["size"]), axis=-1)
  union = np.prod(gm["size"], axis=-1) + np.prod(pm["size"], axis=-1) - inter
  errs["scale_err"] = 1 - inter / union
  period = np.pi if half_period else 2 * np.pi
  errs["orient_err"] = np.abs(angle_diff(quaternion_yaw(gm["rotation"]),
                                         quaternion_yaw(pm["rotation"]), period))
  errs["attr_err"] = np.where(gm["attribute"] < 0, np.nan,
                              1.0 - (gm["attribute"] == pm["attribute"]).astype(float))
  match_conf = pm["score"]
  out = {"recall": rec_i, "precision": prec_i, "confidence": conf_i}
  for m in TP_METRICS:
    out[m] = np.interp(conf_i[::-1], match_conf[::-1], _cummean(errs[m])[::-1])[::-1]
  return out


NO_OPERATING_POINT = {"score": 1.0, "precision": 0.0, "recall": 0.0, "f1": 0.0}


def _operating_point_prepared(cd: _ClassData, dist_th: float) -> Dict[str, float]:
  n = len(cd.pred["score"])
  if cd.n_gt == 0 or n == 0:
    return dict(NO_OPERATING_POINT)
  match, _ = greedy_resolve(*cd.pairs, n, cd.n_gt, dist_th)
  tp = np.cumsum(match >= 0).astype(np.float64)
  kept = np.arange(1, n + 1, dtype=np.float64)
  score = np.asarray(cd.pred["score"], np.float64)
  cut = np.r_[score[:-1] > score[1:], True]        # "score >= s" keeps whole groups of tied scores
  f1 = np.where(cut, 2 * tp / (kept + cd.n_gt), -1.0)
  i = int(np.argmax(f1))
  if tp[i] == 0:
    return dict(NO_OPERATING_POINT)
  return {"score": float(score[i]), "precision": float(tp[i] / kept[i]), "recall": float(tp[i] / cd.n_gt),
          "f1": float(f1[i])}


def f1_operating_point(gt: np.ndarray, pred: np.ndarray, label: int, dist_th: float) -> Dict[str, float]:
  """The score threshold of best F1 for one class: {"score", "precision", "recall", "f1"} of the
  detections scoring >= "score", matched as `accumulate` does (greedy by descending score, BEV centre
  distance < dist_th, each GT once). Without a true positive: NO_OPERATING_POINT (score 1.0, zeros)."""
  return _operating_point_prepared(_prepare_class(gt, pred, label, dist_th), dist_th)


def accumulate_with_operating_point(gt: np.ndarray, pred: np.ndarray, label: int, dist_th: float
                                    ) -> Tuple[Dict[str, np.ndarray], Dict[str, float]]:
  """(`accumulate`, `f1_operating_point`) of one class, its boxes gathered and paired once."""
  cd = _prepare_class(gt, pred, label, dist_th)
  return _accumulate_prepared(cd, dist_th, False), _operating_point_prepared(cd, dist_th)


def accumulate(gt: np.ndarray, pred: np.ndarray, label: int, dist_th: float,
               half_period: bool = False) -> Dict[str, np.ndarray]:
  """Devkit `accumulate` for one class and one threshold on filtered box arrays.

  Returns a dict of (101,) arrays: recall, precision, confidence and the five TP errors.
  """
  return _accumulate_prepared(_prepare_class(gt, pred, label, dist_th), dist_th, half_period)


def calc_ap(md: Mapping[str, np.ndarray], min_recall: float, min_precision: float) -> float:
  """Mean of the clipped interpolated precision above min_recall (devkit `calc_ap`)."""
  prec = np.copy(md["precision"])[round(100 * min_recall) + 1:]
  prec -= min_precision
  prec[prec < 0] = 0
  return float(np.mean(prec)) / (1.0 - min_precision)


def max_recall_index(md: Mapping[str, np.ndarray]) -> int:
  """Last index with non-zero confidence (0 if none)."""
  nz = np.nonzero(md["confidence"])[0]
  return int(nz[-1]) if len(nz) else 0


def calc_tp(md: Mapping[str, np.ndarray], min_recall: float, metric: str) -> float:
  """Mean TP error from min_recall to the max recall reached; 1.0 below min recall."""
  first = round(100 * min_recall) + 1
  last = max_recall_index(md)
  if last < first:
    return 1.0
  return float(np.mean(md[metric][first:last + 1]))


def _validate_boxes(boxes: np.ndarray, what: str, cfg: DetectionConfig) -> None:
  _check_labels(boxes, cfg)
  for f in ("translation", "size", "rotation"):
    if np.isnan(boxes[f]).any():
      raise ValueError(f"{what}: {f} may not be NaN")
  if len(boxes) and not (boxes["size"] > 0).all():
    raise ValueError(f"{what}: all box sizes must be > 0")
  if np.isnan(boxes["score"]).any():
    raise ValueError(f"{what}: detection_score may not be NaN")


def check_max_boxes(pred: np.ndarray, num_samples: int, max_boxes: int) -> None:
  """Raises ValueError if any sample has more than `max_boxes` predictions."""
  if len(pred) == 0:
    return
  counts = np.bincount(pred["sample"], minlength=num_samples)
  if counts.max() > max_boxes:
    worst = int(np.argmax(counts))
    raise ValueError(f"sample {worst} has {counts.max()} predicted boxes; at most {max_boxes} "
                     "per sample are allowed (keep the top boxes by score)")


def evaluate_boxes(gt: np.ndarray, pred: np.ndarray, cfg: Optional[DetectionConfig] = None, *,
                   apply_filter: bool = True, bike_racks: Optional[np.ndarray] = None,
                   return_metric_data: bool = False, operating_dist: Optional[float] = None) -> Dict[str, Any]:
  """Full nuScenes detection metrics from GT and prediction box arrays.

  gt, pred: BOX_DTYPE arrays (`ego_dist` and `num_pts` filled). With apply_filter the devkit's
  filters run on both. Returns the devkit's metrics_summary dict (label_aps, mean_dist_aps,
  mean_ap, label_tp_errors, tp_errors, tp_scores, nd_score, eval_time, cfg); with
  return_metric_data also `metric_data` {(class, dist_th): dict of (101,) arrays}; with
  operating_dist (one of cfg.dist_ths) also `operating_points` {class: `f1_operating_point`} on the
  filtered boxes at that distance (not part of the devkit's summary).
  """
  cfg = cfg or DetectionConfig()
  if operating_dist is not None and float(operating_dist) not in [float(d) for d in cfg.dist_ths]:
    raise ValueError(f"operating_dist {operating_dist} is not one of the matching distances {list(cfg.dist_ths)}")
  _validate_boxes(gt, "ground truth", cfg)
  _validate_boxes(pred, "predictions", cfg)
  if len(pred):
    check_max_boxes(pred, int(max(pred["sample"].max(), gt["sample"].max(initial=0))) + 1,
                    cfg.max_boxes_per_sample)
  start = time.time()
  if apply_filter:
    gt = filter_boxes(gt, cfg, bike_racks)
    pred = filter_boxes(pred, cfg, bike_racks)
  label_aps: Dict[str, Dict[float, float]] = {}
  label_tp: Dict[str, Dict[str, float]] = {}
  mdl = {}
  ops = {}
  skip = set(cfg.tp_skip)
  for k, name in enumerate(cfg.class_names):
    half = name in cfg.half_period_classes
    label_aps[name] = {}
    cd = _prepare_class(gt, pred, k, max(cfg.dist_ths))
    if operating_dist is not None:
      ops[name] = _operating_point_prepared(cd, float(operating_dist))
    for th in cfg.dist_ths:
      md = _accumulate_prepared(cd, th, half)
      mdl[(name, th)] = md
      label_aps[name][th] = calc_ap(md, cfg.min_recall, cfg.min_precision)
    label_tp[name] = {}
    for m in TP_METRICS:
      if (name, m) in skip:
        label_tp[name][m] = float("nan")
      else:
        label_tp[name][m] = calc_tp(mdl[(name, cfg.dist_th_tp)], cfg.min_recall, m)
  eval_time = time.time() - start
  out = summarize(label_aps, label_tp, cfg)
  out["eval_time"] = eval_time
  out["cfg"] = cfg.serialize()
  if return_metric_data:
    out["metric_data"] = mdl
  if operating_dist is not None:
    out["operating_points"] = ops
  return out


def summarize(label_aps: Mapping[str, Mapping[float, float]],
              label_tp: Mapping[str, Mapping[str, float]], cfg: DetectionConfig) -> Dict[str, Any]:
  """mean_dist_aps, mean_ap, tp_errors, tp_scores, nd_score as `DetectionMetrics` computes them."""
  mean_dist_aps = {n: float(np.mean(list(d.values()))) for n, d in label_aps.items()}
  mean_ap = float(np.mean(list(mean_dist_aps.values())))
  tp_errors = {m: float(np.nanmean([label_tp[n][m] for n in cfg.class_names]))
               for m in TP_METRICS}
  tp_scores = {m: max(0.0, 1.0 - tp_errors[m]) for m in TP_METRICS}
  nds = float(cfg.mean_ap_weight * mean_ap + np.sum(list(tp_scores.values())))
  nds /= float(cfg.mean_ap_weight + len(tp_scores))
  return {"label_aps": {n: dict(d) for n, d in label_aps.items()},
          "mean_dist_aps": mean_dist_aps, "mean_ap": mean_ap,
          "label_tp_errors": {n: dict(d) for n, d in label_tp.items()},
          "tp_errors": tp_errors, "tp_scores": tp_scores, "nd_score": nds}


# --------------------------------------------------------------------------------------------
# Loading from a nuScenes dataroot and a results JSON.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class NuScenesGT:
  """GT of one split read from a nuScenes-format dataroot.

  sample_tokens: the split's sample tokens (sample.json order); gt: BOX_DTYPE (unfiltered);
  ego_translation: (S, 3) LIDAR_TOP key-frame ego position per sample; bike_racks: BOX_DTYPE;
  custom_split: True for a splits.json split (devkit's custom-split semantics).
  """

  sample_tokens: List[str]
  gt: np.ndarray
  ego_translation: np.ndarray
  bike_racks: np.ndarray
  custom_split: bool

  def subset(self, tokens: Sequence[str]) -> "NuScenesGT":
    """The GT of the split's samples in `tokens` only (split order kept), as a custom split: every
    one of them must then have a results entry, others are ignored."""
    want = set(tokens)
    unknown = want.difference(self.sample_tokens)
    if unknown:
      raise ValueError(f"{len(unknown)} sample tokens are not in the split, e.g. {sorted(unknown)[0]}")
    keep = np.asarray([t in want for t in self.sample_tokens], bool)
    new_index = np.cumsum(keep) - 1

    def rows(a):
      a = a[keep[a["sample"]]].copy()
      a["sample"] = new_index[a["sample"]]
      return a

    return NuScenesGT([t for t, k in zip(self.sample_tokens, keep) if k], rows(self.gt),
                      self.ego_translation[keep], rows(self.bike_racks), True)


PREDEFINED_VERSION_SUFFIX = {"train": "trainval", "val": "trainval", "train_detect": "trainval",
                             "train_track": "trainval", "mini_train": "mini", "mini_val": "mini",
                             "test": "test"}


def find_splits_json(dataroot: str, version: str) -> List[str]:
  """Existing `<dataroot>/<version>/splits.json` (devkit location) and `<dataroot>/splits.json`."""
  return [p for p in (os.path.join(dataroot, version, "splits.json"),
                      os.path.join(dataroot, "splits.json")) if os.path.isfile(p)]


def resolve_split(dataroot: str, version: str, split: str,
                  splits_json: Optional[str] = None) -> Tuple[List[str], bool]:
  """Scene names of `split` and whether it is a custom split.

  A split named in a splits.json (the given one, else the first of `find_splits_json` naming it)
  is custom; otherwise it must be one of the devkit's predefined splits, with its version check.
  """
  paths = [splits_json] if splits_json else find_splits_json(dataroot, version)
  for path in paths:
    with open(path) as f:
      splits = json.load(f)
    if not isinstance(splits, dict):
      raise ValueError(f"{path} must hold a dict split name -> list of scene names")
    if split in splits:
      scenes = splits[split]
      if not isinstance(scenes, list):
        raise ValueError(f"split {split!r} in {path} must be a list of scene names")
      return list(scenes), True
    if splits_json:
      raise ValueError(f"split {split!r} not found in {path} (has {sorted(splits)})")
  if split not in PREDEFINED_VERSION_SUFFIX:
    raise ValueError(f"split {split!r} is neither predefined {sorted(PREDEFINED_VERSION_SUFFIX)} "
                     f"nor in a splits.json under {dataroot}")
  if not version.endswith(PREDEFINED_VERSION_SUFFIX[split]):
    raise ValueError(f"split {split!r} needs a version ending in "
                     f"{PREDEFINED_VERSION_SUFFIX[split]!r}, got {version!r}")
  try:
    from nuscenes.utils.splits import create_splits_scenes  # pylint: disable=g-import-not-at-top
  except ImportError as e:
    raise ValueError("predefined nuScenes split names need nuscenes-devkit installed "
                     "(pip install --no-deps nuscenes-devkit==1.2.0)") from e
  return list(create_splits_scenes()[split]), False


def _load_table(root: str, name: str) -> List[Dict[str, Any]]:
  path = os.path.join(root, f"{name}.json")
  if not os.path.isfile(path):
    raise ValueError(f"nuScenes table {path} does not exist")
  with open(path) as f:
    return json.load(f)


def load_nuscenes_gt(dataroot: str, version: str, split: str, cfg: Optional[DetectionConfig] = None,
                     splits_json: Optional[str] = None) -> NuScenesGT:
  """Reads the GT of a split like the devkit's `load_gt` (same classes, attributes, velocities)."""
  cfg = cfg or DetectionConfig()
  root = os.path.join(dataroot, version)
  if not os.path.isdir(root):
    raise ValueError(f"nuScenes version folder {root} does not exist")
  scenes, custom = resolve_split(dataroot, version, split, splits_json)
  scene_names = {r["token"]: r["name"] for r in _load_table(root, "scene")}
  samples = _load_table(root, "sample")
  scene_set = set(scenes)
  sample_tokens = [s["token"] for s in samples if scene_names[s["scene_token"]] in scene_set]
  if not sample_tokens:
    raise ValueError(f"split {split!r} has no samples in {root}")
  sidx = {t: i for i, t in enumerate(sample_tokens)}
  timestamp = {s["token"]: s["timestamp"] for s in samples}

  sensors = {r["token"]: r["channel"] for r in _load_table(root, "sensor")}
  cs_channel = {r["token"]: sensors[r["sensor_token"]]
                for r in _load_table(root, "calibrated_sensor")}
  poses = {r["token"]: r["translation"] for r in _load_table(root, "ego_pose")}
  ego = np.full((len(sample_tokens), 3), np.nan)
  for sd in _load_table(root, "sample_data"):
    if sd["is_key_frame"] and sd["sample_token"] in sidx and \
        cs_channel[sd["calibrated_sensor_token"]] == "LIDAR_TOP":
      ego[sidx[sd["sample_token"]]] = poses[sd["ego_pose_token"]]
  if np.isnan(ego).any():
    missing = sample_tokens[int(np.nonzero(np.isnan(ego).any(1))[0][0])]
    raise ValueError(f"sample {missing} has no LIDAR_TOP key-frame sample_data")

  categories = {r["token"]: r["name"] for r in _load_table(root, "category")}
  inst_cat = {r["token"]: categories[r["category_token"]] for r in _load_table(root, "instance")}
  attr_name = {r["token"]: r["name"] for r in _load_table(root, "attribute")}
  anns = _load_table(root, "sample_annotation")
  ann_index = {a["token"]: i for i, a in enumerate(anns)}

  class_idx = {n: i for i, n in enumerate(cfg.class_names)}
  attr_idx = {n: i for i, n in enumerate(ATTRIBUTE_NAMES)}
  rows, racks = [], []
  for i, a in enumerate(anns):
    if a["sample_token"] not in sidx:
      continue
    cat = inst_cat[a["instance_token"]]
    if cat == BIKE_RACK_CATEGORY:
      racks.append(i)
    name = CATEGORY_TO_DETECTION.get(cat)
    if name is None or name not in class_idx:
      continue
    if len(a["attribute_tokens"]) > 1:
      raise ValueError(f"annotation {a['token']} has more than one attribute")
    rows.append(i)
  # Group rows by sample (split order), table order within a sample, like the devkit's lists.
  rows_s = np.asarray([sidx[anns[i]["sample_token"]] for i in rows], np.int64)
  rows = [rows[j] for j in np.argsort(rows_s, kind="stable")]

  def arr(idx, key, width):
    return np.asarray([anns[i][key] for i in idx], np.float64).reshape(len(idx), width)

  # Velocity: centred difference of prev/next centres (one-sided at track ends), devkit rules.
  n = len(rows)
  trans = arr(rows, "translation", 3)
  prev_i = np.asarray([ann_index[anns[i]["prev"]] if anns[i]["prev"] else i for i in rows],
                      np.int64)
  next_i = np.asarray([ann_index[anns[i]["next"]] if anns[i]["next"] else i for i in rows],
                      np.int64)
  has_prev = np.asarray([bool(anns[i]["prev"]) for i in rows], bool)
  has_next = np.asarray([bool(anns[i]["next"]) for i in rows], bool)
  all_t = np.asarray([a["translation"] for a in anns], np.float64).reshape(len(anns), 3)
  all_ts = np.asarray([timestamp[a["sample_token"]] for a in anns], np.int64)
  pos_diff = all_t[next_i] - all_t[prev_i]
  time_diff = 1e-6 * all_ts[next_i] - 1e-6 * all_ts[prev_i]
  max_dt = np.where(has_prev & has_next, 3.0, 1.5)
  bad = (~has_prev & ~has_next) | (time_diff > max_dt)
  with np.errstate(divide="ignore", invalid="ignore"):
    vel = pos_diff[:, :2] / time_diff[:, None]
  vel[bad] = np.nan

  samp = np.asarray([sidx[anns[i]["sample_token"]] for i in rows], np.int64)
  attrs = np.asarray([attr_idx[attr_name[anns[i]["attribute_tokens"][0]]]
                      if anns[i]["attribute_tokens"] else -1 for i in rows], np.int64)
  labels = np.asarray([class_idx[CATEGORY_TO_DETECTION[inst_cat[anns[i]["instance_token"]]]]
                       for i in rows], np.int64)
  num_pts = np.asarray([anns[i]["num_lidar_pts"] + anns[i]["num_radar_pts"] for i in rows],
                       np.int64)
  gt = make_boxes(samp, trans, arr(rows, "size", 3), labels, rotation=arr(rows, "rotation", 4),
                  velocity=vel.reshape(n, 2), attribute=attrs, score=np.full(n, -1.0),
                  ego_dist=ego_distance(trans, ego[samp]) if n else np.zeros(0),
                  num_pts=num_pts)
  rack_s = np.asarray([sidx[anns[i]["sample_token"]] for i in racks], np.int64)
  rack_boxes = make_boxes(rack_s, arr(racks, "translation", 3), arr(racks, "size", 3),
                          np.zeros(len(racks)), rotation=arr(racks, "rotation", 4))
  return NuScenesGT(sample_tokens, gt, ego, rack_boxes, custom)


def load_predictions(results: Any, gt: NuScenesGT, cfg: Optional[DetectionConfig] = None
                     ) -> Tuple[np.ndarray, Dict[str, Any]]:
  """Reads a submission (path or dict) into a BOX_DTYPE array in the devkit's row order.

  Predefined split: the result samples must equal the split's samples; rows follow the JSON order.
  Custom split: every split sample must be present, others are ignored; rows follow split order.
  Returns (pred, meta).
  """
  cfg = cfg or DetectionConfig()
  if isinstance(results, (str, os.PathLike)):
    with open(results) as f:
      results = json.load(f)
  if not isinstance(results, dict) or "results" not in results or "meta" not in results:
    raise ValueError("results JSON needs the keys 'results' and 'meta'")
  res = results["results"]
  if not isinstance(res, dict):
    raise ValueError("results['results'] must be a dict sample_token -> list of boxes")
  sidx = {t: i for i, t in enumerate(gt.sample_tokens)}
  if gt.custom_split:
    missing = [t for t in gt.sample_tokens if t not in res]
    if missing:
      raise ValueError(f"{len(missing)} split samples have no entry in the results, "
                       f"e.g. {missing[0]}")
    tokens = list(gt.sample_tokens)
  else:
    if set(res) != set(sidx):
      extra = sorted(set(res) - set(sidx))
      missing = sorted(set(sidx) - set(res))
      raise ValueError(f"result samples must equal the split's samples: {len(missing)} missing "
                       f"(e.g. {missing[:1]}), {len(extra)} extra (e.g. {extra[:1]})")
    tokens = list(res.keys())
  class_idx = {n: i for i, n in enumerate(cfg.class_names)}
  attr_idx = {n: i for i, n in enumerate(ATTRIBUTE_NAMES)}
  boxes = [b for t in tokens for b in _check_sample_boxes(t, res[t], cfg)]
  n = len(boxes)
  try:
    samp = np.asarray([sidx[b["sample_token"]] for b in boxes], np.int64)
    trans = np.asarray([b["translation"] for b in boxes], np.float64).reshape(n, 3)
    size = np.asarray([b["size"] for b in boxes], np.float64).reshape(n, 3)
    rot = np.asarray([b["rotation"] for b in boxes], np.float64).reshape(n, 4)
    vel = np.asarray([b["velocity"] for b in boxes], np.float64).reshape(n, 2)
    label = np.asarray([class_idx[b["detection_name"]] for b in boxes], np.int64)
    attr = np.asarray([attr_idx[b["attribute_name"]] if b["attribute_name"] else -1
                       for b in boxes], np.int64)
    score = np.asarray([float(b.get("detection_score", -1.0)) for b in boxes], np.float64)
    num_pts = np.asarray([int(b.get("num_pts", -1)) for b in boxes], np.int64)
  except KeyError as e:
    raise ValueError(f"bad prediction field or name: {e}") from e
  except (TypeError, ValueError) as e:
    raise ValueError(f"prediction fields have wrong shapes or types: {e}") from e
  pred = make_boxes(samp, trans, size, label, rotation=rot, velocity=vel, attribute=attr,
                    score=score, ego_dist=ego_distance(trans, gt.ego_translation[samp]) if n
                    else np.zeros(0), num_pts=num_pts)
  return pred, results["meta"]


def _check_sample_boxes(token: str, boxes: Any, cfg: DetectionConfig) -> List[Dict[str, Any]]:
  if not isinstance(boxes, list):
    raise ValueError(f"results[{token!r}] must be a list")
  if len(boxes) > cfg.max_boxes_per_sample:
    raise ValueError(f"sample {token} has {len(boxes)} boxes; at most "
                     f"{cfg.max_boxes_per_sample} per sample are allowed")
  for b in boxes:
    if b.get("sample_token") != token:
      raise ValueError(f"box under results[{token!r}] has sample_token "
                       f"{b.get('sample_token')!r}")
  return boxes


def evaluate_nuscenes(dataroot: str, version: str, split: str, results: Any,
                      cfg: Optional[DetectionConfig] = None,
                      splits_json: Optional[str] = None,
                      sample_tokens: Optional[Sequence[str]] = None,
                      operating_dist: Optional[float] = None) -> Dict[str, Any]:
  """Loads GT and a submission and returns the metrics summary (plus 'meta'). `sample_tokens`: score
  only these samples of the split (`NuScenesGT.subset`), e.g. the first N of a validation.
  `operating_dist`: see `evaluate_boxes`."""
  cfg = cfg or DetectionConfig()
  gt = load_nuscenes_gt(dataroot, version, split, cfg, splits_json)
  if sample_tokens is not None:
    gt = gt.subset(sample_tokens)
  pred, meta = load_predictions(results, gt, cfg)
  out = evaluate_boxes(gt.gt, pred, cfg, bike_racks=gt.bike_racks, operating_dist=operating_dist)
  out["meta"] = dict(meta)
  return out


def format_summary(summary: Mapping[str, Any]) -> str:
  """Human-readable table (mAP, the five mean TP errors, NDS, per class AP and errors)."""
  names = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE",
           "attr_err": "mAAE"}
  lines = [f"mAP: {summary['mean_ap']:.4f}"]
  lines += [f"{names[m]}: {v:.4f}" for m, v in summary["tp_errors"].items()]
  lines += [f"NDS: {summary['nd_score']:.4f}", f"Eval time: {summary['eval_time']:.2f}s", "",
            f"{'Object Class':<22}{'AP':>7}{'ATE':>7}{'ASE':>7}{'AOE':>7}{'AVE':>7}{'AAE':>7}"]
  for c, ap in summary["mean_dist_aps"].items():
    e = summary["label_tp_errors"][c]
    lines.append(f"{c:<22}{ap:7.3f}" + "".join(f"{e[m]:7.3f}" for m in TP_METRICS))
  return "\n".join(lines)
