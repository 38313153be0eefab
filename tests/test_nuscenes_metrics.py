"""nuScenes metrics: our numpy evaluation vs the real nuscenes-devkit DetectionEval (to 1e-6)."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

nuscenes = pytest.importorskip("nuscenes")

from nuscenes import NuScenes  # noqa: E402
from nuscenes.eval.common.config import config_factory  # noqa: E402
from nuscenes.eval.common.data_classes import EvalBoxes  # noqa: E402
from nuscenes.eval.common.utils import center_distance  # noqa: E402
from nuscenes.eval.detection import algo as dk_algo  # noqa: E402
from nuscenes.eval.detection.data_classes import DetectionBox  # noqa: E402
from nuscenes.eval.detection.evaluate import DetectionEval  # noqa: E402
from nuscenes.utils.data_classes import Box  # noqa: E402
from nuscenes.utils.geometry_utils import points_in_box  # noqa: E402
from pyquaternion import Quaternion  # noqa: E402

from mambakd_jax.eval import nuscenes_metrics as nm  # noqa: E402

DETECTION_CATS = list(nm.CATEGORY_TO_DETECTION)
ATTRS_OF = {
    "pedestrian": ["pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down"],
    "bicycle": ["cycle.with_rider", "cycle.without_rider"],
    "motorcycle": ["cycle.with_rider", "cycle.without_rider"],
    "barrier": [], "traffic_cone": [],
}
VEHICLE_ATTRS = ["vehicle.moving", "vehicle.parked", "vehicle.stopped"]


def _quat(yaw, tilt=0.0):
  q = Quaternion(axis=[0, 0, 1], radians=yaw) * Quaternion(axis=[1, 0, 0], radians=tilt)
  return [q.w, q.x, q.y, q.z]


def build_dataroot(root, seed=0, scenes=("scene-0103", "scene-0916", "scene-0061"),
                   samples_per_scene=4, version="v1.0-mini"):
  """Writes a tiny nuScenes-format database (13 tables + map PNG). Returns sample tokens by scene."""
  rng = np.random.default_rng(seed)
  tdir = os.path.join(root, version)
  os.makedirs(tdir, exist_ok=True)
  os.makedirs(os.path.join(root, "maps"), exist_ok=True)
  from PIL import Image
  Image.fromarray(np.zeros((8, 8), np.uint8)).save(os.path.join(root, "maps", "m.png"))
  t = {k: [] for k in ("category", "attribute", "visibility", "instance", "sensor",
                       "calibrated_sensor", "ego_pose", "log", "scene", "sample", "sample_data",
                       "sample_annotation", "map")}
  cats = DETECTION_CATS + ["animal", "static_object.bicycle_rack", "human.pedestrian.wheelchair"]
  for c in cats:
    t["category"].append({"token": "cat_" + c, "name": c, "description": ""})
  for a in nm.ATTRIBUTE_NAMES:
    t["attribute"].append({"token": "attr_" + a, "name": a, "description": ""})
  t["visibility"].append({"token": "1", "level": "v0-40", "description": ""})
  for ch, mod in (("LIDAR_TOP", "lidar"), ("CAM_FRONT", "camera")):
    t["sensor"].append({"token": "sen_" + ch, "channel": ch, "modality": mod})
    t["calibrated_sensor"].append({"token": "cs_" + ch, "sensor_token": "sen_" + ch,
                                   "translation": [0.9, 0.0, 1.8], "rotation": [1, 0, 0, 0],
                                   "camera_intrinsic": []})
  t["log"].append({"token": "log0", "logfile": "l", "vehicle": "v", "date_captured": "2018-01-01",
                   "location": "singapore-onenorth"})
  t["map"].append({"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior",
                   "filename": "maps/m.png"})
  tokens_by_scene = {}
  ann_id = 0
  for si, sname in enumerate(scenes):
    stoks = [f"s{si}_{k}" for k in range(samples_per_scene)]
    tokens_by_scene[sname] = stoks
    # 0.5 s steps; scene 1 has a 2 s gap before its last sample.
    ts = [1_500_000_000_000_000 + si * 10**9 + k * 500_000 for k in range(samples_per_scene)]
    if si == 1:
      ts[-1] += 1_500_000
    t["scene"].append({"token": f"scene{si}", "name": sname, "description": "", "log_token": "log0",
                       "nbr_samples": samples_per_scene, "first_sample_token": stoks[0],
                       "last_sample_token": stoks[-1]})
    ego_xy = []
    for k, st in enumerate(stoks):
      t["sample"].append({"token": st, "timestamp": ts[k], "scene_token": f"scene{si}",
                          "prev": stoks[k - 1] if k else "",
                          "next": stoks[k + 1] if k + 1 < len(stoks) else ""})
      e = [300.0 * si + 3.0 * k, 200.0 + rng.normal(), 0.0]
      ego_xy.append(e)
      for ch, key, off in (("LIDAR_TOP", True, 0.0), ("CAM_FRONT", True, 7.0),
                           ("LIDAR_TOP", False, 11.0)):
        sd = f"sd_{st}_{ch}_{int(key)}"
        t["ego_pose"].append({"token": "ep_" + sd, "timestamp": ts[k],
                              "translation": [e[0] + off, e[1] - off, 0.0],
                              "rotation": _quat(rng.uniform(-3, 3))})
        t["sample_data"].append({"token": sd, "sample_token": st, "ego_pose_token": "ep_" + sd,
                                 "calibrated_sensor_token": "cs_" + ch, "timestamp": ts[k],
                                 "fileformat": "pcd", "is_key_frame": key, "height": 0, "width": 0,
                                 "filename": f"samples/{sd}.bin", "prev": "", "next": ""})
    # Tracks.
    n_inst = 40
    for ii in range(n_inst):
      if ii == 0:
        cat = "static_object.bicycle_rack"
      elif ii in (1, 2):
        cat = "vehicle.bicycle"
      elif ii == 3:
        cat = "vehicle.motorcycle"
      elif ii == 4:
        cat = "animal"
      elif ii == 5:
        cat = "human.pedestrian.wheelchair"
      else:
        cat = DETECTION_CATS[rng.integers(len(DETECTION_CATS))]
      itok = f"inst{si}_{ii}"
      name = nm.CATEGORY_TO_DETECTION.get(cat, "")
      length = int(rng.integers(1, samples_per_scene + 1))
      k0 = int(rng.integers(0, samples_per_scene - length + 1))
      if ii == 0:
        k0, length = 0, samples_per_scene
      base = np.array([ego_xy[0][0] + rng.uniform(-40, 40), ego_xy[0][1] + rng.uniform(-40, 40),
                       rng.uniform(-1, 1)])
      if ii <= 3:
        base = np.array([ego_xy[0][0] + 5.0, ego_xy[0][1] + 4.0, 0.5])
      vel = rng.normal(0, 3, 3) * (ii > 3)
      vel[2] = 0
      size = rng.uniform(0.5, 5.0, 3)
      if ii == 0:
        size = np.array([1.5, 4.0, 1.2])
      yaw = rng.uniform(-np.pi, np.pi)
      toks = [f"ann{ann_id + j}" for j in range(length)]
      ann_id += length
      for j in range(length):
        k = k0 + j
        pos = base + vel * (ts[k] - ts[0]) * 1e-6
        if 1 <= ii <= 3:  # bikes in the rack (centre inside), one of them only in sample 0.
          pos = base + np.array([rng.uniform(-1.5, 1.5), rng.uniform(-0.5, 0.5), 0.0])
          if ii == 3 and k > 0:
            pos = base + np.array([0.0, 3.0, 0.0])
        attrs = ATTRS_OF.get(name, VEHICLE_ATTRS) if name else []
        at = [] if (not attrs or rng.uniform() < 0.15) else ["attr_" + attrs[rng.integers(len(attrs))]]
        npts = int(rng.integers(0, 4)) if rng.uniform() < 0.3 else int(rng.integers(1, 50))
        t["sample_annotation"].append({
            "token": toks[j], "sample_token": stoks[k], "instance_token": itok,
            "visibility_token": "1", "attribute_tokens": at,
            "translation": [float(x) for x in pos], "size": [float(x) for x in size],
            "rotation": _quat(yaw + 0.1 * j, tilt=0.02 * rng.normal()),
            "prev": toks[j - 1] if j else "", "next": toks[j + 1] if j + 1 < length else "",
            "num_lidar_pts": npts, "num_radar_pts": int(rng.integers(0, 2)) if npts else 0})
      t["instance"].append({"token": itok, "category_token": "cat_" + cat, "nbr_annotations": length,
                            "first_annotation_token": toks[0], "last_annotation_token": toks[-1]})
  for k, v in t.items():
    with open(os.path.join(tdir, k + ".json"), "w") as f:
      json.dump(v, f)
  return tokens_by_scene


def make_results(nusc, sample_tokens, seed=1, extra_tokens=()):
  """Perturbed GT: misses, false positives, score ties, wrong classes, velocity/attr errors."""
  rng = np.random.default_rng(seed)
  names = list(nm.DETECTION_NAMES)
  res = {}
  for st in list(sample_tokens) + list(extra_tokens):
    sample = nusc.get("sample", st)
    ego = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
    boxes = []
    for at in sample["anns"]:
      a = nusc.get("sample_annotation", at)
      name = nm.CATEGORY_TO_DETECTION.get(a["category_name"])
      if name is None or rng.uniform() < 0.2:
        continue
      if rng.uniform() < 0.07:
        name = names[rng.integers(len(names))]
      sigma = [0.05, 0.4, 1.2, 2.5][rng.integers(4)]
      tr = np.array(a["translation"]) + np.r_[rng.normal(0, sigma, 2), rng.normal(0, 0.2)]
      v = nusc.box_velocity(at)[:2]
      v = rng.normal(0, 2, 2) if np.isnan(v).any() else v + rng.normal(0, 0.5, 2)
      if rng.uniform() < 0.05:
        v = np.array([np.nan, np.nan])
      attrs = ATTRS_OF.get(name, VEHICLE_ATTRS)
      attr = attrs[rng.integers(len(attrs))] if attrs else ""
      yaw = Quaternion(a["rotation"]).yaw_pitch_roll[0] + rng.normal(0, 0.3) + (
          np.pi if rng.uniform() < 0.1 else 0.0)
      box = {"sample_token": st, "translation": tr.tolist(),
             "size": (np.array(a["size"]) * rng.uniform(0.8, 1.25, 3)).tolist(),
             "rotation": _quat(yaw), "velocity": [float(x) for x in v],
             "detection_name": name, "detection_score": float(np.round(rng.uniform(), 1)),
             "attribute_name": attr}
      if rng.uniform() < 0.03:
        box["num_pts"] = 0
      boxes.append(box)
    for _ in range(int(rng.integers(0, 6))):  # false positives, some beyond range
      name = names[rng.integers(len(names))]
      attrs = ATTRS_OF.get(name, VEHICLE_ATTRS)
      boxes.append({"sample_token": st,
                    "translation": [ego["translation"][0] + rng.uniform(-55, 55),
                                    ego["translation"][1] + rng.uniform(-55, 55), 0.0],
                    "size": rng.uniform(0.5, 4, 3).tolist(), "rotation": _quat(rng.uniform(-3, 3)),
                    "velocity": rng.normal(0, 1, 2).tolist(), "detection_name": name,
                    "detection_score": float(np.round(rng.uniform(), 2)),
                    "attribute_name": attrs[0] if attrs else ""})
    rng.shuffle(boxes)
    res[st] = boxes
  return {"meta": {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
                   "use_external": False}, "results": res}


def assert_summary_close(ours, theirs, atol=1e-6):
  for key in ("mean_ap", "nd_score"):
    assert ours[key] == pytest.approx(theirs[key], abs=atol), key
  for key in ("tp_errors", "tp_scores", "mean_dist_aps"):
    assert set(ours[key]) == set(theirs[key])
    for k in theirs[key]:
      assert ours[key][k] == pytest.approx(theirs[key][k], abs=atol, nan_ok=True), (key, k)
  for c, d in theirs["label_aps"].items():
    for th, v in d.items():
      assert ours["label_aps"][c][th] == pytest.approx(v, abs=atol), (c, th)
  for c, d in theirs["label_tp_errors"].items():
    for m, v in d.items():
      o = ours["label_tp_errors"][c][m]
      assert (math.isnan(o) and math.isnan(v)) or o == pytest.approx(v, abs=atol), (c, m, o, v)
  assert ours["cfg"] == theirs["cfg"]


@pytest.fixture(scope="module")
def db(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("nusc"))
  by_scene = build_dataroot(root)
  nusc = NuScenes(version="v1.0-mini", dataroot=root, verbose=False)
  return root, nusc, by_scene


def _devkit(nusc, result_path, eval_set, out_dir):
  ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), result_path, eval_set,
                     output_dir=out_dir, verbose=False)
  metrics, mdl = ev.evaluate()
  return metrics.serialize(), mdl


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_matches_devkit_predefined_split(db, tmp_path, seed):
  root, nusc, by_scene = db
  tokens = by_scene["scene-0103"] + by_scene["scene-0916"]
  results = make_results(nusc, tokens, seed=seed)
  path = str(tmp_path / "res.json")
  with open(path, "w") as f:
    json.dump(results, f)
  theirs, mdl = _devkit(nusc, path, "mini_val", str(tmp_path / "dk"))
  ours = nm.evaluate_nuscenes(root, "v1.0-mini", "mini_val", path)
  assert_summary_close(ours, theirs)
  assert 0.05 < ours["mean_ap"] < 0.95  # a non-trivial operating point
  assert ours["meta"] == results["meta"]
  # The raw 101-point curves too.
  cfg = nm.DetectionConfig()
  gt = nm.load_nuscenes_gt(root, "v1.0-mini", "mini_val")
  pred, _ = nm.load_predictions(path, gt)
  full = nm.evaluate_boxes(gt.gt, pred, cfg, bike_racks=gt.bike_racks, return_metric_data=True)
  for (c, th), md in full["metric_data"].items():
    ref = mdl[(c, th)]
    for f in ("precision", "confidence") + nm.TP_METRICS:
      np.testing.assert_allclose(md[f], getattr(ref, f), atol=1e-9, err_msg=f"{c} {th} {f}")
  # Best-F1 operating points at 2 m: the summary is unchanged, and each class's exact best F1 is at least
  # the best F1 on the devkit's own 101-point precision / recall curve (up to its interpolation).
  op = nm.evaluate_nuscenes(root, "v1.0-mini", "mini_val", path, operating_dist=2.0)
  assert_summary_close(op, theirs)
  for c in cfg.class_names:
    p, r = np.asarray(mdl[(c, 2.0)].precision), np.asarray(mdl[(c, 2.0)].recall)
    grid = float(np.max(np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)))
    assert op["operating_points"][c]["f1"] >= grid - 0.03, c
  assert max(o["f1"] for o in op["operating_points"].values()) > 0.1
  with pytest.raises(ValueError, match="matching distances"):
    nm.evaluate_boxes(gt.gt, pred, cfg, operating_dist=3.0)


def test_matches_devkit_custom_split(db, tmp_path):
  root, nusc, by_scene = db
  with open(os.path.join(root, "v1.0-mini", "splits.json"), "w") as f:
    json.dump({"my_val": ["scene-0103", "scene-0061"]}, f)
  try:
    tokens = by_scene["scene-0103"] + by_scene["scene-0061"]
    results = make_results(nusc, tokens, seed=7, extra_tokens=by_scene["scene-0916"][:1])
    path = str(tmp_path / "res.json")
    with open(path, "w") as f:
      json.dump(results, f)
    theirs, _ = _devkit(nusc, path, "my_val", str(tmp_path / "dk"))
    ours = nm.evaluate_nuscenes(root, "v1.0-mini", "my_val", path)
    assert_summary_close(ours, theirs)
    del results["results"][tokens[0]]
    with pytest.raises(ValueError, match="no entry"):
      nm.evaluate_nuscenes(root, "v1.0-mini", "my_val", results)
  finally:
    os.remove(os.path.join(root, "v1.0-mini", "splits.json"))


def test_sample_subset_matches_devkit_on_those_samples(db, tmp_path):
  """Scoring only some samples of a split (`sample_tokens`, as `pipeline.evaluate(max_samples=N)`)
  equals the devkit on a custom split made of exactly those samples' scene."""
  root, nusc, by_scene = db
  with open(os.path.join(root, "v1.0-mini", "splits.json"), "w") as f:
    json.dump({"one_scene": ["scene-0103"]}, f)
  try:
    tokens = by_scene["scene-0103"]
    results = make_results(nusc, tokens, seed=5)
    path = str(tmp_path / "res.json")
    with open(path, "w") as f:
      json.dump(results, f)
    theirs, _ = _devkit(nusc, path, "one_scene", str(tmp_path / "dk"))
    ours = nm.evaluate_nuscenes(root, "v1.0-mini", "mini_val", path, sample_tokens=tokens)
    assert_summary_close(ours, theirs)
    with pytest.raises(ValueError, match="not in the split"):
      nm.evaluate_nuscenes(root, "v1.0-mini", "mini_val", path, sample_tokens=tokens + ["nope"])
  finally:
    os.remove(os.path.join(root, "v1.0-mini", "splits.json"))


