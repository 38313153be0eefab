"""Synthetic LiDAR world: devkit-loadable dataroot, consistent boxes/points, ray casting vs a naive loop."""

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from pyquaternion import Quaternion

from mambakd_jax.data import synthetic

SMALL = dict(scenes=3, samples_per_scene=3, sweeps=2, val_scenes=1, beams=16, azimuth_steps=256,
             range_m=16.0, objects_per_scene=12, seed=3, progress=False)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  r = str(tmp_path_factory.mktemp("syn"))
  synthetic.generate_dataroot(r, **SMALL)
  return r


@pytest.fixture(scope="module")
def nusc(root):
  from nuscenes.nuscenes import NuScenes
  return NuScenes(synthetic.VERSION, root, verbose=False)


def test_devkit_loads_all_tables(root, nusc):
  assert len(nusc.scene) == 3
  assert len(nusc.sample) == 3 * 3
  assert len(nusc.sample_data) == 3 * 3 * 2
  for sd in nusc.sample_data:
    path = os.path.join(root, sd["filename"])
    assert os.path.getsize(path) % 20 == 0 and os.path.getsize(path) > 0
    assert sd["filename"].startswith("samples/" if sd["is_key_frame"] else "sweeps/")
  for s in nusc.sample:
    assert "LIDAR_TOP" in s["data"]
  with open(os.path.join(root, "splits.json")) as f:
    splits = json.load(f)
  names = [s["name"] for s in nusc.scene]
  assert sorted(splits["train"] + splits["val"]) == sorted(names) and len(splits["val"]) == 1
  # The devkit's custom-split reader finds the same split.
  from nuscenes.utils.splits import get_scenes_of_custom_split
  assert get_scenes_of_custom_split("val", nusc) == splits["val"]


def test_every_class_in_every_scene(nusc):
  from mambakd_jax.data.nuscenes import GENERAL_TO_DETECTION
  for scene in nusc.scene:
    names = set()
    t = scene["first_sample_token"]
    while t:
      s = nusc.get("sample", t)
      names |= {GENERAL_TO_DETECTION[nusc.get("sample_annotation", a)["category_name"]] for a in s["anns"]}
      t = s["next"]
    assert set(synthetic.CLASS_SPECS) <= names


def _lidar_points_and_pose(nusc, root, sd):
  pts = np.fromfile(os.path.join(root, sd["filename"]), np.float32).reshape(-1, 5)
  cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
  ep = nusc.get("ego_pose", sd["ego_pose_token"])
  return pts, cs, ep


def test_num_lidar_pts_match_points_in_box(root, nusc):
  from nuscenes.utils.geometry_utils import points_in_box
  checked = 0
  for s in nusc.sample:
    sd = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
    pts, _, _ = _lidar_points_and_pose(nusc, root, sd)
    _, boxes, _ = nusc.get_sample_data(sd["token"])  # boxes in the sensor frame (devkit)
    by_tok = {b.token: b for b in boxes}
    for at in s["anns"]:
      ann = nusc.get("sample_annotation", at)
      box = by_tok[at]
      n_loose = int(points_in_box(box, pts[:, :3].T, wlh_factor=1.1).sum())
      n_tight = int(points_in_box(box, pts[:, :3].T, wlh_factor=0.9).sum())
      assert n_tight <= ann["num_lidar_pts"] <= n_loose + 1, (ann["category_name"], n_tight,
                                                              ann["num_lidar_pts"], n_loose)
      checked += 1
  assert checked > 20


def test_velocities_attributes_and_links(nusc):
  moving = 0
  for inst in nusc.instance:
    toks = []
    t = inst["first_annotation_token"]
    while t:
      toks.append(t)
      t = nusc.get("sample_annotation", t)["next"]
    assert len(toks) == inst["nbr_annotations"] and toks[-1] == inst["last_annotation_token"]
    if len(toks) < 2:
      continue
    v = np.array([nusc.box_velocity(t)[:2] for t in toks])
    # constant-velocity objects: the devkit's finite differences agree along the track
    np.testing.assert_allclose(v, np.broadcast_to(v[0], v.shape), atol=1e-6)
    speed = float(np.linalg.norm(v[0]))
    ann = nusc.get("sample_annotation", toks[0])
    attrs = [nusc.get("attribute", a)["name"] for a in ann["attribute_tokens"]]
    if attrs and attrs[0].startswith("vehicle."):
      assert (attrs[0] == "vehicle.moving") == (speed > 0.2)
    moving += speed > 0.2
  assert moving > 0


