"""The custom-data pipeline end to end at tiny scale: the Livox-Legged-like world as the `livox`
scale's default data -> `--mode train` (a few steps, validation with the Livox AP) -> `--mode eval`
-> per-class AP of Car / Pedestrian / Motorcyclist, and the validation curves on one plot."""

import json
import os

import numpy as np
import pytest

from mambakd_jax.config import LIVOX_CLASSES, make_config


def tiny_livox_config():
  """`make_config("livox")` (custom data, 3 classes, the embedded world) with the tiny model,
  schedule and grid of scale "tiny" and a small world (3 scenes of 2 frames, 2 sensors). For a
  tiny `pipeline.run` (teacher from configs/teacher.py:tiny) also set `.scale = "tiny"`."""
  c = make_config("livox", name="tiny_livox")
  t = make_config("tiny")
  c.model, c.train = t.model, t.train
  c.train.steps, c.train.ckpt_every_steps = 2, 2   # one epoch of the 4 training frames
  for k in ("point_cloud_range", "voxel_size", "max_points", "max_voxels", "max_boxes"):
    c.data[k] = t.data[k]
  if "capacity_buckets" in c.data:
    c.data.capacity_buckets = []
  c.data.num_workers = 0
  # The CenterPoint baseline's detector (configs/centerpoint.py: sparse convs + CenterHead): what is
  # tested here is the data / evaluation path, and its train step compiles ~2x faster than the
  # Mamba detector's and fits the persistent compilation cache (re-runs load it).
  c.model.backbone3d.type, c.model.head.type = "sparse_conv", "center"
  c.data.augment.gt_sampling = False
  c.eval.latency_runs, c.eval.latency_warmup = 1, 1
  for k, v in dict(scenes=3, frames_per_scene=2, test_scenes=1, sensors=2, points_per_second=60_000,
                   place_radius=11.0, objects_per_scene=8, workers=1).items():
    c.data.livox_world[k] = v
  return c


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  from mambakd_jax import main
  c = tiny_livox_config()
  wd = str(tmp_path_factory.mktemp("livox_run"))
  res = main.mode_train(c, wd)
  return c, wd, res


def test_train_then_eval_livox_ap(trained):
  from mambakd_jax import main
  c, wd, res = trained
  assert res["steps_run"] == int(c.train.steps)
  assert res["metric"] == "livox_ap@2m"
  assert list(res["per_class_ap"]) == ["Car", "Pedestrian", "Motorcyclist"]
  assert all(0.0 <= v <= 1.0 for v in res["per_class_ap"].values())
  assert res["mAP"] == pytest.approx(np.mean(list(res["per_class_ap"].values())))
  assert res["num_samples"] == 2 and sum(res["num_gt"].values()) > 0
  # The final validation of the loop is the cached evaluation, recorded in the history.
  with open(os.path.join(wd, "train", "eval.json")) as f:
    assert json.load(f)["metrics"]["mAP"] == res["mAP"]
  rows = [json.loads(l) for l in open(os.path.join(wd, "train", "metrics.jsonl"))]
  assert any("mAP" in r for r in rows)
  assert os.path.isfile(os.path.join(wd, "train", "val_curve.png"))
  ev = main.mode_eval(c, wd)
  assert ev["per_class_ap"] == res["per_class_ap"] and ev["mAP"] == res["mAP"]
  assert set(ev["num_gt"]) == set(LIVOX_CLASSES)


def test_evaluate_custom_with_oracle_forward(tmp_path, monkeypatch):
  """pipeline.evaluate on custom data with a stand-in forward that returns the batch's GT boxes (no
  model): AP 1 for every class with GT; shifted 2.5 m (beyond the 2 m threshold) AP 0. Checks the
  token / GT alignment, the class order and the GT range filter of evaluate_custom."""
  from mambakd_jax import pipeline
  from mambakd_jax.data.pipeline import make_dataset
  from mambakd_jax.models.heads.common import Detections
  c = tiny_livox_config()
  c.data.livox_world.test_scenes = 2
  val = make_dataset(c, "test", False, workdir=str(tmp_path), progress=False)
  shift = {"dx": 0.0}

  def oracle(variables, batch):
    b = np.array(batch["gt_boxes"], np.float32)
    b[..., 0] += shift["dx"]
    m = np.asarray(batch["gt_mask"])
    return Detections(b, np.where(m, 0.9, 0.0).astype(np.float32),
                      np.where(m, batch["gt_labels"], -1), m)
  monkeypatch.setattr(pipeline, "forward_fn", lambda config: oracle)
  # A car outside the grid (x = 20 m > 12.8 m): not in the batches, so not counted as a miss.
  info = val.infos[0]
  info["gt_boxes"] = np.r_[info["gt_boxes"], [[20.0, 0, -0.2, 4, 2, 1.5, 0, 0, 0]]].astype(np.float32)
  info["gt_names"] = np.r_[info["gt_names"], ["Car"]]
  info["num_lidar_pts"] = np.r_[info["num_lidar_pts"], [-1]]
  r = pipeline.evaluate(c, {}, val)
  n_gt = r["num_gt"]
  assert r["num_samples"] == 4 and n_gt["Car"] > 0 and n_gt["Pedestrian"] > 0
  assert r["per_class_ap"] == pytest.approx({k: (1.0 if n_gt[k] else 0.0)
                                             for k in ("Car", "Pedestrian", "Motorcyclist")})
  assert list(r["per_class_ap"]) == ["Car", "Pedestrian", "Motorcyclist"]   # the paper's order
  shift["dx"] = 2.5
  assert pipeline.evaluate(c, {}, val)["mAP"] == 0.0
  assert pipeline.evaluate(c, {}, val, max_samples=1)["num_samples"] == 1