def test_gt_loader_matches_devkit_load_gt(db):
  root, nusc, _ = db
  from nuscenes.eval.common.loaders import load_gt, add_center_dist, filter_eval_boxes
  ref = load_gt(nusc, "mini_val", DetectionBox, verbose=False)
  ours = nm.load_nuscenes_gt(root, "v1.0-mini", "mini_val")
  assert ours.sample_tokens == ref.sample_tokens
  assert len(ours.gt) == len(ref.all)
  for i, b in enumerate(ref.all):
    o = ours.gt[i]
    assert ours.sample_tokens[o["sample"]] == b.sample_token
    np.testing.assert_allclose(o["translation"], b.translation)
    np.testing.assert_allclose(o["velocity"], b.velocity, equal_nan=True)
    assert nm.DETECTION_NAMES[o["label"]] == b.detection_name
    assert (nm.ATTRIBUTE_NAMES[o["attribute"]] if o["attribute"] >= 0 else "") == b.attribute_name
    assert o["num_pts"] == b.num_pts
  assert np.isnan(ours.gt["velocity"]).any()  # single annotations and the 2 s gap
  cfg = config_factory("detection_cvpr_2019")
  ref_f = filter_eval_boxes(nusc, add_center_dist(nusc, ref), cfg.class_range)
  ours_f = nm.filter_boxes(ours.gt, nm.DetectionConfig(), ours.bike_racks)
  assert len(ours_f) == len(ref_f.all)
  np.testing.assert_allclose(ours_f["translation"], [b.translation for b in ref_f.all])
  assert len(ours.gt) - len(ours_f) > 5  # the filters actually removed boxes


