"""nuScenes (and the synthetic nuScenes-format set) through nuscenes-devkit -> info records.

An info record (OpenPCDet style) is a plain dict:
  token: sample token; scene_name; timestamp (us)
  lidar_path: absolute path of the LIDAR_TOP key frame (.pcd.bin, float32 x 5)
  sweeps: list of {lidar_path, transform (4, 4) sweep lidar -> key-frame lidar, time_lag (s)},
    the up to max_sweeps - 1 previous sweeps, newest first
  lidar2ego, ego2global: (4, 4) of the key frame (for exporting boxes to the global frame)
  gt_boxes: (N, 9) float32 (x, y, z_centre, dx, dy, dz, yaw, vx, vy) in the key-frame lidar frame
    (dx = length, dy = width; velocity rotated into the lidar frame, NaN -> 0)
  gt_names: (N,) detection class name or "ignore" (general-to-detection mapping)
  num_lidar_pts, num_radar_pts: (N,) int; valid_velocity: (N,) bool
"""

from __future__ import annotations

import json
import os
from typing import Dict, List, Optional, Sequence

import numpy as np

from mambakd_jax.data import io as pio

# OpenPCDet's general -> detection class mapping (`map_name_from_general_to_detection`,
# pcdet/datasets/nuscenes/nuscenes_utils.py).
GENERAL_TO_DETECTION = {
    "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.wheelchair": "ignore", "human.pedestrian.stroller": "ignore",
    "human.pedestrian.personal_mobility": "ignore", "animal": "ignore",
    "vehicle.car": "car", "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus", "vehicle.bus.rigid": "bus", "vehicle.truck": "truck",
    "vehicle.construction": "construction_vehicle", "vehicle.emergency.ambulance": "ignore",
    "vehicle.emergency.police": "ignore", "vehicle.trailer": "trailer",
    "movable_object.barrier": "barrier", "movable_object.trafficcone": "traffic_cone",
    "movable_object.pushable_pullable": "ignore", "movable_object.debris": "ignore",
    "static_object.bicycle_rack": "ignore",
}


def quat_to_matrix(q: Sequence[float]) -> np.ndarray:
  """(3, 3) rotation of a unit quaternion [w, x, y, z]."""
  w, x, y, z = (float(v) for v in q)
  n = np.sqrt(w * w + x * x + y * y + z * z)
  w, x, y, z = w / n, x / n, y / n, z / n
  return np.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def make_transform(rotation_q: Sequence[float], translation: Sequence[float]) -> np.ndarray:
  """(4, 4) homogeneous transform from a [w, x, y, z] quaternion and a translation."""
  t = np.eye(4)
  t[:3, :3] = quat_to_matrix(rotation_q)
  t[:3, 3] = np.asarray(translation, float)
  return t


def _sd_transforms(nusc, sd_rec) -> tuple:
  cs = nusc.get("calibrated_sensor", sd_rec["calibrated_sensor_token"])
  ep = nusc.get("ego_pose", sd_rec["ego_pose_token"])
  return make_transform(cs["rotation"], cs["translation"]), make_transform(ep["rotation"], ep["translation"])


def split_scenes(nusc, split: str, dataroot: Optional[str] = None) -> List[str]:
  """Scene names of a split: the dataroot's splits.json if it has the split, else the official
  `nuscenes.utils.splits` lists ("train"/"val" map to "mini_train"/"mini_val" for v1.0-mini)."""
  root = dataroot or nusc.dataroot
  for p in (os.path.join(root, "splits.json"), os.path.join(root, nusc.version, "splits.json")):
    if os.path.isfile(p):
      with open(p) as f:
        custom = json.load(f)
      if split in custom:
        return list(custom[split])
  from nuscenes.utils import splits as nsplits  # pylint: disable=g-import-not-at-top
  official = nsplits.create_splits_scenes()
  name = split
  if nusc.version.endswith("mini") and split in ("train", "val"):
    name = "mini_" + split
  if name not in official:
    raise ValueError(f"unknown split {split!r} for version {nusc.version}: not in "
                     f"{root}/splits.json and not an official split {sorted(official)}")
  return list(official[name])


