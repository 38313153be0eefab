"""A procedural LiDAR world that writes a real nuScenes-format dataroot (the embedded default set).

Each scene is a straight road in a random global placement: a flat ground plane (z = 0), clutter
(walls, buildings, poles; never annotated) and objects of the 10 nuScenes detection classes with
nuScenes-like sizes, headings and velocities. Objects keep their identity across the samples of a
scene and move with constant velocity. The ego drives along the road; a simulated spinning
multi-beam LiDAR (elevations -30..+10 deg) casts rays against oriented boxes (slab test) and the
ground, keeps the nearest hit (occlusion), drops returns with a range-dependent probability, adds
range noise and an intensity from a per-material reflectivity and the incidence angle. Each sweep
is an instantaneous snapshot at its own time and ego pose (no rolling-shutter skew).

Output layout under `out`:
  <version>/*.json              the 13 devkit tables (+ <version>/splits.json for the devkit eval)
  maps/<token>.png              a tiny map raster (the devkit asserts that map files exist)
  samples/LIDAR_TOP/*.pcd.bin   key frames, float32 x 5 (x, y, z, intensity, ring) in the lidar frame
  sweeps/LIDAR_TOP/*.pcd.bin    the non-key sweeps before each key frame
  splits.json                   {"train": [scene names], "val": [scene names]}
  custom/                       the same key frames in the custom format (see data/custom.py)

Key frames are 0.5 s apart (2 Hz), sweeps 0.05 s apart (20 Hz), as in nuScenes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from mambakd_jax.data import io as pio

VERSION = "v1.0-synthetic"
KEY_DT = 0.5
SWEEP_DT = 0.05
LIDAR_HEIGHT = 1.84
LIDAR_FORWARD = 0.94

# detection name -> (nuScenes category, mean size (w, l, h) from nuScenes statistics, weight,
#                    probability of moving, speed range m/s, reflectivity 0..255)
CLASS_SPECS: Dict[str, Tuple[str, Tuple[float, float, float], float, float, Tuple[float, float], float]] = {
    "car": ("vehicle.car", (1.95, 4.62, 1.73), 0.30, 0.5, (3.0, 12.0), 60.0),
    "truck": ("vehicle.truck", (2.51, 6.93, 2.84), 0.08, 0.4, (2.0, 9.0), 50.0),
    "construction_vehicle": ("vehicle.construction", (2.85, 6.37, 3.19), 0.05, 0.1, (0.5, 2.0), 70.0),
    "bus": ("vehicle.bus.rigid", (2.94, 10.5, 3.47), 0.04, 0.5, (2.0, 8.0), 55.0),
    "trailer": ("vehicle.trailer", (2.90, 12.29, 3.87), 0.04, 0.3, (2.0, 7.0), 45.0),
    "barrier": ("movable_object.barrier", (2.53, 0.50, 0.98), 0.10, 0.0, (0.0, 0.0), 90.0),
    "motorcycle": ("vehicle.motorcycle", (0.77, 2.11, 1.47), 0.06, 0.5, (2.0, 9.0), 40.0),
    "bicycle": ("vehicle.bicycle", (0.60, 1.70, 1.28), 0.06, 0.5, (1.5, 5.0), 35.0),
    "pedestrian": ("human.pedestrian.adult", (0.67, 0.73, 1.77), 0.20, 0.6, (0.5, 1.8), 30.0),
    "traffic_cone": ("movable_object.trafficcone", (0.41, 0.41, 1.07), 0.07, 0.0, (0.0, 0.0), 140.0),
}
# Objects of a category the detection classes ignore (tests the general-to-detection mapping).
IGNORED_SPEC = ("movable_object.pushable_pullable", (0.6, 0.8, 1.0), 50.0)
GROUND_REFLECTIVITY = 12.0
CLUTTER_REFLECTIVITY = 25.0

CATEGORIES = (
    "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.wheelchair",
    "human.pedestrian.stroller", "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer", "human.pedestrian.construction_worker", "animal",
    "vehicle.car", "vehicle.motorcycle", "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid",
    "vehicle.truck", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.trailer", "movable_object.barrier",
    "movable_object.trafficcone", "movable_object.pushable_pullable", "movable_object.debris",
    "static_object.bicycle_rack",
)
ATTRIBUTES = (
    "vehicle.moving", "vehicle.parked", "vehicle.stopped", "cycle.with_rider",
    "cycle.without_rider", "pedestrian.moving", "pedestrian.standing",
    "pedestrian.sitting_lying_down",
)
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))


def token(*parts) -> str:
  """A deterministic 32-hex token (nuScenes style) from its parts."""
  return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def yaw_quat(yaw: float) -> List[float]:
  """Quaternion [w, x, y, z] of a rotation by `yaw` about +z."""
  return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def rotz(yaw: float) -> np.ndarray:
  c, s = np.cos(yaw), np.sin(yaw)
  return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class SceneObjects:
  """All objects of one scene (road frame at t = 0, constant velocity).

  pos0: (K, 2) xy at scene time 0; yaw: (K,); vel: (K, 2); size: (K, 3) as (l, w, h);
  names: K detection names ("" for the ignored category); annotated: (K,) bool (False = clutter);
  refl: (K,) reflectivity.
  """

  pos0: np.ndarray
  yaw: np.ndarray
  vel: np.ndarray
  size: np.ndarray
  names: List[str]
  annotated: np.ndarray
  refl: np.ndarray

  def boxes_at(self, t: float) -> np.ndarray:
    """(K, 7) boxes (x, y, z_centre, l, w, h, yaw) in the road frame at scene time t."""
    xy = self.pos0 + self.vel * t
    z = self.size[:, 2] / 2.0
    return np.concatenate([xy, z[:, None], self.size, self.yaw[:, None]], axis=1)


def _ego_pose(t: float, speed: float, wobble: float) -> Tuple[np.ndarray, float]:
  """Ego position (3,) and yaw in the road frame at scene time t."""
  x = speed * t
  y = wobble * np.sin(0.4 * t)
  dx, dy = speed, wobble * 0.4 * np.cos(0.4 * t)
  yaw = float(np.arctan2(dy, dx)) if speed > 0.5 else 0.03 * np.sin(0.5 * t)
  return np.array([x, y, 0.0]), yaw


def _collides(p0, v, l, w, heading, pos, vel, size, yaw, t0, t1, margin=0.4) -> bool:
  """True when the new box (p0 + v t, l x w, heading) overlaps a placed one at some t in [t0, t1]
  (BEV rectangles enlarged by `margin`, checked every <= 0.25 s)."""
  if not pos:
    return False
  from mambakd_jax.data.augment import bev_overlap  # pylint: disable=g-import-not-at-top
  pp, vv, ss, yy = np.asarray(pos), np.asarray(vel), np.asarray(size), np.asarray(yaw)
  # Bounding-circle prefilter: only pairs whose circles ever come close need the rectangle test.
  dp, dv = pp - p0, vv - v
  dvv = np.sum(dv * dv, -1)
  ts = np.clip(np.where(dvv > 1e-9, -np.sum(dp * dv, -1) / np.maximum(dvv, 1e-9), t0), t0, t1)
  dmin = np.linalg.norm(dp + dv * ts[:, None], axis=-1)
  near = dmin < 0.5 * np.hypot(l, w) + 0.5 * np.hypot(ss[:, 0], ss[:, 1]) + 2 * margin
  if not near.any():
    return False
  pp, vv, ss, yy = pp[near], vv[near], ss[near], yy[near]
  steps = max(2, int(np.ceil((t1 - t0) / 0.25)) + 1)
  moving = np.any(v != 0) or np.any(vv != 0)
  for t in (np.linspace(t0, t1, steps) if moving else [t0]):
    a = np.array([[*(p0 + v * t), l + 2 * margin, w + 2 * margin, heading]])
    b = np.concatenate([pp + vv * t, ss[:, :2] + 2 * margin, yy[:, None]], 1)
    if bev_overlap(a[:, [0, 1, 0, 2, 3, 3, 4]] * [1, 1, 0, 1, 1, 1, 1],
                   b[:, [0, 1, 0, 2, 3, 3, 4]] * [1, 1, 0, 1, 1, 1, 1]).any():
      return True
  return False


def make_scene_objects(rng: np.random.Generator, num_objects: int, length: float, range_m: float,
                       t_end: float) -> SceneObjects:
  """Samples annotated objects (at least one of every class) and unannotated clutter."""
  names = list(CLASS_SPECS)
  weights = np.array([CLASS_SPECS[n][2] for n in names])
  weights = weights / weights.sum()
  by_area = sorted(names, key=lambda n: -CLASS_SPECS[n][1][0] * CLASS_SPECS[n][1][1])
  wanted = by_area + list(rng.choice(names, size=max(0, num_objects - len(names)), p=weights))
  wanted += [""] * int(rng.integers(0, 2))
  pos, yaw, vel, size, out_names, refl = [], [], [], [], [], []
  x_lo, x_hi = -0.6 * range_m, length + 0.6 * range_m
  y_max = min(13.0, 0.6 * range_m)
  t_lo, t_hi = -0.5, t_end + 0.1
  for n_try, name in enumerate(wanted):
    # The first object of every class is placed close to the ego path (every scene shows every class).
    mandatory = n_try < len(names)
    reach = 0.45 if mandatory else 0.6
    for _ in range(300 if mandatory else 60):
      if name:
        cat, wlh, _, p_move, speeds, r = CLASS_SPECS[name]
      else:
        cat, wlh, r = IGNORED_SPEC
        p_move, speeds = 0.0, (0.0, 0.0)
      w, l, h = (np.asarray(wlh) * rng.uniform(0.88, 1.12, size=3))
      moving = rng.random() < p_move
      side = rng.choice([-1.0, 1.0])
      if moving and name in ("car", "truck", "bus", "trailer", "motorcycle", "construction_vehicle"):
        y = side * rng.uniform(3.2, min(7.0, y_max))
        heading = 0.0 if side < 0 else np.pi
        heading += rng.normal(0, 0.03)
      elif moving:  # bicycle / pedestrian on the kerb, along the road
        y = side * rng.uniform(min(7.5, y_max - 1.0), min(11.5, y_max))
        heading = rng.choice([0.0, np.pi]) + rng.normal(0, 0.08)
      else:
        if name in ("barrier", "traffic_cone"):
          y = side * rng.uniform(2.5, min(9.0, y_max))
        else:
          y = side * rng.uniform(2.8, y_max)
        heading = (rng.choice([0.0, np.pi]) + rng.normal(0, 0.1) if rng.random() < 0.6
                   else rng.uniform(-np.pi, np.pi))
      x = rng.uniform(-reach * range_m, length + reach * range_m)
      speed = rng.uniform(*speeds) if moving else 0.0
      v = speed * np.array([np.cos(heading), np.sin(heading)])
      p0 = np.array([x, y])
      if pos and _collides(p0, v, l, w, heading, pos, vel, size, yaw, t_lo, t_hi):
        continue
      pos.append(p0)
      yaw.append(float(np.arctan2(np.sin(heading), np.cos(heading))))
      vel.append(v)
      size.append([l, w, h])
      out_names.append(name)
      refl.append(r)
      break
  n_obj = len(pos)
  # Clutter: walls and buildings beyond the kerb, poles between kerb and buildings.
  for _ in range(int(rng.integers(10, 18))):
    for _ in range(30):
      kind = rng.random()
      side = rng.choice([-1.0, 1.0])
      if kind < 0.35:
        l, w, h = rng.uniform(6, 20), 0.3, rng.uniform(1.5, 3.5)
        y = side * rng.uniform(14.0, 22.0)
        heading = rng.normal(0, 0.05)
      elif kind < 0.7:
        l, w, h = rng.uniform(8, 25), rng.uniform(6, 15), rng.uniform(4, 12)
        y = side * (rng.uniform(16.0, 30.0) + w / 2)
        heading = rng.normal(0, 0.05)
      else:
        l, w, h = 0.25, 0.25, rng.uniform(3.0, 6.0)
        y = side * rng.uniform(12.0, 14.0)
        heading = 0.0
      x = rng.uniform(x_lo, x_hi)
      p0 = np.array([x, y])
      if _collides(p0, np.zeros(2), l, w, heading, pos, vel, size, yaw, t_lo, t_hi):
        continue
      pos.append(p0)
      yaw.append(float(heading))
      vel.append(np.zeros(2))
      size.append([l, w, h])
      out_names.append("__clutter__")
      refl.append(CLUTTER_REFLECTIVITY)
      break
  annotated = np.zeros(len(pos), bool)
  annotated[:n_obj] = True
  return SceneObjects(np.array(pos), np.array(yaw), np.array(vel), np.array(size, float),
                      out_names, annotated, np.array(refl, float))


def beam_directions(beams: int, azimuth_steps: int, phase: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
  """Unit ray directions (beams*azimuth_steps, 3) in the sensor frame and each ray's ring index."""
  elev = np.deg2rad(np.linspace(-30.0, 10.0, beams))
  az = phase + np.arange(azimuth_steps) * (2 * np.pi / azimuth_steps)
  ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
  d = np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None], np.broadcast_to(se, (beams, azimuth_steps))],
               axis=-1).reshape(-1, 3)
  ring = np.repeat(np.arange(beams), azimuth_steps)
  return d, ring