def _to_evalboxes(arr, tokens):
  eb = EvalBoxes()
  for t in tokens:
    eb.add_boxes(t, [])
  for b in arr:
    eb.add_boxes(tokens[b["sample"]], [DetectionBox(
        sample_token=tokens[b["sample"]], translation=tuple(b["translation"]), size=tuple(b["size"]),
        rotation=tuple(b["rotation"]), velocity=tuple(b["velocity"]),
        detection_name=nm.DETECTION_NAMES[b["label"]], detection_score=float(b["score"]),
        attribute_name=nm.ATTRIBUTE_NAMES[b["attribute"]] if b["attribute"] >= 0 else "")])
  return eb


@pytest.mark.parametrize("seed", range(6))
def test_accumulate_matches_devkit_with_ties(seed):
  """Integer grid positions give exact distance ties; quantised scores give score ties."""
  rng = np.random.default_rng(seed)
  s, n_gt, n_pr = 4, 40, 60
  tokens = [f"t{i}" for i in range(s)]
  gt = nm.make_boxes(rng.integers(0, s, n_gt), np.c_[rng.integers(-4, 5, (n_gt, 2)), np.zeros(n_gt)],
                     rng.uniform(0.5, 3, (n_gt, 3)), rng.integers(0, 3, n_gt),
                     yaw=rng.uniform(-4, 4, n_gt), velocity=rng.normal(0, 1, (n_gt, 2)),
                     attribute=rng.integers(-1, 3, n_gt))
  gt = gt[np.argsort(gt["sample"], kind="stable")]
  pr = nm.make_boxes(rng.integers(0, s, n_pr), np.c_[rng.integers(-4, 5, (n_pr, 2)), np.zeros(n_pr)],
                     rng.uniform(0.5, 3, (n_pr, 3)), rng.integers(0, 3, n_pr),
                     yaw=rng.uniform(-4, 4, n_pr), velocity=rng.normal(0, 1, (n_pr, 2)),
                     attribute=rng.integers(-1, 3, n_pr), score=rng.integers(0, 4, n_pr) / 4)
  pr = pr[np.argsort(pr["sample"], kind="stable")]  # devkit pools samples in token order
  g_eb, p_eb = _to_evalboxes(gt, tokens), _to_evalboxes(pr, tokens)
  for label in range(3):
    for th in (0.5, 1.0, 2.0, 4.0):
      ref = dk_algo.accumulate(g_eb, p_eb, nm.DETECTION_NAMES[label], center_distance, th)
      ours = nm.accumulate(gt, pr, label, th)
      for f in ("precision", "confidence") + nm.TP_METRICS:
        np.testing.assert_allclose(ours[f], getattr(ref, f), atol=1e-12, err_msg=f"{label} {th} {f}")
      assert nm.calc_ap(ours, 0.1, 0.1) == pytest.approx(dk_algo.calc_ap(ref, 0.1, 0.1), abs=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 30), st.integers(0, 20), st.integers(0, 2**31 - 1),
       st.sampled_from([0.5, 1.0, 1.5, 3.0]))