def build_infos(nusc, scene_names: Sequence[str], max_sweeps: int = 10,
                progress: bool = False) -> List[Dict]:
  """Info records of every key frame of the given scenes (in scene / time order)."""
  if max_sweeps < 1:
    raise ValueError(f"max_sweeps={max_sweeps} must be >= 1")
  by_name = {s["name"]: s for s in nusc.scene}
  missing = [n for n in scene_names if n not in by_name]
  if missing:
    raise ValueError(f"scenes {missing[:5]} (of {len(missing)}) are not in {nusc.dataroot}/{nusc.version}")
  from nuscenes.utils.data_classes import Box  # pylint: disable=g-import-not-at-top
  from pyquaternion import Quaternion  # pylint: disable=g-import-not-at-top
  from tqdm import tqdm  # pylint: disable=g-import-not-at-top
  tokens = []
  for n in scene_names:
    t = by_name[n]["first_sample_token"]
    while t:
      tokens.append((n, t))
      t = nusc.get("sample", t)["next"]
  infos = []
  for scene_name, st in tqdm(tokens, desc="nuScenes infos", disable=not progress):
    sample = nusc.get("sample", st)
    if "LIDAR_TOP" not in sample["data"]:
      raise ValueError(f"sample {st} of {scene_name} has no LIDAR_TOP key frame "
                       f"(sensors: {sorted(sample['data'])})")
    sd_tok = sample["data"]["LIDAR_TOP"]
    sd = nusc.get("sample_data", sd_tok)
    l2e, e2g = _sd_transforms(nusc, sd)
    g2l = np.linalg.inv(e2g @ l2e)
    sweeps = []
    cur = sd
    while len(sweeps) < max_sweeps - 1 and cur["prev"]:
      cur = nusc.get("sample_data", cur["prev"])
      l2e_s, e2g_s = _sd_transforms(nusc, cur)
      sweeps.append({"lidar_path": os.path.join(nusc.dataroot, cur["filename"]),
                     "transform": g2l @ e2g_s @ l2e_s,
                     "time_lag": (sd["timestamp"] - cur["timestamp"]) * 1e-6})
    boxes, names, nl, nr, vvalid = [], [], [], [], []
    r_g2l = g2l[:3, :3]
    for at in sample["anns"]:
      ann = nusc.get("sample_annotation", at)
      box = Box(ann["translation"], ann["size"], Quaternion(ann["rotation"]))
      c = g2l[:3, :3] @ np.asarray(box.center) + g2l[:3, 3]
      rot = r_g2l @ box.orientation.rotation_matrix
      yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
      v = np.asarray(nusc.box_velocity(at), float)
      ok = bool(np.all(np.isfinite(v[:2])))
      v = np.where(np.isfinite(v), v, 0.0)
      vl = r_g2l @ v
      w, l, h = ann["size"]
      boxes.append([c[0], c[1], c[2], l, w, h, yaw, vl[0], vl[1]])
      names.append(GENERAL_TO_DETECTION.get(ann["category_name"], "ignore"))
      nl.append(ann["num_lidar_pts"])
      nr.append(ann["num_radar_pts"])
      vvalid.append(ok)
    infos.append({
        "token": st, "scene_name": scene_name, "timestamp": sample["timestamp"],
        "lidar_path": os.path.join(nusc.dataroot, sd["filename"]), "sweeps": sweeps,
        "lidar2ego": l2e, "ego2global": e2g,
        "gt_boxes": np.asarray(boxes, np.float32).reshape(-1, 9),
        "gt_names": np.asarray(names, dtype="<U32").reshape(-1),
        "num_lidar_pts": np.asarray(nl, np.int64).reshape(-1),
        "num_radar_pts": np.asarray(nr, np.int64).reshape(-1),
        "valid_velocity": np.asarray(vvalid, bool).reshape(-1)})
  return infos


