"""The Livox-Legged-like world (data/livox_world.py): determinism, label validity, class ratio, the
sensor model against the Mid-360 spec values, the CLI and the pipeline's default data at `livox`."""

import os

import numpy as np
import pytest

from mambakd_jax.data import custom
from mambakd_jax.data import livox_world as lw

SMALL = dict(scenes=3, frames_per_scene=2, test_scenes=1, sensors=2, points_per_second=40_000,
             place_radius=12.0, objects_per_scene=8, label_range=(-12.8, -12.8, 12.8, 12.8))


def _files(root):
  out = {}
  for d, _, fs in os.walk(root):
    for f in fs:
      p = os.path.join(d, f)
      with open(p, "rb") as fh:
        out[os.path.relpath(p, root)] = fh.read()
  return out


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("lw") / "a")
  lw.generate_world(root, seed=3, progress=False, **SMALL)
  return root


def test_same_seed_same_files(world, tmp_path):
  other = str(tmp_path / "b")
  lw.generate_world(other, seed=3, progress=False, workers=2, **SMALL)   # worker count is irrelevant
  a, b = _files(world), _files(other)
  assert sorted(a) == sorted(b)
  assert all(a[k] == b[k] for k in a)
  assert {"ImageSets/train.txt", "ImageSets/test.txt", "calib.json", "classes.txt",
          "livox_world_meta.json", "sequences.json"} <= set(a)
  third = str(tmp_path / "c")
  lw.generate_world(third, seed=4, progress=False, **SMALL)
  c = _files(third)
  assert a["points/0000_000.bin"] != c["points/0000_000.bin"]


def test_splits_and_labels_valid(world):
  train = custom.build_infos(world, "train", lw.CLASSES)
  test = custom.build_infos(world, "test", lw.CLASSES)
  assert [i["token"] for i in train] == ["0000_000", "0000_001", "0001_000", "0001_001"]
  assert [i["token"] for i in test] == ["0002_000", "0002_001"]
  n = 0
  for info in train + test:
    b = info["gt_boxes"]
    n += len(b)
    assert np.all((b[:, 0] >= -12.8) & (b[:, 0] < 12.8) & (b[:, 1] >= -12.8) & (b[:, 1] < 12.8))
    assert np.all(b[:, 3:6] > 0) and np.all(np.abs(b[:, 6]) <= np.pi + 1e-4)
    assert set(info["gt_names"]) <= set(lw.CLASSES)
    # Box bottoms sit on the ground, ~0.70 m below the reference sensor (trot bob: 2 cm).
    np.testing.assert_allclose(b[:, 2] - b[:, 5] / 2, -lw.REF_HEIGHT, atol=0.05)
    pts = custom.load_custom_points(info["lidar_path"])
    assert pts.shape[1] == 4 and np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 150))
  assert n > 0


def test_class_ratio_of_placed_objects():
  """Objects are drawn in the paper's instance ratio (13,933 : 3,971 : 1,617), up to the known
  correction for cars being labelled more often; here: placement only (no ray casting)."""
  counts = dict.fromkeys(lw.CLASSES, 0)
  for s in range(150):
    sc = lw.make_scene(np.random.default_rng([7, s]), 10, 35.0, 1.5)
    for name, a in zip(sc.objs.names, sc.objs.annotated):
      if a:
        counts[name] += 1
  tot = sum(counts.values())
  paper = sum(lw.PAPER_INSTANCES.values())
  for c in lw.CLASSES:
    w = lw.SAMPLE_WEIGHTS[c] / sum(lw.SAMPLE_WEIGHTS.values())
    assert counts[c] / tot == pytest.approx(w, abs=0.03), (c, counts)
    assert counts[c] / tot == pytest.approx(lw.PAPER_INSTANCES[c] / paper, rel=0.3), (c, counts)


def test_labelled_ratio_roughly_paper(tmp_path):
  root = str(tmp_path / "r")
  lw.generate_world(root, scenes=16, frames_per_scene=1, test_scenes=4, seed=0, sensors=1,
                    points_per_second=100_000, progress=False)
  names = [n for s in ("train", "test") for i in custom.build_infos(root, s, lw.CLASSES)
           for n in i["gt_names"]]
  frac = {c: names.count(c) / len(names) for c in lw.CLASSES}
  assert len(names) > 60
  assert 0.55 < frac["Pedestrian"] < 0.85 and 0.1 < frac["Car"] < 0.35 and 0.02 < frac["Motorcyclist"] < 0.2