def test_greedy_match_against_naive_loop(p, g, seed, th):
  """Integer grid positions: many exact distance ties and contested GT."""
  rng = np.random.default_rng(seed)
  ps, gs = rng.integers(0, 3, p), rng.integers(0, 3, g)
  pxy, gxy = rng.integers(-3, 4, (p, 2)).astype(float), rng.integers(-3, 4, (g, 2)).astype(float)
  match, dist = nm.greedy_match(ps, pxy, gs, gxy, th)
  taken = set()
  for i in range(p):
    best, bd = -1, np.inf
    for j in range(g):
      if gs[j] == ps[i] and j not in taken:
        d = np.hypot(*(pxy[i] - gxy[j]))
        if d < bd:
          best, bd = j, d
    if bd < th:
      taken.add(best)
      assert match[i] == best and dist[i] == pytest.approx(bd)
    else:
      assert match[i] == -1


def test_centres_in_boxes_matches_devkit():
  rng = np.random.default_rng(0)
  n = 200
  c = rng.normal(0, 1, (n, 3))
  wlh = rng.uniform(0.5, 3, (n, 3))
  q = np.array([_quat(y, t) for y, t in zip(rng.uniform(-3, 3, n), rng.normal(0, 0.2, n))])
  pts = c + rng.normal(0, 1.2, (n, 3))
  ours = nm.centres_in_boxes(pts, c, wlh, q)
  ref = [bool(points_in_box(Box(c[i], wlh[i], Quaternion(q[i])), pts[i][:, None])[0])
         for i in range(n)]
  np.testing.assert_array_equal(ours, ref)
  assert 20 < ours.sum() < 180


