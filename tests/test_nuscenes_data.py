"""nuScenes loader: info records vs the real devkit on a generated dataroot; real point files."""

import os

import numpy as np
import pytest
from pyquaternion import Quaternion

from mambakd_jax.config import NUSCENES_CLASSES
from mambakd_jax.data import gt_database, io as pio, nuscenes as nu, synthetic

from conftest import DATA_DIR as DATA
NUS_DEMO = os.path.join(DATA, "mmdet3d_demo_nuscenes",
                        "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin")
KITTI = os.path.join(DATA, "mmdet3d_demo_kitti", "000008.bin")
LIVOX = os.path.join(DATA, "livox_detection", "test_data.csv")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  r = str(tmp_path_factory.mktemp("nus"))
  synthetic.generate_dataroot(r, scenes=2, samples_per_scene=3, sweeps=3, val_scenes=1, beams=16,
                              azimuth_steps=256, range_m=16.0, objects_per_scene=12, seed=5,
                              write_custom=False, progress=False)
  return r


@pytest.fixture(scope="module")
def nusc(root):
  from nuscenes.nuscenes import NuScenes
  return NuScenes(synthetic.VERSION, root, verbose=False)


@pytest.fixture(scope="module")
def infos(nusc):
  return nu.build_infos(nusc, nu.split_scenes(nusc, "train"), max_sweeps=3)


def test_infos_match_devkit_boxes(nusc, infos):
  assert len(infos) == 3
  for info in infos:
    sample = nusc.get("sample", info["token"])
    assert len(info["gt_boxes"]) == len(sample["anns"])
    # Reference: the devkit's own boxes in the sensor frame (translation, rotation, velocity).
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    _, boxes, _ = nusc.get_sample_data(sd["token"])
    for ours, ref in zip(info["gt_boxes"], boxes):
      vg = np.asarray(nusc.box_velocity(ref.token))
      ref.velocity = Quaternion(cs["rotation"]).inverse.rotate(
          Quaternion(ep["rotation"]).inverse.rotate(vg))
      np.testing.assert_allclose(ours[:3], ref.center, atol=1e-4)
      np.testing.assert_allclose(ours[3:6], ref.wlh[[1, 0, 2]], atol=1e-5)
      d = (ours[6] - ref.orientation.yaw_pitch_roll[0] + np.pi) % (2 * np.pi) - np.pi
      assert abs(d) < 1e-5
      v = np.nan_to_num(ref.velocity[:2])
      np.testing.assert_allclose(ours[7:9], v, atol=1e-4)


def test_sweeps_align_known_static_point(nusc, infos):
  x_global = np.array([812.3, 455.1, 1.7])
  for info in infos:
    sd = nusc.get("sample_data", nusc.get("sample", info["token"])["data"]["LIDAR_TOP"])

    def to_lidar(rec, x):
      cs = nusc.get("calibrated_sensor", rec["calibrated_sensor_token"])
      ep = nusc.get("ego_pose", rec["ego_pose_token"])
      y = Quaternion(ep["rotation"]).inverse.rotate(x - np.array(ep["translation"]))
      return Quaternion(cs["rotation"]).inverse.rotate(y - np.array(cs["translation"]))

    p_key = to_lidar(sd, x_global)
    assert 1 <= len(info["sweeps"]) <= 2
    rec = sd
    for sw in info["sweeps"]:
      rec = nusc.get("sample_data", rec["prev"])
      p_sw = to_lidar(rec, x_global)
      t = sw["transform"]
      np.testing.assert_allclose(t[:3, :3] @ p_sw + t[:3, 3], p_key, atol=1e-5)
      assert abs(sw["time_lag"] - (sd["timestamp"] - rec["timestamp"]) * 1e-6) < 1e-9


def test_loaded_sweep_ground_is_flat(infos):
  # Ground returns of every sweep land on the key frame's ground plane (z = -lidar height).
  pts = nu.load_info_points(infos[-1])
  assert pts.shape[1] == 5 and np.allclose(np.unique(pts[:, 4]), [0.0, 0.05, 0.1], atol=1e-6)
  for dt in (0.05, 0.1):
    sw = pts[np.isclose(pts[:, 4], dt)]
    low = sw[sw[:, 2] < -1.5]
    assert len(low) > 100
    assert abs(np.median(low[:, 2]) + synthetic.LIDAR_HEIGHT) < 0.02


def test_class_mapping_and_filter(infos):
  names = np.concatenate([i["gt_names"] for i in infos])
  assert set(names) <= set(NUSCENES_CLASSES) | {"ignore"}
  info = infos[0]
  boxes, labels, kept = nu.filter_gt(info, list(NUSCENES_CLASSES), min_points=1)
  expect = [(n in NUSCENES_CLASSES) and p >= 1 for n, p in zip(info["gt_names"], info["num_lidar_pts"])]
  assert len(boxes) == sum(expect)
  assert all(NUSCENES_CLASSES[l] == n for l, n in zip(labels, kept))
  assert nu.GENERAL_TO_DETECTION["vehicle.emergency.police"] == "ignore"
  assert nu.GENERAL_TO_DETECTION["human.pedestrian.police_officer"] == "pedestrian"