def test_ego_motion_and_quaternions(nusc):
  for e in nusc.ego_pose:
    q = Quaternion(e["rotation"])
    assert abs(q.norm - 1.0) < 1e-9
    # flat world: rotation only about z
    assert abs(q.rotation_matrix[2, 2] - 1.0) < 1e-9


def test_cast_rays_matches_naive_loop():
  rng = np.random.default_rng(0)
  boxes = np.concatenate([rng.uniform(-8, 8, (6, 2)), rng.uniform(0.5, 1.5, (6, 1)),
                          rng.uniform(0.5, 4, (6, 3)), rng.uniform(-np.pi, np.pi, (6, 1))], 1)
  origin = np.array([0.3, -0.2, 1.8])
  d = rng.normal(size=(120, 3))
  d /= np.linalg.norm(d, axis=1, keepdims=True)
  dist, hit, _ = synthetic.cast_rays(origin, d, boxes, 30.0)
  for r in range(len(d)):
    best, bh = np.inf, -2
    if d[r, 2] < -1e-6:
      tg = -origin[2] / d[r, 2]
      if tg < 30.0:
        best, bh = tg, -1
    for k, b in enumerate(boxes):
      # march along the ray (independent of the slab formulas)
      ts = np.linspace(1e-4, 30.0, 15001)
      p = origin + ts[:, None] * d[r]
      c, s = np.cos(b[6]), np.sin(b[6])
      q = p[:, :2] - b[:2]
      lx, ly = q[:, 0] * c + q[:, 1] * s, -q[:, 0] * s + q[:, 1] * c
      ins = (np.abs(lx) <= b[3] / 2) & (np.abs(ly) <= b[4] / 2) & (np.abs(p[:, 2] - b[2]) <= b[5] / 2)
      if ins.any() and ts[ins.argmax()] < best:
        best, bh = ts[ins.argmax()], k
    if np.isinf(best):
      assert np.isinf(dist[r])
    else:
      assert abs(dist[r] - best) < 3e-3, (r, dist[r], best)
      assert hit[r] == bh


def test_deterministic_and_seeded(tmp_path):
  kw = dict(SMALL, scenes=2, samples_per_scene=2, write_custom=False)
  a, b, c = (str(tmp_path / n) for n in "abc")
  synthetic.generate_dataroot(a, **kw)
  synthetic.generate_dataroot(b, **kw)
  synthetic.generate_dataroot(c, **dict(kw, seed=4))

  def digest(r):
    h = hashlib.sha256()
    for dp, _, fs in sorted(os.walk(r)):
      for f in sorted(fs):
        if f.endswith((".json", ".bin")):
          h.update(open(os.path.join(dp, f), "rb").read())
    return h.hexdigest()

  assert digest(a) == digest(b)
  assert digest(a) != digest(c)


def test_custom_copy_loads(root):
  from mambakd_jax.data import custom
  classes = list(synthetic.CLASS_SPECS)
  tr = custom.build_infos(os.path.join(root, "custom"), "train", classes)
  va = custom.build_infos(os.path.join(root, "custom"), "val", classes)
  assert len(tr) == 6 and len(va) == 3
  assert sum(len(i["gt_boxes"]) for i in tr) > 10


def test_bad_arguments(tmp_path):
  with pytest.raises(ValueError, match="scenes"):
    synthetic.generate_dataroot(str(tmp_path), **dict(SMALL, scenes=0))
  with pytest.raises(ValueError, match="val_scenes"):
    synthetic.generate_dataroot(str(tmp_path), **dict(SMALL, val_scenes=3))


def test_cli(tmp_path):
  out = tmp_path / "cli"
  r = subprocess.run([sys.executable, "-m", "mambakd_jax.data.synthetic", "--out", str(out),
                      "--scale", "tiny", "--scenes", "2", "--samples-per-scene", "2"],
                     capture_output=True, text=True, timeout=120)
  assert r.returncode == 0, r.stderr
  assert os.path.isfile(out / synthetic.VERSION / "sample.json")
  with open(out / "splits.json") as f:
    sp = json.load(f)
  assert len(sp["train"]) == 1 and len(sp["val"]) == 1