def load_infos(dataroot: str, version: str, split: str, max_sweeps: int = 10,
               progress: bool = False) -> List[Dict]:
  """Loads the devkit DB and builds the info records of `split`."""
  if not os.path.isdir(os.path.join(dataroot, version)):
    raise ValueError(f"nuScenes tables not found: {os.path.join(dataroot, version)} "
                     f"(dataroot={dataroot!r}, version={version!r})")
  from nuscenes.nuscenes import NuScenes  # pylint: disable=g-import-not-at-top
  nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
  return build_infos(nusc, split_scenes(nusc, split, dataroot), max_sweeps, progress)


def remove_close(points: np.ndarray, radius: float) -> np.ndarray:
  """Drops points within `radius` (xy, m) of the sensor (the ego vehicle's own returns)."""
  keep = np.hypot(points[:, 0], points[:, 1]) >= radius
  return points[keep]


def load_info_points(info: Dict, max_sweeps: Optional[int] = None,
                     ego_radius: float = 1.0) -> np.ndarray:
  """Key frame + sweeps in the key-frame lidar frame -> (N, 5) x, y, z, intensity, time lag (s)."""
  key = pio.load_points(info["lidar_path"], 5)
  parts = [np.concatenate([key[:, :4], np.zeros((len(key), 1), np.float32)], 1)]
  sweeps = info["sweeps"] if max_sweeps is None else info["sweeps"][:max(0, max_sweeps - 1)]
  for sw in sweeps:
    p = remove_close(pio.load_points(sw["lidar_path"], 5), ego_radius)
    t = np.asarray(sw["transform"], np.float64)
    xyz = p[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
    parts.append(np.concatenate([xyz.astype(np.float32), p[:, 3:4],
                                 np.full((len(p), 1), sw["time_lag"], np.float32)], 1))
  return np.concatenate(parts, 0)


def filter_gt(info: Dict, class_names: Sequence[str], min_points: int = 1):
  """GT of the detection classes with >= min_points lidar points (num_lidar_pts < 0 = unknown, kept).

  Returns (boxes (K, 9) float32, labels (K,) int32 indices into class_names, names (K,)).
  """
  names = np.asarray(info["gt_names"]).astype(str)
  cls = {n: i for i, n in enumerate(class_names)}
  npts = np.asarray(info.get("num_lidar_pts", np.full(len(names), -1)))
  keep = np.array([n in cls for n in names], bool).reshape(-1)
  keep &= (npts >= min_points) | (npts < 0)
  boxes = np.asarray(info["gt_boxes"], np.float32).reshape(-1, 9)[keep]
  labels = np.array([cls[n] for n in names[keep]], np.int32).reshape(-1)
  return boxes, labels, names[keep]


# JSON (de)serialisation of info lists, for the workdir cache.
_ARRAY_KEYS = ("lidar2ego", "ego2global", "gt_boxes", "gt_names", "num_lidar_pts", "num_radar_pts",
               "valid_velocity")


def infos_to_json(infos: List[Dict]) -> list:
  out = []
  for inf in infos:
    d = dict(inf)
    for k in _ARRAY_KEYS:
      if k in d:
        d[k] = np.asarray(d[k]).tolist()
    d["sweeps"] = [{"lidar_path": s["lidar_path"], "transform": np.asarray(s["transform"]).tolist(),
                    "time_lag": float(s["time_lag"])} for s in inf["sweeps"]]
    out.append(d)
  return out


def infos_from_json(rows: list) -> List[Dict]:
  out = []
  for r in rows:
    d = dict(r)
    d["lidar2ego"] = np.asarray(d.get("lidar2ego", np.eye(4)), float)
    d["ego2global"] = np.asarray(d.get("ego2global", np.eye(4)), float)
    d["gt_boxes"] = np.asarray(d["gt_boxes"], np.float32).reshape(-1, 9)
    d["gt_names"] = np.asarray(d["gt_names"], dtype="<U32").reshape(-1)
    for k, dt in (("num_lidar_pts", np.int64), ("num_radar_pts", np.int64), ("valid_velocity", bool)):
      if k in d:
        d[k] = np.asarray(d[k], dt).reshape(-1)
    d["sweeps"] = [{"lidar_path": s["lidar_path"], "transform": np.asarray(s["transform"], float),
                    "time_lag": float(s["time_lag"])} for s in r["sweeps"]]
    out.append(d)
  return out