def _slab(o: np.ndarray, d: np.ndarray, half: np.ndarray):
  """Ray / axis-aligned box slab test in the box frame. o (3,), d (R, 3), half (3,) ->
  (entry distance (R,) with inf for a miss or an origin inside the box, |cos| incidence (R,))."""
  dsafe = np.where(np.abs(d) < 1e-12, 1e-12, d)
  t1 = (-half - o) / dsafe
  t2 = (half - o) / dsafe
  lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
  axis = np.argmax(lo, axis=1)
  tmin = lo[np.arange(len(d)), axis]
  tmax = hi.min(axis=1)
  ok = (tmax >= tmin) & (tmin > 0.0)
  return np.where(ok, tmin, np.inf), np.abs(d[np.arange(len(d)), axis])


def cast_rays(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray, max_range: float,
              ground_z: float = 0.0, candidates=None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Nearest hit of each ray against oriented boxes and the ground plane.

  Args:
    origin: (3,) ray origin; dirs: (R, 3) unit directions; boxes: (K, 7) (x, y, z, l, w, h, yaw).
    candidates: optional list of K index arrays, the rays that may hit each box (None = all).
  Returns:
    dist (R,) hit distance (inf = no hit within max_range), hit (R,) index of the box hit, -1 for
    the ground, -2 for none, cos_inc (R,) |cos| of the incidence angle.
  """
  r = dirs.shape[0]
  best = np.full(r, np.inf)
  hit = np.full(r, -2, np.int64)
  cos_inc = np.ones(r)
  dz = dirs[:, 2]
  with np.errstate(divide="ignore", invalid="ignore"):
    tg = np.where(dz < -1e-6, (ground_z - origin[2]) / dz, np.inf)
  sel = tg < max_range
  best[sel] = tg[sel]
  hit[sel] = -1
  cos_inc[sel] = np.abs(dz[sel])
  for k, b in enumerate(boxes):
    idx = np.arange(r) if candidates is None else candidates[k]
    if len(idx) == 0:
      continue
    c, s = np.cos(b[6]), np.sin(b[6])
    rel = origin - b[:3]
    o = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]])
    dd = dirs[idx]
    dl = np.stack([c * dd[:, 0] + s * dd[:, 1], -s * dd[:, 0] + c * dd[:, 1], dd[:, 2]], 1)
    t, ci = _slab(o, dl, b[3:6] / 2.0)
    closer = (t < best[idx]) & (t < max_range)
    j = idx[closer]
    best[j] = t[closer]
    hit[j] = k
    cos_inc[j] = ci[closer]
  return best, hit, cos_inc


def _azimuth_candidates(origin: np.ndarray, boxes: np.ndarray, az0: float, beams: int,
                        azimuth_steps: int) -> List[np.ndarray]:
  """Per box, the indices of the rays (beam-major, azimuth az0 + j * step) whose azimuth falls in
  the box's BEV angular span seen from `origin` (all rays when the origin is close to the box)."""
  from mambakd_jax.data.augment import bev_corners  # pylint: disable=g-import-not-at-top
  step = 2 * np.pi / azimuth_steps
  corners = bev_corners(boxes)                                         # (K, 4, 2)
  out = []
  all_rays = np.arange(beams * azimuth_steps)
  for k, b in enumerate(boxes):
    dxy = b[:2] - origin[:2]
    if np.hypot(*dxy) <= 0.5 * np.hypot(b[3], b[4]) + 0.5:
      out.append(all_rays)
      continue
    ac = np.arctan2(dxy[1], dxy[0])
    a = np.arctan2(corners[k, :, 1] - origin[1], corners[k, :, 0] - origin[0]) - ac
    a = (a + np.pi) % (2 * np.pi) - np.pi
    j0 = int(np.floor((ac + a.min() - az0) / step)) - 1
    j1 = int(np.ceil((ac + a.max() - az0) / step)) + 1
    cols = np.arange(j0, j1 + 1) % azimuth_steps
    out.append((np.arange(beams)[:, None] * azimuth_steps + cols[None, :]).reshape(-1))
  return out


def simulate_sweep(rng: np.random.Generator, sensor_pos: np.ndarray, sensor_yaw: float,
                   boxes: np.ndarray, refl: np.ndarray, beams: int, azimuth_steps: int,
                   range_m: float) -> Tuple[np.ndarray, np.ndarray]:
  """One LiDAR sweep -> points (N, 5) (x, y, z, intensity, ring) in the sensor frame, hit ids (N,)."""
  d_s, ring = beam_directions(beams, azimuth_steps, phase=rng.uniform(0, 2 * np.pi / azimuth_steps))
  d_w = d_s @ rotz(sensor_yaw).T
  near = np.linalg.norm(boxes[:, :2] - sensor_pos[None, :2], axis=1) < range_m + 0.5 * np.hypot(
      boxes[:, 3], boxes[:, 4])
  idx = np.nonzero(near)[0]
  phase = float(np.arctan2(d_s[0, 1], d_s[0, 0]))
  cand = _azimuth_candidates(sensor_pos, boxes[idx], sensor_yaw + phase, beams, azimuth_steps)
  dist, hit, cos_inc = cast_rays(sensor_pos, d_w, boxes[idx], range_m, candidates=cand)
  valid = np.isfinite(dist)
  frac = np.where(valid, dist, 0.0) / range_m
  p_drop = 0.03 + 0.35 * frac ** 2 + np.where(hit == -1, 0.25 * (1 - cos_inc), 0.0)
  keep = valid & (rng.random(dist.shape) >= p_drop) & (dist > 1.0)
  dist, hit, cos_inc, d_s, ring = dist[keep], hit[keep], cos_inc[keep], d_s[keep], ring[keep]
  dist = dist + rng.normal(0.0, 0.01 + 0.0008 * dist)
  glob = np.where(hit >= 0, idx[np.maximum(hit, 0)], hit)
  r = np.where(glob >= 0, refl[np.maximum(glob, 0)], GROUND_REFLECTIVITY)
  inten = r * (0.35 + 0.65 * cos_inc) * (1.0 - 0.4 * dist / range_m) + rng.normal(0, 2.0, dist.shape)
  inten = np.clip(np.round(inten), 0, 255)
  xyz = d_s * dist[:, None]
  pts = np.concatenate([xyz, inten[:, None], ring[:, None].astype(float)], axis=1).astype(np.float32)
  return pts, glob


def _attribute(name: str, speed: float) -> Optional[str]:
  if name in ("car", "truck", "bus", "trailer", "construction_vehicle"):
    return "vehicle.moving" if speed > 0.2 else "vehicle.parked"
  if name in ("motorcycle", "bicycle"):
    return "cycle.with_rider" if speed > 0.2 else "cycle.without_rider"
  if name == "pedestrian":
    return "pedestrian.moving" if speed > 0.2 else "pedestrian.standing"
  return None


def _visibility(num_pts: int) -> str:
  return "4" if num_pts >= 40 else "3" if num_pts >= 15 else "2" if num_pts >= 5 else "1"


def _write_png(path: str) -> None:
  from PIL import Image  # pylint: disable=g-import-not-at-top
  os.makedirs(os.path.dirname(path), exist_ok=True)
  Image.fromarray(np.full((16, 16), 255, np.uint8)).save(path)


def generate_scene(scene_idx: int, out: str, *, seed: int, samples_per_scene: int, sweeps: int,
                   beams: int, azimuth_steps: int, range_m: float, num_objects: int,
                   sensor_tok: str, calib_tok: str) -> Dict[str, list]:
  """Simulates one scene, writes its point files and returns its table rows."""
  rng = np.random.default_rng([seed, scene_idx])
  tabs: Dict[str, list] = {k: [] for k in ("log", "scene", "sample", "sample_data", "ego_pose",
                                           "instance", "sample_annotation", "custom")}
  speed = float(rng.uniform(0.0, 10.0)) if rng.random() > 0.15 else 0.0
  wobble = float(rng.uniform(-0.5, 0.5))
  t_end = (samples_per_scene - 1) * KEY_DT
  length = speed * t_end
  objs = make_scene_objects(rng, num_objects, length, range_m, t_end)
  g_yaw = float(rng.uniform(-np.pi, np.pi))
  g_off = np.array([rng.uniform(200, 1800), rng.uniform(200, 1800), 0.0])
  g_rot = rotz(g_yaw)
  log_name = f"synth-{seed:04d}-{scene_idx:04d}"
  log_tok = token(seed, "log", scene_idx)
  scene_tok = token(seed, "scene", scene_idx)
  t0_us = 1_533_000_000_000_000 + scene_idx * 100_000_000
  tabs["log"].append({"token": log_tok, "logfile": log_name, "vehicle": "synth-ego",
                      "date_captured": "2026-12-13", "location": "synthetic-town"})
  sample_toks = [token(seed, "sample", scene_idx, k) for k in range(samples_per_scene)]
  # All lidar sample_data of the scene in time order: sweeps before each key frame, then the key frame.
  sd_list = []
  for k in range(samples_per_scene):
    for j in range(sweeps - 1, -1, -1):
      sd_list.append((k, j))
  sd_toks = [token(seed, "sd", scene_idx, k, j) for k, j in sd_list]
  obj_inst = {}
  anns_by_obj: Dict[int, List[dict]] = {}
  for n, ((k, j), sd_tok) in enumerate(zip(sd_list, sd_toks)):
    t = k * KEY_DT - j * SWEEP_DT
    ts = int(round(t0_us + t * 1e6))
    e_pos, e_yaw = _ego_pose(t, speed, wobble)
    s_pos = e_pos + rotz(e_yaw) @ np.array([LIDAR_FORWARD, 0.0, LIDAR_HEIGHT])
    # nuScenes LIDAR_TOP: x right, y forward -> lidar yaw = ego yaw - 90 deg.
    s_yaw = e_yaw - np.pi / 2
    boxes = objs.boxes_at(t)
    pts, hit = simulate_sweep(rng, s_pos, s_yaw, boxes, objs.refl, beams, azimuth_steps, range_m)
    key = j == 0
    sub = "samples" if key else "sweeps"
    fname = f"{sub}/LIDAR_TOP/{log_name}__LIDAR_TOP__{ts}.pcd.bin"
    pio.write_bin(os.path.join(out, fname), pts)
    ego_tok = token(seed, "ego", scene_idx, k, j)
    g_pos = g_rot @ e_pos + g_off
    tabs["ego_pose"].append({"token": ego_tok, "timestamp": ts, "rotation": yaw_quat(e_yaw + g_yaw),
                             "translation": [float(v) for v in g_pos]})
    tabs["sample_data"].append({
        "token": sd_tok, "sample_token": sample_toks[k], "ego_pose_token": ego_tok,
        "calibrated_sensor_token": calib_tok, "timestamp": ts, "fileformat": "pcd",
        "is_key_frame": key, "height": 0, "width": 0, "filename": fname,
        "prev": sd_toks[n - 1] if n > 0 else "", "next": sd_toks[n + 1] if n + 1 < len(sd_toks) else ""})
    if not key:
      continue
    tabs["sample"].append({"token": sample_toks[k], "timestamp": ts, "scene_token": scene_tok,
                           "prev": sample_toks[k - 1] if k > 0 else "",
                           "next": sample_toks[k + 1] if k + 1 < samples_per_scene else ""})
    counts = np.bincount(hit[hit >= 0], minlength=len(boxes))
    custom_lines = []
    for o in np.nonzero(objs.annotated)[0]:
      b = boxes[o]
      if np.hypot(*(b[:2] - e_pos[:2])) > range_m:
        continue
      name = objs.names[o]
      cat = CLASS_SPECS[name][0] if name else IGNORED_SPEC[0]
      if o not in obj_inst:
        obj_inst[o] = (token(seed, "inst", scene_idx, o), cat)
      spd = float(np.linalg.norm(objs.vel[o]))
      attr = _attribute(name, spd)
      gc = g_rot @ b[:3] + g_off
      ann = {"token": token(seed, "ann", scene_idx, o, k), "sample_token": sample_toks[k],
             "instance_token": obj_inst[o][0], "visibility_token": _visibility(int(counts[o])),
             "attribute_tokens": [token("attr", attr)] if attr else [],
             "translation": [float(v) for v in gc], "size": [float(b[4]), float(b[3]), float(b[5])],
             "rotation": yaw_quat(float(b[6]) + g_yaw), "prev": "", "next": "",
             "num_lidar_pts": int(counts[o]), "num_radar_pts": 0}
      anns_by_obj.setdefault(o, []).append(ann)
      if name and counts[o] > 0:
        # Lidar-frame box for the custom copy.
        rel = rotz(-s_yaw) @ (b[:3] - s_pos)
        yl = float(np.arctan2(np.sin(b[6] - s_yaw), np.cos(b[6] - s_yaw)))
        custom_lines.append(f"{rel[0]:.4f} {rel[1]:.4f} {rel[2]:.4f} {b[3]:.4f} {b[4]:.4f} "
                            f"{b[5]:.4f} {yl:.5f} {name}")
    tabs["custom"].append({"id": f"{scene_idx:04d}_{k:03d}", "points": pts[:, :4], "labels": custom_lines})
  for o, anns in anns_by_obj.items():
    for i, a in enumerate(anns):
      a["prev"] = anns[i - 1]["token"] if i > 0 else ""
      a["next"] = anns[i + 1]["token"] if i + 1 < len(anns) else ""
    tabs["sample_annotation"].extend(anns)
    tabs["instance"].append({"token": obj_inst[o][0], "category_token": token("cat", obj_inst[o][1]),
                             "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                             "last_annotation_token": anns[-1]["token"]})
  tabs["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": samples_per_scene,
                        "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                        "name": f"scene-{scene_idx:04d}",
                        "description": f"synthetic seed {seed}, ego speed {speed:.1f} m/s"})
  return tabs


def _scene_job(args):
  idx, out, kw = args
  return generate_scene(idx, out, **kw)


def generate_dataroot(out: str, *, scenes: int = 12, samples_per_scene: int = 10, sweeps: int = 3,
                      val_scenes: int = 3, seed: int = 0, beams: int = 32, azimuth_steps: int = 1024,
                      range_m: float = 50.0, objects_per_scene: int = 24, workers: int = 1,
                      write_custom: bool = True, version: str = VERSION,
                      progress: bool = True) -> Dict[str, List[str]]:
  """Writes a complete synthetic nuScenes-format dataroot at `out`. Returns the split dict."""
  for k, v in (("scenes", scenes), ("samples_per_scene", samples_per_scene), ("sweeps", sweeps),
               ("beams", beams), ("azimuth_steps", azimuth_steps)):
    if int(v) < 1:
      raise ValueError(f"synthetic {k}={v} must be >= 1")
  if not 0 <= val_scenes < scenes:
    raise ValueError(f"synthetic val_scenes={val_scenes} must be in [0, scenes={scenes})")
  if range_m <= 2.0:
    raise ValueError(f"synthetic range_m={range_m} must be > 2 m")
  os.makedirs(out, exist_ok=True)
  sensor_tok = token("sensor", "LIDAR_TOP")
  calib_tok = token(seed, "calib", "LIDAR_TOP")
  kw = dict(seed=seed, samples_per_scene=samples_per_scene, sweeps=sweeps, beams=beams,
            azimuth_steps=azimuth_steps, range_m=range_m, num_objects=objects_per_scene,
            sensor_tok=sensor_tok, calib_tok=calib_tok)
  jobs = [(i, out, kw) for i in range(scenes)]
  from tqdm import tqdm  # pylint: disable=g-import-not-at-top
  bar = tqdm(total=scenes, desc="synthetic scenes", disable=not progress)
  if workers > 1:
    import concurrent.futures as cf  # pylint: disable=g-import-not-at-top
    import multiprocessing as mp  # pylint: disable=g-import-not-at-top
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
      results = []
      for r in ex.map(_scene_job, jobs):
        results.append(r)
        bar.update(1)
  else:
    results = []
    for j in jobs:
      results.append(_scene_job(j))
      bar.update(1)
  bar.close()
  tabs: Dict[str, list] = {}
  for r in results:
    for k, v in r.items():
      tabs.setdefault(k, []).extend(v)
  custom = tabs.pop("custom")
  map_tok = token(seed, "map")
  tabs["map"] = [{"token": map_tok, "log_tokens": [l["token"] for l in tabs["log"]],
                  "category": "semantic_prior", "filename": f"maps/{map_tok}.png"}]
  _write_png(os.path.join(out, tabs["map"][0]["filename"]))
  tabs["category"] = [{"token": token("cat", c), "name": c, "description": c} for c in CATEGORIES]
  tabs["attribute"] = [{"token": token("attr", a), "name": a, "description": a} for a in ATTRIBUTES]
  tabs["visibility"] = [{"token": t, "level": l, "description": l} for t, l in VISIBILITY]
  tabs["sensor"] = [{"token": sensor_tok, "channel": "LIDAR_TOP", "modality": "lidar"}]
  tabs["calibrated_sensor"] = [{"token": calib_tok, "sensor_token": sensor_tok,
                                "translation": [LIDAR_FORWARD, 0.0, LIDAR_HEIGHT],
                                "rotation": yaw_quat(-np.pi / 2), "camera_intrinsic": []}]
  vdir = os.path.join(out, version)
  os.makedirs(vdir, exist_ok=True)
  for name, rows in tabs.items():
    with open(os.path.join(vdir, f"{name}.json"), "w") as f:
      json.dump(rows, f)
  names = [s["name"] for s in tabs["scene"]]
  splits = {"train": names[:scenes - val_scenes], "val": names[scenes - val_scenes:]}
  for p in (os.path.join(out, "splits.json"), os.path.join(vdir, "splits.json")):
    with open(p, "w") as f:
      json.dump(splits, f, indent=1)
  if write_custom:
    from mambakd_jax.data import custom as custom_fmt  # pylint: disable=g-import-not-at-top
    croot = os.path.join(out, "custom")
    val_set = set(f"{int(n.split('-')[1]):04d}" for n in splits["val"])
    ids = {"train": [], "val": []}
    for c in custom:
      custom_fmt.write_sample(croot, c["id"], c["points"], c["labels"])
      ids["val" if c["id"][:4] in val_set else "train"].append(c["id"])
    custom_fmt.write_imagesets(croot, ids)
    with open(os.path.join(croot, "classes.txt"), "w") as f:
      f.write("\n".join(CLASS_SPECS) + "\n")
  with open(os.path.join(out, "synthetic_meta.json"), "w") as f:
    json.dump({"version": version, "seed": seed, "scenes": scenes,
               "samples_per_scene": samples_per_scene, "sweeps": sweeps, "beams": beams,
               "azimuth_steps": azimuth_steps, "range_m": range_m,
               "objects_per_scene": objects_per_scene}, f, indent=1)
  return splits


def generate_from_config(data_cfg, out: str, progress: bool = True) -> Dict[str, List[str]]:
  """Writes the dataroot described by `config.data.synthetic` (see config.py)."""
  s = data_cfg.synthetic
  return generate_dataroot(
      out, scenes=int(s.scenes), samples_per_scene=int(s.samples_per_scene), sweeps=int(s.sweeps),
      val_scenes=int(s.val_scenes), seed=int(s.seed), beams=int(s.beams),
      azimuth_steps=int(s.azimuth_steps), range_m=float(s.range_m),
      objects_per_scene=int(s.get("objects_per_scene", 24)),
      workers=int(s.get("workers", 1)), progress=progress)


def main(argv: Optional[Sequence[str]] = None) -> None:
  from mambakd_jax.config import make_config  # pylint: disable=g-import-not-at-top
  ap = argparse.ArgumentParser(description="Write a synthetic nuScenes-format LiDAR dataroot.")
  ap.add_argument("--out", required=True, help="output dataroot directory")
  ap.add_argument("--scale", default="demo", help="config scale giving the defaults (demo | tiny)")
  ap.add_argument("--scenes", type=int, default=None)
  ap.add_argument("--samples-per-scene", type=int, default=None)
  ap.add_argument("--val-scenes", type=int, default=None)
  ap.add_argument("--sweeps", type=int, default=None)
  ap.add_argument("--seed", type=int, default=None)
  ap.add_argument("--workers", type=int, default=None)
  a = ap.parse_args(argv)
  d = make_config(a.scale).data
  for k in ("scenes", "samples_per_scene", "val_scenes", "sweeps", "seed", "workers"):
    v = getattr(a, k)
    if v is not None:
      d.synthetic[k] = v
  if a.scenes is not None and a.val_scenes is None:
    d.synthetic.val_scenes = max(1, a.scenes // 4) if a.scenes > 1 else 0
  t = time.time()
  splits = generate_from_config(d, a.out)
  print(f"wrote {a.out} ({VERSION}): {len(splits['train'])} train / {len(splits['val'])} val scenes "
        f"in {time.time() - t:.1f} s")


if __name__ == "__main__":
  main()
