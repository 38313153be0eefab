"""Submission export: box conversion vs the devkit's Box transforms, validation, round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("nuscenes")

from nuscenes import NuScenes  # noqa: E402
from nuscenes.utils.data_classes import Box  # noqa: E402
from pyquaternion import Quaternion  # noqa: E402

from mambakd_jax.eval import export as ex  # noqa: E402
from mambakd_jax.eval import nuscenes_metrics as nm  # noqa: E402
try:
  from test_nuscenes_metrics import build_dataroot  # noqa: E402
except ImportError:  # tests/ imported as a package
  from tests.test_nuscenes_metrics import build_dataroot  # noqa: E402


def _random_transform(rng, tilt=0.05):
  q = Quaternion(axis=rng.normal(size=3), radians=tilt) * Quaternion(axis=[0, 0, 1],
                                                                      radians=rng.uniform(-3, 3))
  return ex.transform_matrix(rng.normal(0, 50, 3), [q.w, q.x, q.y, q.z]), q


def test_lidar_to_global_matches_devkit_box():
  rng = np.random.default_rng(0)
  l2e, q_l2e = _random_transform(rng)
  e2g, q_e2g = _random_transform(rng)
  n = 30
  boxes = np.c_[rng.normal(0, 20, (n, 3)), rng.uniform(0.5, 5, (n, 3)), rng.uniform(-4, 4, n),
                rng.normal(0, 3, (n, 2))]
  g = ex.lidar_boxes_to_global(boxes, l2e, e2g)
  for i in range(n):
    b = Box(boxes[i, :3], [boxes[i, 4], boxes[i, 3], boxes[i, 5]],
            Quaternion(axis=[0, 0, 1], radians=boxes[i, 6]), velocity=(boxes[i, 7], boxes[i, 8], 0))
    b.rotate(q_l2e)
    b.translate(l2e[:3, 3])
    b.rotate(q_e2g)
    b.translate(e2g[:3, 3])
    np.testing.assert_allclose(g["translation"][i], b.center, atol=1e-9)
    np.testing.assert_allclose(g["size"][i], b.wlh, atol=1e-12)
    np.testing.assert_allclose(g["velocity"][i], b.velocity[:2], atol=1e-9)
    q = np.array(b.orientation.elements)
    assert min(np.abs(g["rotation"][i] - q).max(), np.abs(g["rotation"][i] + q).max()) < 1e-9
    # Length lies along the heading: the box corners' first axis has length dx.
    c = Box(g["translation"][i], g["size"][i], Quaternion(g["rotation"][i])).corners()
    assert np.linalg.norm(c[:, 0] - c[:, 4]) == pytest.approx(boxes[i, 3])


def test_matrix_to_quaternion_against_pyquaternion():
  rng = np.random.default_rng(1)
  qs = [Quaternion(axis=rng.normal(size=3), radians=a) for a in rng.uniform(-np.pi, np.pi, 50)]
  qs += [Quaternion(axis=[1, 0, 0], radians=np.pi), Quaternion(axis=[0, 1, 0], radians=np.pi),
         Quaternion(axis=[0, 0, 1], radians=np.pi)]
  ours = ex.matrix_to_quaternion(np.stack([q.rotation_matrix for q in qs]))
  for o, q in zip(ours, qs):
    e = np.array(q.elements)
    assert min(np.abs(o - e).max(), np.abs(o + e).max()) < 1e-9


def test_attribute_heuristic():
  assert ex.attribute_for("car", 1.0) == "vehicle.moving"
  assert ex.attribute_for("car", 0.1) == "vehicle.parked"
  assert ex.attribute_for("bus", 0.0) == "vehicle.stopped"
  assert ex.attribute_for("bus", 3.0) == "vehicle.moving"
  assert ex.attribute_for("bicycle", 1.0) == "cycle.with_rider"
  assert ex.attribute_for("motorcycle", 0.0) == "cycle.without_rider"
  assert ex.attribute_for("pedestrian", 0.0) == "pedestrian.standing"
  assert ex.attribute_for("pedestrian", 2.0) == "pedestrian.moving"
  assert ex.attribute_for("barrier", 2.0) == ""
  assert ex.attribute_for("traffic_cone", 0.0) == ""


def test_round_trip_through_evaluation(tmp_path):
  """GT moved into each sample's LiDAR frame, exported back, scores AP 1 and ~0 TP errors."""
  root = str(tmp_path)
  by_scene = build_dataroot(root, seed=3)
  nusc = NuScenes(version="v1.0-mini", dataroot=root, verbose=False)
  tokens = by_scene["scene-0103"] + by_scene["scene-0916"]
  rng = np.random.default_rng(0)
  names = list(nm.DETECTION_NAMES[::-1])  # a label order unlike the evaluator's
  dets = {}
  for st in tokens:
    sample = nusc.get("sample", st)
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    rows, scores, labels = [], [], []
    for at in sample["anns"]:
      a = nusc.get("sample_annotation", at)
      name = nm.CATEGORY_TO_DETECTION.get(a["category_name"])
      if name is None or a["num_lidar_pts"] + a["num_radar_pts"] == 0:
        continue  # (such GT is filtered; its prediction would be an FP)
      v = nusc.box_velocity(at)
      b = Box(a["translation"], a["size"], Quaternion(a["rotation"]),
              velocity=np.nan_to_num(v))
      b.translate(-np.array(pose["translation"]))
      b.rotate(Quaternion(pose["rotation"]).inverse)
      b.translate(-np.array(cs["translation"]))
      b.rotate(Quaternion(cs["rotation"]).inverse)
      rows.append([*b.center, b.wlh[1], b.wlh[0], b.wlh[2],
                   nm.quaternion_yaw(np.array(b.orientation.elements)), *b.velocity[:2]])
      scores.append(float(rng.uniform()))
      labels.append(names.index(name))
    dets[st] = {"boxes": np.array(rows).reshape(-1, 9), "scores": np.array(scores),
                "labels": np.array(labels, np.int64)}
  sub = ex.detections_to_submission(dets, names, ex.transforms_from_dataroot(root, "v1.0-mini"),
                                    sample_tokens=tokens)
  path = ex.write_submission(sub, str(tmp_path / "sub" / "results.json"))
  s = nm.evaluate_nuscenes(root, "v1.0-mini", "mini_val", path)
  gt = nm.load_nuscenes_gt(root, "v1.0-mini", "mini_val")
  present = set(nm.filter_boxes(gt.gt, nm.DetectionConfig(), gt.bike_racks)["label"].tolist())
  assert len(present) >= 6
  for k in present:
    c = nm.DETECTION_NAMES[k]
    assert s["mean_dist_aps"][c] == pytest.approx(1.0), c
    for m in ("trans_err", "scale_err", "orient_err"):
      e = s["label_tp_errors"][c][m]
      assert np.isnan(e) or e < 1e-6, (c, m, e)


