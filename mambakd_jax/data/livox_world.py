"""A procedural Livox-Legged-like world: a legged robot with several Livox Mid-360-like LiDARs.

The paper's Livox-Legged set (Sec. IV-A, "Datasets") was recorded with multiple Livox Mid-360 sensors on
a legged robot, calibrated and merged into one frame, in outdoor scenes with three annotated classes
(13,933 pedestrians, 3,971 cars, 1,617 motorcyclists over 2,000 train + 500 test scenes). It is not
public; this module writes a stand-in in the custom format of data/custom.py:

  points/<id>.bin     float32 x 4 (x, y, z, reflectivity 0..255) in the robot frame
  labels/<id>.txt     `x y z dx dy dz yaw class` per object (robot frame, z = box centre)
  ImageSets/train.txt, ImageSets/test.txt   split by scene (no scene in both)
  classes.txt, calib.json (the extrinsics used for the merge), sequences.json (per frame: scene,
  time, robot pose), livox_world_meta.json (the generator settings; the pipeline's cache key)

Sensor model (one Mid-360). Public values, from the Livox Mid-360 product page / user manual
(livoxtech.com/mid-360, "Specs"):
  * field of view 360 deg horizontal x -7..52 deg vertical;
  * point rate 200,000 points/s (first return), 10 Hz frames -> 20,000 shots per 0.1 s frame;
  * detection range 40 m at 10 % reflectivity, 70 m at 80 %; close-range blind zone 0.1 m;
  * range precision <= 2 cm (1 sigma, at 10 m), angular precision < 0.15 deg (1 sigma);
  * a non-repetitive scan pattern whose FoV coverage grows with integration time;
  * reflectivity byte: 0..150 for diffuse targets of 0..100 % reflectivity, 151..255 for
    retro-reflectors (the point format of the Livox SDK / Livox-SDK2 documentation).
Assumptions (not in the spec):
  * the pattern itself is proprietary. Here the head turns at 10 rev/s and the elevation follows
    two incommensurate sinusoids (a Risley-prism-like rosette sum, 1618 Hz and 2236 Hz), so no two
    frames repeat and the pattern densifies with integration time;
  * range limit vs reflectivity: R_max(rho) = 40 m * (rho / 0.1) ** 0.269, the power law through
    the two spec points, with rho the diffuse reflectivity times the incidence cosine, a soft edge of
    5 % of R_max and a 2 % random dropout on top;
  * reported reflectivity = 150 * rho * (0.5 + 0.5 cos(incidence)) + N(0, 2), clipped to 0..150;
  * material reflectivities (asphalt 0.12, grass 0.25, walls 0.35, cars 0.4, people 0.3 ...).
Robot rig (assumptions; the paper only shows a photo, Fig. 1): three sensors, `top` level at 0.70 m
above the ground (the reference of the merged frame), `front` at 0.62 m and `rear` at 0.60 m, both
pitched 20 deg down (rear turned 180 deg) so that the ground next to the robot is seen despite the
-7 deg lower FoV limit. The front and rear mounts have an as-built error (1 cm, 0.3 deg, 1 sigma)
and the calibration used for the merge a residual error (0.5 cm, 0.05 deg), so the merged clouds
are slightly misregistered as after a real calibration (the top sensor defines the frame). The trot adds a 2 Hz body bob (2 cm) and
pitch / roll sway (1 / 1.5 deg).

Robot frame: origin at the top sensor, x forward, y left, z up, levelled with the body's roll /
pitch (an IMU-levelled frame), so flat ground is at z ~ -0.70. Each 0.1 s frame is simulated in 4
slices of 25 ms (robot and objects move between slices) and each slice's points are expressed in
the robot frame of that slice, as a raw merged cloud without de-skewing; labels are the boxes at the
frame's mid time.

Scenes: a street (road, sidewalks, facades, poles, trees, benches; parked and driving cars,
motorcyclists on the lanes, pedestrians on the sidewalks and crossing) or a plaza (boundary walls,
scattered clutter, parking rows, pedestrians walking everywhere). Object classes are drawn in the
paper's instance ratio; pedestrians mostly walk (0.5..1.6 m/s), some towards or across the robot's
path; sizes are nuScenes mean sizes (data/synthetic.py CLASS_SPECS; motorcyclist = motorcycle + 0.15
m for the rider). The robot walks at 0..1.2 m/s. Ray casting (oriented boxes + ground plane, nearest
hit) and the object placement without overlaps come from data/synthetic.py. An object is labelled
when at least `min_points` returns hit it and its centre lies inside `label_range`.

    python -m mambakd_jax.data.livox_world --out DIR --scenes N
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from mambakd_jax.data import custom as custom_fmt
from mambakd_jax.data import synthetic as syn

GENERATOR_VERSION = 1
CLASSES = ("Pedestrian", "Car", "Motorcyclist")
# Paper Sec. IV-A: instances over its train + test splits.
PAPER_INSTANCES = {"Pedestrian": 13_933, "Car": 3_971, "Motorcyclist": 1_617}

# Livox Mid-360 spec values (module docstring).
FOV_ELEV_DEG = (-7.0, 52.0)
POINTS_PER_SECOND = 200_000
FRAME_TIME = 0.1
RANGE_AT_10PCT = 40.0
RANGE_AT_80PCT = 70.0
MIN_RANGE = 0.1
RANGE_SIGMA = 0.02
ANGLE_SIGMA_DEG = 0.15
# Assumed scan pattern and detection model.
ROT_HZ = 10.0
ELEV_HZ = (1618.034, 2236.068)
ELEV_MIX = (0.62, 0.38)
RANGE_EXP = math.log(RANGE_AT_80PCT / RANGE_AT_10PCT) / math.log(8.0)   # 0.269
EDGE_FRAC = 0.05
BASE_DROPOUT = 0.02
SLICES = 4

# (name, xyz in the reference frame (m), roll / pitch / yaw (deg)); height of the reference
# sensor above the ground.
MOUNTS = (("top", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
          ("front", (0.30, 0.0, -0.08), (0.0, 20.0, 0.0)),
          ("rear", (-0.30, 0.0, -0.10), (0.0, 20.0, 180.0)))
REF_HEIGHT = 0.70
MOUNT_ERR = (0.01, 0.3)        # as-built error (m, deg), 1 sigma
CALIB_ERR = (0.005, 0.05)      # residual calibration error (m, deg), 1 sigma
ROBOT_SIZE = (0.9, 0.5, 0.7)   # l, w, h (kept free of objects)

# class -> (size l, w, h), reflectivity, probability of moving, speed range (m/s)
_CS = syn.CLASS_SPECS
CLASS_MODEL = {
    "Pedestrian": ((_CS["pedestrian"][1][1], _CS["pedestrian"][1][0], _CS["pedestrian"][1][2]),
                   0.30, 0.75, (0.5, 1.6)),
    "Car": ((_CS["car"][1][1], _CS["car"][1][0], _CS["car"][1][2]), 0.40, 0.35, (3.0, 9.0)),
    "Motorcyclist": ((_CS["motorcycle"][1][1], _CS["motorcycle"][1][0], _CS["motorcycle"][1][2] + 0.15),
                     0.30, 0.8, (2.0, 8.0)),
}
# Sampling weights: the paper's ratio, corrected for cars being labelled more often (visible
# further). Measured on the default world: the labelled ratio is within a few % of the paper's.
SAMPLE_WEIGHTS = {"Pedestrian": 13_933 / 0.97, "Car": 3_971 / 1.15, "Motorcyclist": 1_617 / 1.0}
MATERIAL = {"asphalt": 0.12, "grass": 0.25, "wall": 0.35, "pole": 0.30, "trunk": 0.20,
            "crown": 0.15, "bench": 0.30, "planter": 0.25}


def rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
  """R = Rz(yaw) Ry(pitch) Rx(roll) (radians); positive pitch tilts +x down."""
  cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
  rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
  ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
  return syn.rotz(yaw) @ ry @ rx


def max_range(rho: np.ndarray) -> np.ndarray:
  """Detection range (m) of a target of effective reflectivity rho (0..1): 40 m at 0.1, 70 m at 0.8."""
  return RANGE_AT_10PCT * (np.maximum(rho, 1e-4) / 0.1) ** RANGE_EXP


def scan_directions(t: np.ndarray, phases: np.ndarray) -> np.ndarray:
  """Unit shot directions (N, 3) in the sensor frame at absolute times t (s); phases (3,)."""
  az = 2 * np.pi * ROT_HZ * t + phases[0]
  s = (ELEV_MIX[0] * np.sin(2 * np.pi * ELEV_HZ[0] * t + phases[1]) +
       ELEV_MIX[1] * np.sin(2 * np.pi * ELEV_HZ[1] * t + phases[2]))
  lo, hi = np.deg2rad(FOV_ELEV_DEG)
  el = 0.5 * (lo + hi) + 0.5 * (hi - lo) * s
  ce = np.cos(el)
  return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], 1)


def make_rig(seed: int, num_sensors: int) -> List[Dict[str, Any]]:
  """Per sensor: nominal, as-built (used for ray casting) and calibrated (used for the merge)
  extrinsics sensor -> reference frame as (R (3, 3), t (3,)), plus its scan phases."""
  if not 1 <= num_sensors <= len(MOUNTS):
    raise ValueError(f"livox_world sensors={num_sensors} must be in [1, {len(MOUNTS)}]")
  rng = np.random.default_rng([seed, 360])
  rig = []
  for name, xyz, rpy in MOUNTS[:num_sensors]:
    r0, t0 = rot(*np.deg2rad(rpy)), np.asarray(xyz, float)
    out = {"name": name, "nominal": (r0, t0)}
    for key, (et, ea) in (("as_built", MOUNT_ERR), ("calibrated", CALIB_ERR)):
      base_r, base_t = (r0, t0) if key == "as_built" else out["as_built"]
      if name == "top":   # the reference sensor defines the frame: exact by definition
        out[key] = (r0, t0)
        continue
      d = rot(*np.deg2rad(rng.normal(0, ea, 3)))
      out[key] = (base_r @ d, base_t + rng.normal(0, et, 3))
    out["phases"] = rng.uniform(0, 2 * np.pi, 3)
    out["time_offset"] = float(rng.uniform(0, FRAME_TIME))
    rig.append(out)
  return rig


def _pose(t: float, speed: float, wobble: float) -> Tuple[np.ndarray, np.ndarray, float]:
  """Reference-sensor world position (3,), body rotation (3, 3) and yaw at time t (trot sway)."""
  p, yaw = syn._ego_pose(t, speed, wobble)  # pylint: disable=protected-access
  gait = 2 * np.pi * 2.0 * t
  p = p + np.array([0.0, 0.0, REF_HEIGHT + 0.02 * math.sin(gait)])
  r = rot(math.radians(1.5) * math.sin(gait / 2), math.radians(1.0) * math.sin(gait + 0.7), yaw)
  return p, r, yaw


class Scene:
  """Static clutter + moving objects of one scene (world frame, constant velocities)."""

  def __init__(self, objs: syn.SceneObjects, z0: np.ndarray, speed: float, wobble: float,
               ground_refl: float, layout: str):
    self.objs, self.z0, self.speed, self.wobble = objs, z0, speed, wobble
    self.ground_refl, self.layout = ground_refl, layout

  def boxes_at(self, t: float) -> np.ndarray:
    b = self.objs.boxes_at(t)
    b[:, 2] += self.z0
    return b


def make_scene(rng: np.random.Generator, num_objects: int, place_radius: float, t_end: float) -> Scene:
  """Samples the layout, clutter and annotated objects of one scene."""
  speed = 0.0 if rng.random() < 0.15 else float(rng.uniform(0.3, 1.2))
  wobble = float(rng.uniform(-0.3, 0.3))
  layout = "street" if rng.random() < 0.55 else "plaza"
  r_out = place_radius
  path = speed * t_end
  pos, yaw, vel, size, names, refl, z0 = [], [], [], [], [], [], []
  t_lo, t_hi = 0.0, t_end + FRAME_TIME

  def add(p, heading, v, lwh, name, rf, z=0.0, margin=0.3, check=True) -> bool:
    p, v = np.asarray(p, float), np.asarray(v, float)
    if check and syn._collides(p, v, lwh[0], lwh[1], heading, pos, vel, size, yaw, t_lo, t_hi,  # pylint: disable=protected-access
                               margin=margin):
      return False
    pos.append(p), yaw.append(float(heading)), vel.append(v), size.append(list(lwh))
    names.append(name), refl.append(rf), z0.append(z)
    return True

  # The robot's own footprint first (removed again below): nothing is placed on its path.
  add((path / 2, 0.0), 0.0, (0.0, 0.0), (path + ROBOT_SIZE[0] + 1.0, ROBOT_SIZE[1] + 0.6, 1.0), "", 0,
      margin=0.0)
  side = rng.choice([-1.0, 1.0])
  x_lo, x_hi = -r_out, r_out + path
  # ---- clutter
  if layout == "street":
    road_c = side * 6.0                       # road centre; the robot walks on the sidewalk
    facade = -side * rng.uniform(3.0, 5.0)
    across = side * rng.uniform(11.0, 14.0)
    for y_wall in (facade, across):
      x = x_lo
      while x < x_hi:
        l = rng.uniform(5.0, 20.0)
        if rng.random() > 0.2:
          add((x + l / 2, y_wall + np.sign(y_wall) * 0.15), rng.normal(0, 0.02), (0, 0),
              (l, 0.3, rng.uniform(2.5, 5.0)), "__clutter__", MATERIAL["wall"])
        x += l + rng.uniform(0.0, 4.0)
    for _ in range(int(rng.integers(4, 10))):
      kind = rng.random()
      x = rng.uniform(x_lo, x_hi)
      kerb = road_c - side * 4.3
      if kind < 0.4:
        add((x, kerb), 0.0, (0, 0), (0.2, 0.2, rng.uniform(3.0, 6.0)), "__clutter__", MATERIAL["pole"])
      elif kind < 0.75:
        if add((x, kerb), 0.0, (0, 0), (0.35, 0.35, 2.6), "__clutter__", MATERIAL["trunk"]):
          d = rng.uniform(1.6, 2.6)            # crown kept clear of the robot's path
          add((x, kerb), 0.0, (0, 0), (d, d, rng.uniform(2.0, 3.5)), "__crown__", MATERIAL["crown"],
              z=2.6, check=False)
      else:
        add((x, facade + side * 0.6), 0.0, (0, 0), (1.8, 0.6, 0.9), "__clutter__", MATERIAL["bench"])
  else:
    road_c = None
    for _ in range(int(rng.integers(4, 9))):
      d = rng.uniform(0.45, 1.0) * r_out
      a = rng.uniform(-np.pi, np.pi)
      add((path / 2 + d * math.cos(a), d * math.sin(a)), a + np.pi / 2, (0, 0),
          (rng.uniform(6.0, 25.0), 0.4, rng.uniform(2.0, 6.0)), "__clutter__", MATERIAL["wall"])
    for _ in range(int(rng.integers(6, 15))):
      d = rng.uniform(2.5, 0.9 * r_out)
      a = rng.uniform(-np.pi, np.pi)
      p = (path / 2 + d * math.cos(a), d * math.sin(a))
      kind = rng.random()
      if kind < 0.3:
        if add(p, 0.0, (0, 0), (0.4, 0.4, 2.8), "__clutter__", MATERIAL["trunk"]):
          w = rng.uniform(2.5, 4.0)
          add(p, 0.0, (0, 0), (w, w, rng.uniform(2.0, 3.5)), "__crown__", MATERIAL["crown"], z=2.8,
              check=False)
      elif kind < 0.55:
        add(p, 0.0, (0, 0), (0.25, 0.25, rng.uniform(3.0, 5.0)), "__clutter__", MATERIAL["pole"])
      elif kind < 0.8:
        add(p, rng.uniform(-np.pi, np.pi), (0, 0), (1.8, 0.6, 0.9), "__clutter__", MATERIAL["bench"])
      else:
        w = rng.uniform(1.0, 2.5)
        add(p, rng.uniform(-np.pi, np.pi), (0, 0), (w, w, rng.uniform(0.6, 1.2)), "__clutter__",
            MATERIAL["planter"])
  n_static = len(pos)
  # ---- annotated objects
  w = np.array([SAMPLE_WEIGHTS[c] for c in CLASSES])
  cls = rng.choice(len(CLASSES), size=num_objects, p=w / w.sum())
  for c in cls:
    name = CLASSES[c]
    lwh0, rf, p_move, speeds = CLASS_MODEL[name]
    for _ in range(40):
      lwh = np.asarray(lwh0) * rng.uniform(0.9, 1.1, 3)
      moving = rng.random() < p_move
      spd = rng.uniform(*speeds) if moving else 0.0
      x = rng.uniform(x_lo, x_hi)
      if name == "Pedestrian":
        mode = rng.random()
        if mode < 0.3:          # near the robot, walking towards or across its path
          d = rng.uniform(2.5, min(10.0, r_out))
          a = rng.uniform(-np.pi, np.pi)
          p = np.array([path / 2 + d * math.cos(a), d * math.sin(a)])
          tgt = np.array([rng.uniform(0, path + 4.0), rng.uniform(-1.5, 1.5)])
          heading = math.atan2(*(tgt - p)[::-1])
        elif layout == "street" and mode < 0.85:
          y = rng.choice([rng.uniform(-1.8, 1.8) * 0.8 - side * 0.3, road_c + side * rng.uniform(4.3, 5.5)])
          p = np.array([x, y])
          heading = rng.choice([0.0, np.pi]) + rng.normal(0, 0.1)
          if rng.random() < 0.2:   # crossing the road
            p = np.array([x, road_c + rng.uniform(-4.0, 4.0)])
            heading = rng.choice([-1.0, 1.0]) * np.pi / 2
        else:
          d = rng.uniform(1.5, r_out)
          a = rng.uniform(-np.pi, np.pi)
          p = np.array([path / 2 + d * math.cos(a), d * math.sin(a)])
          heading = rng.uniform(-np.pi, np.pi)
      elif layout == "street":  # Car / Motorcyclist on the road
        lane = rng.choice([-1.0, 1.0])
        if moving:
          p = np.array([x, road_c + lane * 1.7])
          heading = 0.0 if lane * side < 0 else np.pi
        else:
          p = np.array([x, road_c + lane * 3.1])
          heading = rng.choice([0.0, np.pi])
        heading += rng.normal(0, 0.03)
      else:
        d = rng.uniform(4.0, r_out)
        a = rng.uniform(-np.pi, np.pi)
        p = np.array([path / 2 + d * math.cos(a), d * math.sin(a)])
        heading = (a + rng.choice([0.0, np.pi]) if not moving else a + np.pi / 2 * rng.choice([-1, 1]))
      heading = math.atan2(math.sin(heading), math.cos(heading))
      v = spd * np.array([math.cos(heading), math.sin(heading)])
      if add(p, heading, v, lwh, name, rf):
        break
  keep = np.arange(1, len(pos))             # drop the robot's footprint
  annotated = np.zeros(len(pos), bool)
  annotated[n_static:] = True
  objs = syn.SceneObjects(np.asarray(pos)[keep], np.asarray(yaw)[keep], np.asarray(vel)[keep],
                          np.asarray(size, float)[keep], [names[i] for i in keep], annotated[keep],
                          np.asarray(refl, float)[keep])
  ground = MATERIAL["asphalt"] if layout == "street" or rng.random() < 0.5 else MATERIAL["grass"]
  return Scene(objs, np.asarray(z0, float)[keep], speed, wobble, ground, layout)


def _candidates(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray) -> List[np.ndarray]:
  """Per box, the rays whose world azimuth falls inside the box's BEV angular span (all rays
  when the origin is close to the box)."""
  from mambakd_jax.data.augment import bev_corners  # pylint: disable=g-import-not-at-top
  az = np.arctan2(dirs[:, 1], dirs[:, 0])
  order = np.argsort(az, kind="stable")
  az_s = az[order]
  corners = bev_corners(boxes)
  out = []
  for k, b in enumerate(boxes):
    dxy = b[:2] - origin[:2]
    if np.hypot(*dxy) <= 0.5 * np.hypot(b[3], b[4]) + 0.5:
      out.append(order)
      continue
    ac = math.atan2(dxy[1], dxy[0])
    a = np.arctan2(corners[k, :, 1] - origin[1], corners[k, :, 0] - origin[0]) - ac
    a = (a + np.pi) % (2 * np.pi) - np.pi
    lo, hi = ac + a.min() - 1e-3, ac + a.max() + 1e-3
    parts = []
    for l0, h0 in ((lo, hi), (lo + 2 * np.pi, hi + 2 * np.pi), (lo - 2 * np.pi, hi - 2 * np.pi)):
      i0, i1 = np.searchsorted(az_s, [l0, h0])
      if i1 > i0:
        parts.append(order[i0:i1])
    out.append(np.concatenate(parts) if parts else np.zeros(0, np.int64))
  return out


def simulate_frame(rng: np.random.Generator, scene: Scene, rig: Sequence[Dict[str, Any]],
                   t_frame: float, points_per_second: int = POINTS_PER_SECOND
                   ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
  """One merged 0.1 s frame starting at t_frame.

  Returns points (N, 4) (x, y, z, reflectivity) in the robot frame, the labels' boxes (K, 7) of all
  scene objects at the frame's mid time in the robot frame, and per object the number of returns.
  """
  n = max(1, int(round(points_per_second * FRAME_TIME)))
  reach = RANGE_AT_80PCT * 1.05
  refl = scene.objs.refl
  counts = np.zeros(len(refl), np.int64)
  out = []
  for s in rig:
    t = t_frame + s["time_offset"] + np.arange(n) / points_per_second
    d_s = scan_directions(t, s["phases"])
    r_true, t_true = s["as_built"]
    r_cal, t_cal = s["calibrated"]
    for j in range(SLICES):
      sel = slice(j * n // SLICES, (j + 1) * n // SLICES)
      ts = t_frame + (j + 0.5) * FRAME_TIME / SLICES
      p_b, r_b, yaw = _pose(ts, scene.speed, scene.wobble)
      boxes = scene.boxes_at(ts)
      origin = p_b + r_b @ t_true
      d_w = d_s[sel] @ (r_b @ r_true).T
      near = np.nonzero(np.linalg.norm(boxes[:, :2] - origin[None, :2], axis=1) <
                        reach + 0.5 * np.hypot(boxes[:, 3], boxes[:, 4]))[0]
      cand = _candidates(origin, d_w, boxes[near])
      dist, hit, cos_inc = syn.cast_rays(origin, d_w, boxes[near], reach, ground_z=0.0, candidates=cand)
      glob = np.where(hit >= 0, near[np.maximum(hit, 0)], hit)
      rho = np.where(glob >= 0, refl[np.maximum(glob, 0)], scene.ground_refl)
      rho_eff = rho * cos_inc
      finite = np.isfinite(dist)
      rmax = max_range(rho_eff)
      with np.errstate(over="ignore", invalid="ignore"):
        p_det = (1 - BASE_DROPOUT) / (1 + np.exp((np.where(finite, dist, 1e9) - rmax) / (EDGE_FRAC * rmax)))
      keep = finite & (dist > MIN_RANGE) & (rng.random(len(dist)) < p_det)
      dist, glob, rho, cos_inc, ds = dist[keep], glob[keep], rho[keep], cos_inc[keep], d_s[sel][keep]
      np.add.at(counts, glob[glob >= 0], 1)
      # Measured point in the sensor frame: range and angle noise.
      rng_m = dist + rng.normal(0, RANGE_SIGMA, len(dist))
      dn = ds + rng.normal(0, math.radians(ANGLE_SIGMA_DEG), ds.shape)
      dn /= np.linalg.norm(dn, axis=1, keepdims=True)
      p_s = dn * rng_m[:, None]
      # Merge with the calibrated extrinsics, then level with the body's roll / pitch.
      lev = syn.rotz(-yaw) @ r_b
      p_l = (p_s @ r_cal.T + t_cal) @ lev.T
      inten = np.clip(np.round(150 * rho * (0.5 + 0.5 * cos_inc) + rng.normal(0, 2, len(dist))), 0, 150)
      out.append(np.concatenate([p_l, inten[:, None]], 1))
  pts = np.concatenate(out).astype(np.float32) if out else np.zeros((0, 4), np.float32)
  tm = t_frame + FRAME_TIME / 2
  p_b, _, yaw = _pose(tm, scene.speed, scene.wobble)
  b = scene.boxes_at(tm)
  rel = (b[:, :3] - p_b) @ syn.rotz(-yaw).T
  yl = np.arctan2(np.sin(b[:, 6] - yaw), np.cos(b[:, 6] - yaw))
  labels = np.concatenate([rel, b[:, 3:6], yl[:, None]], 1)
  return pts, labels, counts


def label_lines(scene: Scene, boxes: np.ndarray, counts: np.ndarray, label_range: Sequence[float],
                min_points: int) -> List[str]:
  """`x y z dx dy dz yaw class` lines of the annotated objects with >= min_points returns whose
  centre lies in label_range (xmin, ymin, xmax, ymax)."""
  x0, y0, x1, y1 = label_range
  lines = []
  for k in np.nonzero(scene.objs.annotated)[0]:
    b = boxes[k]
    if counts[k] < min_points or not (x0 <= b[0] < x1 and y0 <= b[1] < y1):
      continue
    lines.append(f"{b[0]:.4f} {b[1]:.4f} {b[2]:.4f} {b[3]:.4f} {b[4]:.4f} {b[5]:.4f} {b[6]:.5f} "
                 f"{scene.objs.names[k]}")
  return lines


def simulate_scene(seed: int, scene_idx: int, *, frames: int, frame_dt: float, rig, place_radius: float,
                   objects_per_scene: int, points_per_second: int, label_range: Sequence[float],
                   min_points: int) -> List[Dict[str, Any]]:
  """All frames of one scene (in memory): [{"id", "points", "labels", "time", "pose", "objects":
  (boxes (K, 7), names, returns) of every annotated object in the robot frame, seen or not}]."""
  rng = np.random.default_rng([seed, scene_idx])
  t_end = (frames - 1) * frame_dt
  n_obj = max(1, int(rng.poisson(objects_per_scene)))
  scene = make_scene(rng, n_obj, place_radius, t_end)
  out = []
  for k in range(frames):
    t = k * frame_dt
    pts, boxes, counts = simulate_frame(rng, scene, rig, t, points_per_second)
    p, _, yaw = _pose(t + FRAME_TIME / 2, scene.speed, scene.wobble)
    ann = scene.objs.annotated
    out.append({"id": f"{scene_idx:04d}_{k:03d}", "points": pts, "time": t,
                "labels": label_lines(scene, boxes, counts, label_range, min_points),
                "objects": (boxes[ann], [n for n, a in zip(scene.objs.names, ann) if a], counts[ann]),
                "pose": [float(p[0]), float(p[1]), float(p[2]), float(yaw)], "speed": scene.speed,
                "layout": scene.layout})
  return out


def _job(args):
  seed, idx, kw = args
  return simulate_scene(seed, idx, **kw)


def world_meta(*, scenes: int, frames_per_scene: int, test_scenes: int, seed: int, sensors: int,
               points_per_second: int, frame_dt: float, place_radius: float, objects_per_scene: int,
               label_range: Sequence[float], min_points: int) -> Dict[str, Any]:
  """The settings that define a world (its cache key)."""
  return {"generator": GENERATOR_VERSION, "scenes": int(scenes), "frames_per_scene": int(frames_per_scene),
          "test_scenes": int(test_scenes), "seed": int(seed), "sensors": int(sensors),
          "points_per_second": int(points_per_second), "frame_dt": float(frame_dt),
          "place_radius": float(place_radius), "objects_per_scene": float(objects_per_scene),
          "label_range": [float(v) for v in label_range], "min_points": int(min_points)}


def generate_world(out: str, *, scenes: int = 60, frames_per_scene: int = 4, test_scenes: int = 12,
                   seed: int = 0, sensors: int = 3, points_per_second: int = POINTS_PER_SECOND,
                   frame_dt: float = 0.5, place_radius: float = 35.0, objects_per_scene: float = 10.0,
                   label_range: Sequence[float] = (-38.4, -38.4, 38.4, 38.4), min_points: int = 3,
                   workers: int = 1, progress: bool = True) -> Dict[str, List[str]]:
  """Writes the world at `out` (custom format, module docstring). Returns {"train": ids, "test": ids}."""
  for k, v in (("scenes", scenes), ("frames_per_scene", frames_per_scene),
               ("points_per_second", points_per_second)):
    if int(v) < 1:
      raise ValueError(f"livox_world {k}={v} must be >= 1")
  if not 0 <= test_scenes < scenes:
    raise ValueError(f"livox_world test_scenes={test_scenes} must be in [0, scenes={scenes})")
  if place_radius <= 3.0 or frame_dt < FRAME_TIME:
    raise ValueError(f"livox_world place_radius={place_radius} must be > 3 m and frame_dt={frame_dt} "
                     f">= {FRAME_TIME} s")
  meta = world_meta(scenes=scenes, frames_per_scene=frames_per_scene, test_scenes=test_scenes, seed=seed,
                    sensors=sensors, points_per_second=points_per_second, frame_dt=frame_dt,
                    place_radius=place_radius, objects_per_scene=objects_per_scene,
                    label_range=label_range, min_points=min_points)
  rig = make_rig(seed, sensors)
  kw = dict(frames=int(frames_per_scene), frame_dt=float(frame_dt), rig=rig,
            place_radius=float(place_radius), objects_per_scene=float(objects_per_scene),
            points_per_second=int(points_per_second), label_range=tuple(label_range),
            min_points=int(min_points))
  jobs = [(int(seed), i, kw) for i in range(scenes)]
  from tqdm import tqdm  # pylint: disable=g-import-not-at-top
  bar = tqdm(total=scenes, desc="livox world scenes", disable=not progress)
  os.makedirs(out, exist_ok=True)
  ids: Dict[str, List[str]] = {"train": [], "test": []}
  seq = []

  def write(frames_):
    for f in frames_:
      custom_fmt.write_sample(out, f["id"], f["points"], f["labels"])
      split = "test" if int(f["id"][:4]) >= scenes - test_scenes else "train"
      ids[split].append(f["id"])
      seq.append({k: f[k] for k in ("id", "time", "pose", "speed", "layout")} | {"split": split})
    bar.update(1)

  if workers > 1:
    import concurrent.futures as cf  # pylint: disable=g-import-not-at-top
    import multiprocessing as mp  # pylint: disable=g-import-not-at-top
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
      for r in ex.map(_job, jobs):
        write(r)
  else:
    for j in jobs:
      write(_job(j))
  bar.close()
  custom_fmt.write_imagesets(out, ids)
  with open(os.path.join(out, "classes.txt"), "w") as f:
    f.write("\n".join(CLASSES) + "\n")
  mat = lambda rt: np.r_[np.c_[rt[0], rt[1]], [[0, 0, 0, 1]]].round(6).tolist()
  with open(os.path.join(out, "calib.json"), "w") as f:
    json.dump({"frame": "robot: origin at the top sensor, x forward, z up, levelled",
               "sensors": [{"name": s["name"], "sensor_to_robot": mat(s["calibrated"]),
                            "nominal": mat(s["nominal"]), "as_built": mat(s["as_built"])}
                           for s in rig]}, f, indent=1)
  with open(os.path.join(out, "sequences.json"), "w") as f:
    json.dump(seq, f)
  with open(os.path.join(out, "livox_world_meta.json"), "w") as f:
    json.dump(meta, f, indent=1)
  return ids


def settings_from_config(data_cfg) -> Dict[str, Any]:
  """generate_world keyword arguments of `config.data.livox_world` (labels limited to the grid)."""
  w = data_cfg.livox_world
  r = [float(v) for v in data_cfg.point_cloud_range]
  return dict(scenes=int(w.scenes), frames_per_scene=int(w.frames_per_scene),
              test_scenes=int(w.test_scenes), seed=int(w.seed), sensors=int(w.sensors),
              points_per_second=int(w.points_per_second), frame_dt=float(w.frame_dt),
              place_radius=float(w.place_radius), objects_per_scene=float(w.objects_per_scene),
              label_range=(r[0], r[1], r[3], r[4]), min_points=int(w.min_points))


def _world_ready(root: str, want: Dict[str, Any]) -> bool:
  meta_p = os.path.join(root, "livox_world_meta.json")   # written last: present = complete
  try:
    with open(meta_p) as f:
      return json.load(f) == want
  except (OSError, ValueError):
    return False


def ensure_world_root(data_cfg, workdir: str, progress: bool = True) -> str:
  """Returns the root of the world of `config.data.livox_world` in `<workdir>/data`, generating it
  when absent or written with other settings: next to it, then renamed into place, by the one
  process that takes `<root>.lock` (others sharing the workdir wait; the synthetic set's lock
  protocol of data/pipeline.py: a dead owner's lock is taken over)."""
  from mambakd_jax import fileio  # pylint: disable=g-import-not-at-top
  root = os.path.join(workdir, "data")
  kw = settings_from_config(data_cfg)
  want = world_meta(**kw)
  os.makedirs(workdir, exist_ok=True)
  fileio.build_dir_locked(root, lambda: _world_ready(root, want), lambda tmp: generate_world(
      tmp, workers=int(data_cfg.livox_world.get("workers", 1)), progress=progress, **kw))
  return root


def main(argv: Optional[Sequence[str]] = None) -> None:
  from mambakd_jax.config import make_config  # pylint: disable=g-import-not-at-top
  ap = argparse.ArgumentParser(description="Write a Livox-Legged-like dataset (custom format).")
  ap.add_argument("--out", required=True, help="output directory")
  ap.add_argument("--scale", default="livox", help="config scale giving the defaults")
  ap.add_argument("--scenes", type=int, default=None)
  ap.add_argument("--frames-per-scene", type=int, default=None)
  ap.add_argument("--test-scenes", type=int, default=None)
  ap.add_argument("--sensors", type=int, default=None)
  ap.add_argument("--seed", type=int, default=None)
  ap.add_argument("--workers", type=int, default=None)
  a = ap.parse_args(argv)
  d = make_config(a.scale).data
  if "livox_world" not in d:
    raise SystemExit(f"config scale {a.scale!r} has no data.livox_world section")
  for k in ("scenes", "frames_per_scene", "test_scenes", "sensors", "seed", "workers"):
    v = getattr(a, k)
    if v is not None:
      d.livox_world[k] = v
  if a.scenes is not None and a.test_scenes is None:
    d.livox_world.test_scenes = max(1, a.scenes // 5) if a.scenes > 1 else 0
  t = time.time()
  ids = generate_world(a.out, workers=int(d.livox_world.workers), **settings_from_config(d))
  print(f"wrote {a.out}: {len(ids['train'])} train / {len(ids['test'])} test frames in "
        f"{time.time() - t:.1f} s")


if __name__ == "__main__":
  main()