def test_split_errors(nusc):
  with pytest.raises(ValueError, match="unknown split"):
    nu.split_scenes(nusc, "nope")
  with pytest.raises(ValueError, match="not in"):
    nu.build_infos(nusc, ["scene-9999"], 3)
  with pytest.raises(ValueError, match="tables not found"):
    nu.load_infos("/nonexistent", "v1.0-trainval", "train")


def test_official_splits_via_devkit():
  from nuscenes.utils import splits
  off = splits.create_splits_scenes()
  assert len(off["train"]) == 700 and len(off["val"]) == 150


def test_json_cache_roundtrip(infos):
  back = nu.infos_from_json(nu.infos_to_json(infos))
  for a, b in zip(infos, back):
    np.testing.assert_allclose(a["gt_boxes"], b["gt_boxes"])
    assert list(a["gt_names"]) == list(b["gt_names"])
    for sa, sb in zip(a["sweeps"], b["sweeps"]):
      np.testing.assert_allclose(sa["transform"], sb["transform"])


def test_gt_database_points_inside_boxes(infos, tmp_path):
  cls = list(NUSCENES_CLASSES)

  def gt(info):
    b, l, _ = nu.filter_gt(info, cls, 1)
    return b, l

  db = gt_database.build_gt_database(infos, nu.load_info_points, gt, cls)
  p = str(tmp_path / "db.npz")
  gt_database.save_gt_database(p, db)
  db2 = gt_database.load_gt_database(p)
  total = 0
  for c, e in db2.items():
    assert len(e["offsets"]) == len(e["boxes"]) + 1
    for k, box in enumerate(e["boxes"]):
      rel = e["points"][e["offsets"][k]:e["offsets"][k + 1]]
      # naive check in the box frame
      cth, sth = np.cos(box[6]), np.sin(box[6])
      lx = rel[:, 0] * cth + rel[:, 1] * sth
      ly = -rel[:, 0] * sth + rel[:, 1] * cth
      assert np.all(np.abs(lx) <= box[3] / 2 + 1e-4) and np.all(np.abs(ly) <= box[4] / 2 + 1e-4)
      assert np.all(np.abs(rel[:, 2]) <= box[5] / 2 + 1e-4)
      total += len(rel)
  assert total > 100


# ---- real point files ----------------------------------------------------------------------
def test_real_nuscenes_pcd_bin():
  p = pio.load_points(NUS_DEMO)
  assert p.shape == (34688, 5) and p.dtype == np.float32
  assert 0 <= p[:, 3].min() and p[:, 3].max() <= 255 and p[:, 4].max() <= 31
  ref = np.fromfile(NUS_DEMO, np.float32).reshape(-1, 5)
  np.testing.assert_array_equal(p, ref)


def test_real_kitti_bin():
  p = pio.load_points(KITTI)
  assert p.shape == (17238, 4)
  assert p[:, 3].max() <= 1.0
  with pytest.raises(ValueError, match="columns"):
    pio.load_points(KITTI, num_features=5)


def test_real_livox_csv():
  p = pio.load_points(LIVOX)
  raw = np.loadtxt(LIVOX, delimiter=",", usecols=(0, 1, 2, 3))
  dummy = np.all(np.isclose(raw[:, :3], [-0.089, 0.433, 0.15], atol=1e-4), axis=1)
  assert dummy.sum() == 6832
  assert p.shape == (len(raw) - 6832, 4)
  np.testing.assert_allclose(p, raw[~dummy], atol=1e-5)


def test_npy_and_bad_files(tmp_path):
  a = np.random.default_rng(0).normal(size=(10, 4)).astype(np.float32)
  np.save(tmp_path / "a.npy", a)
  np.testing.assert_array_equal(pio.load_points(str(tmp_path / "a.npy")), a)
  np.save(tmp_path / "b.npy", np.zeros((3,)))
  with pytest.raises(ValueError, match="2-D"):
    pio.load_points(str(tmp_path / "b.npy"))
  (tmp_path / "c.bin").write_bytes(b"\x00" * 7)
  with pytest.raises(ValueError, match="multiple of 4"):
    pio.load_points(str(tmp_path / "c.bin"))
  bad = a.copy()
  bad[3, 1] = np.nan
  bad.tofile(tmp_path / "d.bin")
  with pytest.raises(ValueError, match="row 3"):
    pio.load_points(str(tmp_path / "d.bin"))
  with pytest.raises(ValueError, match="not found"):
    pio.load_points(str(tmp_path / "missing.pcd.bin"))
  with pytest.raises(ValueError, match="unsupported"):
    pio.load_points(str(tmp_path / "x.ply"))
  (tmp_path / "e.csv").write_text("1,2,3,4,\n1,2,x,4\n")
  with pytest.raises(ValueError, match="e.csv:2"):
    pio.load_points(str(tmp_path / "e.csv"))