def test_validation_errors():
  eye = (np.eye(4), np.eye(4))
  dets = {"a": {"boxes": np.array([[1, 2, 0, 4, 2, 1.5, 0.3, 1, 0]] * 3, float),
                "scores": np.array([0.5, 0.9, 0.7]), "labels": np.array([0, 0, 1]),
                "mask": np.array([True, True, False])},
          "b": {"boxes": np.zeros((0, 9)), "scores": np.zeros(0), "labels": np.zeros(0, int)}}
  sub = ex.detections_to_submission(dets, ["car", "pedestrian"], {"a": eye, "b": eye})
  assert [b["detection_score"] for b in sub["results"]["a"]] == [0.9, 0.5]
  assert sub["results"]["a"][0]["size"] == [2.0, 4.0, 1.5]
  assert sub["results"]["a"][0]["attribute_name"] == "vehicle.moving"
  assert sub["results"]["b"] == []
  json.dumps(sub)
  with pytest.raises(ValueError, match="missing"):
    ex.validate_submission(sub, ["a", "b", "c"])
  with pytest.raises(ValueError, match="not in the split"):
    ex.validate_submission(sub, ["a"])
  ex.validate_submission(sub, ["a"], exact=False)
  with pytest.raises(ValueError, match="detection names"):
    ex.detections_to_submission(dets, ["Car", "pedestrian"], {"a": eye, "b": eye})
  with pytest.raises(ValueError, match="no detections entry"):
    ex.detections_to_submission(dets, ["car", "pedestrian"], {"a": eye}, sample_tokens=["a", "c"])
  with pytest.raises(ValueError, match="transforms"):
    ex.detections_to_submission(dets, ["car", "pedestrian"], {"b": eye})
  many = {"a": {"boxes": np.tile([[1, 2, 0, 4, 2, 1.5, 0.3, 0, 0]], (600, 1)),
                "scores": np.linspace(0, 1, 600), "labels": np.zeros(600, int)}}
  sub = ex.detections_to_submission(many, ["car"], {"a": eye})
  assert len(sub["results"]["a"]) == 500
  assert min(b["detection_score"] for b in sub["results"]["a"]) == pytest.approx(100 / 599)
  bad = json.loads(json.dumps(sub))
  bad["results"]["a"][0]["detection_score"] = 1
  with pytest.raises(ValueError, match="finite float"):
    ex.validate_submission(bad)
  bad = json.loads(json.dumps(sub))
  del bad["results"]["a"][3]["attribute_name"]
  with pytest.raises(ValueError, match="attribute_name"):
    ex.validate_submission(bad)
  bad = json.loads(json.dumps(sub))
  bad["results"]["a"][3]["size"] = [1.0, 0.0, 1.0]
  with pytest.raises(ValueError, match="> 0"):
    ex.validate_submission(bad)
  batch = ex.from_batch(["a", "b"], np.ones((2, 3, 9)), np.full((2, 3), 0.5),
                        np.zeros((2, 3), int), np.array([[1, 0, 1], [0, 0, 0]], bool))
  assert len(batch["a"]["boxes"]) == 2 and len(batch["b"]["scores"]) == 0
  with pytest.raises(ValueError, match="disagree"):
    ex.from_batch(["a"], np.ones((2, 3, 9)), np.ones((2, 3)), np.ones((2, 3)), np.ones((2, 3)))
  with pytest.raises(ValueError, match="4x4"):
    ex.lidar_boxes_to_global(np.zeros((1, 9)), np.eye(3), np.eye(4))