def test_absent_class_and_errors(db, tmp_path):
  root, nusc, by_scene = db
  tokens = by_scene["scene-0103"] + by_scene["scene-0916"]
  results = make_results(nusc, tokens, seed=4)
  # More than 500 boxes in one sample.
  bad = json.loads(json.dumps(results))
  bad["results"][tokens[0]] = bad["results"][tokens[1]][:1] * 501
  for b in bad["results"][tokens[0]]:
    b["sample_token"] = tokens[0]
  with pytest.raises(ValueError, match="at most 500"):
    nm.evaluate_nuscenes(root, "v1.0-mini", "mini_val", bad)
  bad = json.loads(json.dumps(results))
  del bad["results"][tokens[0]]
  with pytest.raises(ValueError, match="must equal"):
    nm.evaluate_nuscenes(root, "v1.0-mini", "mini_val", bad)
  with pytest.raises(ValueError, match="version"):
    nm.evaluate_nuscenes(root, "v1.0-mini", "val", results)
  bad = json.loads(json.dumps(results))
  next(b for bs in bad["results"].values() for b in bs)["detection_name"] = "tree"
  with pytest.raises(ValueError, match="tree"):
    nm.evaluate_nuscenes(root, "v1.0-mini", "mini_val", bad)
  # Absent class in GT: AP 0 and all errors 1 (cone/barrier NaN exceptions aside).
  cfg = nm.DetectionConfig()
  gt = nm.make_boxes([0], [[1.0, 2.0, 0.0]], [[2.0, 4.0, 1.5]], [0], yaw=[0.3], num_pts=[10])
  s = nm.evaluate_boxes(gt, gt.copy(), cfg)
  assert s["label_aps"]["car"][0.5] == pytest.approx(1.0)
  assert s["mean_ap"] == pytest.approx(0.1)
  assert s["label_tp_errors"]["truck"]["trans_err"] == 1.0
  assert math.isnan(s["label_tp_errors"]["barrier"]["vel_err"])