def test_scan_pattern_matches_spec():
  rig = lw.make_rig(0, 3)
  n = int(lw.POINTS_PER_SECOND * lw.FRAME_TIME)
  assert n == 20_000
  t = np.arange(n) / lw.POINTS_PER_SECOND
  d = lw.scan_directions(t, rig[0]["phases"])
  np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-9)
  el = np.degrees(np.arcsin(d[:, 2]))
  assert el.min() >= -7.0 - 1e-9 and el.max() <= 52.0 + 1e-9
  assert el.min() < -6.0 and el.max() > 51.0
  az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
  assert np.histogram(az, bins=36, range=(-180, 180))[0].min() > 0     # 360 deg in one frame
  # Non-repetitive: the next frame's shots are not the same directions.
  d2 = lw.scan_directions(t + lw.FRAME_TIME, rig[0]["phases"])
  assert np.abs(d2 - d).max() > 0.5
  # Range vs reflectivity through the two spec points.
  np.testing.assert_allclose(lw.max_range(np.array([0.1, 0.8])), [40.0, 70.0], rtol=1e-6)
  # Rig: sensors 0.5 .. 0.7 m above the ground, the calibration close to the as-built mounts.
  for s in rig:
    h = lw.REF_HEIGHT + s["nominal"][1][2]
    assert 0.5 <= h <= 0.7
    assert np.abs(s["calibrated"][1] - s["as_built"][1]).max() < 0.03
  assert rig[0]["name"] == "top" and np.array_equal(rig[0]["calibrated"][0], np.eye(3))
  assert np.array_equal(rig[0]["calibrated"][1], np.zeros(3))       # the reference frame itself


def test_frame_points_ground_and_counts():
  rig = lw.make_rig(1, 3)
  rng = np.random.default_rng(0)
  scene = lw.make_scene(rng, 6, 20.0, 0.0)
  pts, boxes, counts = lw.simulate_frame(rng, scene, rig, 0.0)
  assert 3_000 < len(pts) <= 3 * 20_000
  r = np.hypot(pts[:, 0], pts[:, 1])
  ground = pts[(r > 2.0) & (r < 6.0) & (pts[:, 2] < -0.4)]
  assert len(ground) > 100
  assert np.median(ground[:, 2]) == pytest.approx(-lw.REF_HEIGHT, abs=0.04)
  assert np.all(np.linalg.norm(pts[:, :3], axis=1) < lw.RANGE_AT_80PCT * 1.06 + 1.0)
  assert counts.shape == (len(boxes),) and counts[scene.objs.annotated].sum() > 0


def test_cli(tmp_path):
  out = str(tmp_path / "cli")
  lw.main(["--out", out, "--scenes", "2", "--frames-per-scene", "1", "--sensors", "1", "--workers", "1"])
  assert custom.read_ids(out, "train") == ["0000_000"] and custom.read_ids(out, "test") == ["0001_000"]


def test_default_data_of_livox_scale(tmp_path):
  from mambakd_jax.config import make_config
  from mambakd_jax.data.pipeline import make_dataset
  c = make_config("livox")
  assert c.data.name == "custom" and c.data.root == "" and c.data.val_split == "test"
  for k, v in dict(scenes=2, frames_per_scene=1, test_scenes=1, sensors=1, workers=1).items():
    c.data.livox_world[k] = v
  c.data.num_workers = 0
  wd = str(tmp_path / "wd")
  ds = make_dataset(c, "test", False, workdir=wd, progress=False)
  assert ds.dataroot == os.path.join(wd, "data") and ds.tokens == ["0001_000"]
  stamp = os.path.getmtime(os.path.join(wd, "data", "livox_world_meta.json"))
  make_dataset(c, "test", False, workdir=wd, progress=False)            # cached
  assert os.path.getmtime(os.path.join(wd, "data", "livox_world_meta.json")) == stamp
  # Other settings: regenerated, here past a lock left by a dead process of this host.
  import socket
  import subprocess
  import sys
  dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                        text=True).stdout.strip()
  with open(os.path.join(wd, "data.lock"), "w") as f:
    f.write(f"{socket.gethostname()} {dead}\n")
  c.data.livox_world.seed = 5
  make_dataset(c, "test", False, workdir=wd, progress=False)
  with open(os.path.join(wd, "data", "livox_world_meta.json")) as f:
    assert '"seed": 5' in f.read()
  assert sorted(os.listdir(wd)) == ["cache", "data"] or sorted(os.listdir(wd)) == ["data"]
