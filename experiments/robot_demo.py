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

    python experiments/robot_demo.py --model WORKDIR_OR_ARTIFACT --walk 30 --plot stop.png

`--walk N` instead runs a synthetic walking sequence of the Livox-Legged-like world
(`mambakd_jax.data.livox_world`, robot frame = the model's frame, x forward) of N frames at
`--walk-dt` s (default 1/3 s: the ~3 Hz of the paper's onboard deployment): the first scene of
`--walk-seed` in which a pedestrian enters the corridor. Per frame it compares the stop decision
from the detections with the one from the true pedestrian boxes (every pedestrian of the world,
seen or occluded) and reports the precision / recall of "stop", the latency per frame and a plot.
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


def world_settings(metadata: Dict[str, Any]) -> Dict[str, float]:
  """Place radius and objects per scene of the Livox world the detector's config trains on
  (config.data.livox_world of its config and scale), else the world's own defaults."""
  out = {"place_radius": 35.0, "objects_per_scene": 10.0}
  try:
    cfg = common.load_config(str(metadata.get("config_name", "")), str(metadata.get("scale", "")))
    w = cfg.data.livox_world
    out = {"place_radius": float(w.place_radius), "objects_per_scene": float(w.objects_per_scene)}
  except (AttributeError, KeyError, ValueError, OSError, ImportError):
    pass
  return out


def find_walk_scene(seed: int, frames: int, dt: float, corridor, sensors: int, pps: int,
                    label_range, place_radius: float = 35.0, objects_per_scene: float = 10.0,
                    max_tries: int = 40) -> List[Dict[str, Any]]:
  """Frames of the first scene (index 0, 1, ...) where a pedestrian is in the corridor in some but
  not all frames (scenes are cheap to screen: only the object boxes, no ray casting)."""
  from mambakd_jax.data import livox_world as lw
  rig = lw.make_rig(seed, sensors)
  for idx in range(max_tries):
    rng = np.random.default_rng([seed, idx])
    scene = lw.make_scene(rng, max(1, int(rng.poisson(objects_per_scene))), place_radius, (frames - 1) * dt)
    ped = np.array([n == "Pedestrian" for n in scene.objs.names])
    n_stop = 0
    for k in range(frames):
      tm = k * dt + lw.FRAME_TIME / 2
      p, _, yaw = lw._pose(tm, scene.speed, scene.wobble)  # pylint: disable=protected-access
      b = scene.boxes_at(tm)[ped]
      rel = (b[:, :3] - p) @ lw.syn.rotz(-yaw).T
      boxes = np.c_[rel, b[:, 3:6], b[:, 6] - yaw]
      n_stop += safety.check_corridor(boxes, np.zeros(len(boxes), np.int64), ["Pedestrian"], corridor,
                                      classes=("Pedestrian",)).in_path
    if 0 < n_stop < frames and scene.speed > 0.2:
      return lw.simulate_scene(seed, idx, frames=frames, frame_dt=dt, rig=rig, place_radius=place_radius,
                               objects_per_scene=objects_per_scene, points_per_second=pps, label_range=label_range,
                               min_points=3)
  raise RuntimeError(f"no walking scene with a pedestrian entering the corridor in {max_tries} tries")


def walk(det, a, corridor, classes, untrained: bool) -> int:
  """The walking-sequence demo (module docstring)."""
  r = det.point_cloud_range
  world = world_settings(det.metadata)
  frames = find_walk_scene(a.walk_seed, a.walk, a.walk_dt, corridor, a.walk_sensors, a.walk_pps,
                           (r[0], r[1], r[3], r[4]), **world)
  det_classes = tuple(c for c in classes if c.lower() in {n.lower() for n in det.class_names})
  print(f"walking sequence: scene {frames[0]['id'][:4]} ({frames[0]['layout']}, robot "
        f"{frames[0]['speed']:.2f} m/s), {len(frames)} frames every {a.walk_dt:.3f} s, objects placed within "
        f"{world['place_radius']:g} m")
  print(f"{'frame':<9} {'t (s)':>6} {'points':>7} {'ms':>7} {'dets':>5} {'stop(det)':>9} {'stop(GT)':>8}")
  rows = []
  for f in frames:
    out = det(f["points"], a.score_thresh, intensity_scale=1.0)
    boxes, names, _ = f["objects"]
    lab = np.array([0 if n.lower() in {c.lower() for c in classes} else 1 for n in names], np.int64)
    gt = safety.check_corridor(boxes.reshape(-1, 7), lab, ["Pedestrian", "other"], corridor,
                               classes=("Pedestrian",)).in_path
    rep = safety.check_corridor(out["boxes"], out["labels"], det.class_names, corridor, out["scores"],
                                classes=det_classes, score_thresh=a.score_thresh)
    rows.append({"frame": f["id"], "time": f["time"], "points": int(len(f["points"])),
                 "latency_ms": float(det.last_timing["total_ms"]), "detections": int(len(out["scores"])),
                 "stop_detections": bool(rep.in_path), "stop_gt": bool(gt),
                 "nearest_detection_m": rep.nearest_distance})
    x = rows[-1]
    print(f"{x['frame']:<9} {x['time']:>6.2f} {x['points']:>7} {x['latency_ms']:>7.1f} {x['detections']:>5} "
          f"{str(x['stop_detections']):>9} {str(x['stop_gt']):>8}")
  d = np.array([x["stop_detections"] for x in rows])
  g = np.array([x["stop_gt"] for x in rows])
  tp, fp, fn = int((d & g).sum()), int((d & ~g).sum()), int((~d & g).sum())
  prec = tp / (tp + fp) if tp + fp else float("nan")
  rec = tp / (tp + fn) if tp + fn else float("nan")
  lat = [x["latency_ms"] for x in rows]
  # The first call compiles nothing (the detector is warm) but the median is the steady-state number.
  print(f"stop: precision {prec:.3f}, recall {rec:.3f} (TP {tp}, FP {fp}, FN {fn}, frames {len(rows)}); "
        f"latency median {np.median(lat):.1f} ms" + ("  [UNTRAINED weights]" if untrained else ""))
  summary = {"precision": prec, "recall": rec, "tp": tp, "fp": fp, "fn": fn,
             "median_latency_ms": float(np.median(lat)), "untrained": untrained}
  if a.plot:
    from mambakd_jax.eval.plots import stop_timeline_plot
    stop_timeline_plot([x["time"] for x in rows], g, d, lat, a.plot,
                       title=f"Stop for pedestrians: precision {prec:.2f}, recall {rec:.2f}")
    print(f"plot: {a.plot}")
  if a.out:
    with open(a.out, "w") as f:
      json.dump({"machine": common.machine(), "date": common.now(), "walk": summary, "frames": rows},
                f, indent=2, default=str)
  return 0


def main(argv: Optional[List[str]] = None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--model", help="exported artifact dir or training workdir")
  p.add_argument("--random-init", metavar="CONFIG", help="export an untrained configs/<CONFIG>.py instead")
  p.add_argument("--scale", default="demo", help="config scale for --random-init")
  p.add_argument("--data", default=common.SHARED_DATA)
  p.add_argument("--corridor-width", type=float, default=1.5)
  p.add_argument("--corridor-length", type=float, default=8.0)
  p.add_argument("--classes", default="pedestrian", help="comma list of classes that stop the robot")
  p.add_argument("--score-thresh", type=float, default=None,
                 help="keep detections scoring at least this (default: the detector's best-F1 threshold of the "
                      "stop classes on its validation split, from the artifact's metadata, else 0.3)")
  p.add_argument("--repeats", type=int, default=5, help="timed runs per frame (after the warm-up)")
  p.add_argument("--out", help="write the per-frame results as JSON here")
  p.add_argument("--walk", type=int, default=0, metavar="N",
                 help="run an N-frame walking sequence of the Livox-Legged-like world instead")
  p.add_argument("--walk-dt", type=float, default=1 / 3, help="seconds between walking frames")
  p.add_argument("--walk-seed", type=int, default=0)
  p.add_argument("--walk-sensors", type=int, default=3)
  p.add_argument("--walk-pps", type=int, default=200_000, help="points per second per sensor")
  p.add_argument("--plot", help="walking sequence: write the per-frame decision / latency plot here")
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
  if a.score_thresh is None:
    a.score_thresh = det.score_threshold(det_classes)
    known = [c for c in det_classes if c.lower() in {k.lower() for k in det.operating_points}]
    src = f"the validation best-F1 of {','.join(known)}" if known else "no operating point in the artifact: default"
  else:
    src = "--score-thresh"
  print(f"machine: {common.machine()}")
  print(f"detector: {det.metadata.get('config_name', '?')} ({det.metadata.get('scale', '?')}), "
        f"range {det.point_cloud_range}, max points {det.max_points}, classes {det.class_names}"
        + ("  [UNTRAINED weights: detections are meaningless, latency only]" if untrained else ""))
  print(f"corridor: {corridor.width} m wide, {corridor.length} m long; stop classes {classes}; "
        f"score threshold {a.score_thresh:.3f} ({src})")
  if a.walk:
    return walk(det, a, corridor, classes, untrained)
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
  from mambakd_jax.hostmem import reexec_with_malloc_tunables
  reexec_with_malloc_tunables()
  sys.exit(main())
