"""Robot demo: the deployed detector + the pedestrian-in-path stop check on real LiDAR frames.

    python experiments/robot_demo.py --model WORKDIR_OR_ARTIFACT [--data tests/data]
    python experiments/robot_demo.py --random-init student_h --scale demo   # latency only

Runs `mambakd_jax.deploy.Detector` (batch 1, warm compiled) on the nuScenes key frame
(.pcd.bin), the KITTI frame (.bin) and the Livox frame (.csv) of `tests/data/`, applies the
forward-corridor check (`deploy.safety`) to the detections and, where the frame has annotations,
to its ground-truth boxes too, and prints the per-frame latency. With `--random-init` the
detector has untrained weights: its detections are meaningless and only the latency counts (the
output says so). Frames are mapped to a robot frame with x forward (nuScenes LIDAR_TOP has y
forward, so it is rotated by -90 degrees).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

from mambakd_jax.data.io import load_points  # noqa: E402
from mambakd_jax.deploy import Detector  # noqa: E402
from mambakd_jax.deploy import safety  # noqa: E402

NUSC_FRAME = "mmdet3d_demo_nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
FRAMES = (
    # (name, file, annotations json, sensor->robot yaw, intensity scale to [0, 1])
    ("nuscenes", NUSC_FRAME, "mmdet3d_demo_nuscenes/gt_boxes_lidar.json", -math.pi / 2, 1 / 255.0),
    ("kitti", "mmdet3d_demo_kitti/000008.bin", "mmdet3d_demo_kitti/gt_boxes_lidar.json", 0.0, 1.0),
    ("livox", "livox_detection/test_data.csv", None, 0.0, 1 / 255.0),
)
KITTI_NAMES = {0: "pedestrian", 1: "bicycle", 2: "car", 3: "car", 4: "truck", 5: "pedestrian"}


def load_gt(path: str) -> Optional[Dict[str, Any]]:
  """GT boxes (N, 7) with z = centre and lower-case class names, from the JSON copies in tests/data."""
  with open(path) as f:
    d = json.load(f)
  boxes, names = [], []
  for b in d["boxes"]:
    if "bbox_3d" in b:                               # nuScenes: z is the gravity centre
      if not b.get("valid", True) or b.get("label", 0) < 0:
        continue
      boxes.append(b["bbox_3d"])
      names.append(str(b["name"]).lower())
    else:                                            # KITTI: z is the box bottom
      if b["label"] not in KITTI_NAMES:
        continue
      x = list(b["bbox_3d_lidar"])
      x[2] += x[5] / 2
      boxes.append(x)
      names.append(KITTI_NAMES[b["label"]])
  return {"boxes": np.asarray(boxes, np.float64).reshape(-1, 7), "names": names}


def random_init_artifact(config_name: str, scale: str, out_dir: str) -> str:
  """Exports an untrained detector (latency measurements only)."""
  import jax
  from mambakd_jax.deploy import export as dexp
  from mambakd_jax.deploy.detector import prepare_inputs
  from mambakd_jax.models import detector as det
  cfg = common.load_config(config_name, scale)
  d = cfg.data
  pts = np.random.default_rng(0).uniform(d.point_cloud_range[:3], d.point_cloud_range[3:], (2000, 3))
  pts = np.concatenate([pts, np.zeros((2000, d.num_point_features - 3))], 1).astype(np.float32)
  inp = prepare_inputs(pts, d.point_cloud_range, d.voxel_size, d.max_points, d.max_voxels, d.num_point_features)
  batch = dexp.make_batch(*(inp[k] for k in dexp.INPUT_NAMES), max_boxes=d.max_boxes)
  variables = det.init_detector(cfg, jax.random.PRNGKey(0), {k: np.asarray(v) for k, v in batch.items()})
  return dexp.export_detector(cfg, variables, out_dir, random_init=True)


def main(argv: Optional[List[str]] = None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--model", help="exported artifact dir or training workdir")
  p.add_argument("--random-init", metavar="CONFIG", help="export an untrained configs/<CONFIG>.py instead")
  p.add_argument("--scale", default="demo", help="config scale for --random-init")
  p.add_argument("--data", default=common.SHARED_DATA)
  p.add_argument("--corridor-width", type=float, default=1.5)
  p.add_argument("--corridor-length", type=float, default=8.0)
  p.add_argument("--classes", default="pedestrian", help="comma list of classes that stop the robot")
  p.add_argument("--score-thresh", type=float, default=0.3)
  p.add_argument("--repeats", type=int, default=5, help="timed runs per frame (after the warm-up)")
  p.add_argument("--out", help="write the per-frame results as JSON here")
  a = p.parse_args(argv)
  if bool(a.model) == bool(a.random_init):
    p.error("give exactly one of --model or --random-init")
  if a.model:
    det = Detector.load(a.model)
    untrained = bool(det.metadata.get("random_init", False))
  else:
    art = random_init_artifact(a.random_init, a.scale, tempfile.mkdtemp(prefix="robot_demo_"))
    det = Detector.load(art)
    untrained = True
  classes = tuple(c.strip() for c in a.classes.split(",") if c.strip())
  det_classes = tuple(c for c in classes if c.lower() in {n.lower() for n in det.class_names})
  corridor = safety.Corridor(a.corridor_width, a.corridor_length)
  print(f"machine: {common.machine()}")
  print(f"detector: {det.metadata.get('config_name', '?')} ({det.metadata.get('scale', '?')}), "
        f"range {det.point_cloud_range}, max points {det.max_points}, classes {det.class_names}"
        + ("  [UNTRAINED weights: detections are meaningless, latency only]" if untrained else ""))
  print(f"corridor: {corridor.width} m wide, {corridor.length} m long; stop classes {classes}")
  header = f"{'frame':<9} {'points':>7} {'in range':>8} {'first ms':>9} {'median ms':>9} {'dets':>5} {'stop(det)':>9} {'stop(GT)':>8} {'GT hits':>7}"
  print(header)
  results = []
  for name, rel, gt_rel, yaw, iscale in FRAMES:
    path = os.path.join(a.data, rel)
    if not os.path.isfile(path):
      print(f"{name:<9} missing {path}")
      continue
    pts = load_points(path)
    t0 = time.perf_counter()
    out = det(pts, a.score_thresh, intensity_scale=iscale)
    first = 1e3 * (time.perf_counter() - t0)
    times = []
    for _ in range(max(1, a.repeats)):
      out = det(pts, a.score_thresh, intensity_scale=iscale)
      times.append(det.last_timing["total_ms"])
    to_robot = safety.yaw_transform(yaw)
    rep = safety.check_corridor(out["boxes"], out["labels"], det.class_names, corridor, out["scores"],
                                classes=det_classes, score_thresh=a.score_thresh, sensor_to_robot=to_robot)
    gt_rep = None
    if gt_rel and os.path.isfile(os.path.join(a.data, gt_rel)):
      gt = load_gt(os.path.join(a.data, gt_rel))
      names = sorted(set(gt["names"]) | {c.lower() for c in classes})
      labels = np.array([names.index(n) for n in gt["names"]], np.int64)
      gt_rep = safety.check_corridor(gt["boxes"], labels, names, corridor, classes=classes,
                                     sensor_to_robot=to_robot)
    row = {"frame": name, "file": rel, "points": int(pts.shape[0]), "points_in_range": out["num_points"],
           "first_ms": first, "median_ms": float(np.median(times)), "min_ms": float(np.min(times)),
           "detections": int(len(out["scores"])), "stop_detections": rep.in_path,
           "nearest_detection_m": rep.nearest_distance,
           "stop_gt": None if gt_rep is None else gt_rep.in_path,
           "gt_hits": None if gt_rep is None else gt_rep.hit_classes,
           "nearest_gt_m": None if gt_rep is None else gt_rep.nearest_distance,
           "timing": det.last_timing, "untrained": untrained}
    results.append(row)
    gts = "-" if gt_rep is None else str(gt_rep.in_path)
    nh = "-" if gt_rep is None else str(len(gt_rep.hit_classes))
    print(f"{name:<9} {row['points']:>7} {row['points_in_range']:>8} {first:>9.1f} {row['median_ms']:>9.1f} "
          f"{row['detections']:>5} {str(rep.in_path):>9} {gts:>8} {nh:>7}")
  if a.out:
    with open(a.out, "w") as f:
      json.dump({"machine": common.machine(), "date": common.now(), "frames": results}, f, indent=2,
                default=str)
  return 0


if __name__ == "__main__":
  sys.exit(main())