def test_cli_with_dataroot_splits_json(db, tmp_path):
  """`<dataroot>/splits.json` with a 'val' key (synthetic layout) vs the devkit's custom split."""
  from mambakd_jax.eval import nuscenes as cli
  root, nusc, by_scene = db
  scenes = ["scene-0916", "scene-0061"]
  with open(os.path.join(root, "splits.json"), "w") as f:
    json.dump({"train": ["scene-0103"], "val": scenes}, f)
  with open(os.path.join(root, "v1.0-mini", "splits.json"), "w") as f:
    json.dump({"dk_val": scenes}, f)
  try:
    tokens = by_scene["scene-0916"] + by_scene["scene-0061"]
    path = str(tmp_path / "res.json")
    with open(path, "w") as f:
      json.dump(make_results(nusc, tokens, seed=11), f)
    theirs, _ = _devkit(nusc, path, "dk_val", str(tmp_path / "dk"))
    out = str(tmp_path / "out")
    assert cli.main(["--dataroot", root, "--version", "v1.0-mini", "--split", "val", "--results",
                     path, "--output-dir", out, "--quiet"]) == 0
    with open(os.path.join(out, "metrics_summary.json")) as f:
      ours = json.load(f)
    theirs = json.loads(json.dumps(theirs))  # float keys -> strings, as written to disk
    assert_summary_close(ours, theirs)
    for k in ("mean_ap", "nd_score", "tp_errors", "tp_scores", "mean_dist_aps", "label_aps",
              "label_tp_errors", "eval_time", "cfg", "meta"):
      assert k in ours
    with open(os.path.join(out, "metrics_details.json")) as f:
      assert len(json.load(f)) == 40
    assert cli.main(["--dataroot", root, "--version", "v1.0-mini", "--split", "nope", "--results",
                     path, "--output-dir", out, "--quiet"]) == 2
  finally:
    os.remove(os.path.join(root, "splits.json"))
    os.remove(os.path.join(root, "v1.0-mini", "splits.json"))