def test_validation_curves_and_livox_table(tmp_path):
  from mambakd_jax import pipeline
  hist = {"teacher": [{"epoch": 1, "mAP": 0.1}, {"epoch": 2, "mAP": 0.3}],
          "student_h": [{"epoch": 1, "mAP": 0.05}, {"epoch": 2, "mAP": 0.2}],
          "student_h+KD": [{"epoch": 1, "mAP": 0.12}, {"epoch": 2, "mAP": 0.35}],
          "loaded": []}
  p = pipeline.validation_curves(hist, str(tmp_path / "curve.png"), custom=True)
  assert p and os.path.getsize(p) > 10_000
  assert pipeline.validation_curves({"t": []}, str(tmp_path / "none.png")) is None
  from mambakd_jax.eval import plots
  seen = []
  orig = plots.plot_validation_curve
  try:   # histories of different lengths (a shipped teacher's own schedule): the legend names each length
    plots.plot_validation_curve = lambda runs, path, title: seen.append(sorted(runs)) or path
    pipeline.validation_curves({"teacher": hist["teacher"] + [{"epoch": 5, "mAP": 0.4}], "student_h": hist["student_h"]},
                               str(tmp_path / "mixed.png"))
    pipeline.validation_curves(hist, str(tmp_path / "same.png"))
  finally:
    plots.plot_validation_curve = orig
  assert seen == [["student_h (2 epochs)", "teacher (5 epochs)"], ["student_h", "student_h+KD", "teacher"]]
  q = plots.stop_timeline_plot([0, 1 / 3, 2 / 3], [False, True, True], [False, False, True],
                               [300.0, 310.0, 305.0], str(tmp_path / "stop.png"))
  assert os.path.getsize(q) > 10_000
  with pytest.raises(ValueError, match="equal"):
    plots.stop_timeline_plot([0, 1], [True], [True], [1.0], str(tmp_path / "bad.png"))
  rows = {"teacher": {"name": "teacher", "mAP": 0.5, "latency_ms": 30.0,
                      "per_class_ap": {"Car": 0.9, "Pedestrian": 0.4, "Motorcyclist": 0.2}},
          "student_kd": {"name": "student_h+KD", "mAP": 0.6, "latency_ms": 12.0,
                         "per_class_ap": {"Car": 0.95, "Pedestrian": 0.5, "Motorcyclist": 0.35}}}
  t = pipeline.livox_rows_table(rows).splitlines()
  assert t[0].startswith("| Method | Latency (ms) | Car (%) | Pedestrian (%) | Motorcyclist (%)")
  assert t[3] == "| student_h+KD | **12** | **95.00** | **50.00** | **35.00** | **60.00** |"


def test_robot_demo_walking_sequence(tmp_path):
  """experiments/robot_demo.py --walk with a stand-in exported detector (tests/test_deploy.py): per
  frame stop decisions vs the true pedestrians, precision / recall, latency and the plot."""
  import sys
  from test_deploy import MD, _cloud, _inputs, _predict_fn, _variables
  from mambakd_jax.deploy import export as dexp
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  sys.path.insert(0, os.path.join(root, "experiments"))
  import robot_demo
  art = str(tmp_path / "artifact")
  dexp.export_predict_fn(_predict_fn(_variables(_inputs(_cloud()))), dict(MD), art)
  out, png = str(tmp_path / "walk.json"), str(tmp_path / "walk.png")
  assert robot_demo.main(["--model", art, "--walk", "8", "--walk-sensors", "1", "--walk-pps", "50000",
                          "--score-thresh", "0.0", "--out", out, "--plot", png]) == 0
  res = json.load(open(out))
  frames, w = res["frames"], res["walk"]
  assert len(frames) == 8 and 0 < sum(f["stop_gt"] for f in frames) < 8   # a pedestrian enters the path
  assert all(f["latency_ms"] > 0 for f in frames)
  d = np.array([f["stop_detections"] for f in frames])
  g = np.array([f["stop_gt"] for f in frames])
  assert (w["tp"], w["fp"], w["fn"]) == (int((d & g).sum()), int((d & ~g).sum()), int((~d & g).sum()))
  assert os.path.getsize(png) > 10_000
  # The walk places objects as the detector's own training world does (its config and scale).
  from mambakd_jax.pipeline import load_config_file
  w_cfg = load_config_file("student_h", "livox").data.livox_world
  assert robot_demo.world_settings({"config_name": "student_h", "scale": "livox"}) == {
      "place_radius": w_cfg.place_radius, "objects_per_scene": w_cfg.objects_per_scene}
  assert robot_demo.world_settings(MD)["place_radius"] == 35.0   # not a livox config: the world's default
