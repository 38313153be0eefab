"""Custom (Livox-style) format: loading, validation errors naming file and line, pipeline batches."""

import os

import numpy as np
import pytest

from mambakd_jax.config import LIVOX_CLASSES, make_config
from mambakd_jax.data import custom
from mambakd_jax.data.batch import check_batch


def _write(root, sid, pts, lines):
  os.makedirs(os.path.join(root, "points"), exist_ok=True)
  os.makedirs(os.path.join(root, "labels"), exist_ok=True)
  np.save(os.path.join(root, "points", sid + ".npy"), pts)
  with open(os.path.join(root, "labels", sid + ".txt"), "w") as f:
    f.write("\n".join(lines) + ("\n" if lines else ""))


@pytest.fixture
def root(tmp_path):
  r = str(tmp_path / "livox")
  rng = np.random.default_rng(0)
  ids = []
  for k in range(4):
    sid = f"{k:06d}"
    pts = np.concatenate([rng.uniform(-10, 10, (500, 2)), rng.uniform(-2, 0.5, (500, 1)),
                          rng.uniform(0, 100, (500, 1))], 1).astype(np.float32)
    lines = ["# x y z dx dy dz yaw class", "1.0 2.0 -0.8 4.2 1.8 1.5 0.3 Car",
             f"{-3.0 + k} -4.0 -0.9 0.6 0.6 1.7 -1.2 Pedestrian"]
    if k % 2:
      lines.append("5.0 5.0 -1.0 2.0 0.8 1.5 1.57 Motorcyclist")
    _write(r, sid, pts, lines)
    ids.append(sid)
  custom.write_imagesets(r, {"train": ids[:3], "val": ids[3:]})
  return r


def test_build_infos(root):
  infos = custom.build_infos(root, "train", LIVOX_CLASSES)
  assert [i["token"] for i in infos] == ["000000", "000001", "000002"]
  assert infos[1]["gt_boxes"].shape == (3, 9)
  np.testing.assert_allclose(infos[0]["gt_boxes"][0], [1, 2, -0.8, 4.2, 1.8, 1.5, 0.3, 0, 0], atol=1e-6)
  assert list(infos[1]["gt_names"]) == ["Car", "Pedestrian", "Motorcyclist"]
  pts = custom.load_custom_points(infos[0]["lidar_path"])
  assert pts.shape == (500, 4)


def test_bin_points(tmp_path):
  r = str(tmp_path)
  pts = np.arange(24, dtype=np.float32).reshape(6, 4)
  custom.write_sample(r, "a", pts, ["0 0 0 1 1 1 0 Car"])
  np.testing.assert_array_equal(custom.load_custom_points(custom.point_path(r, "a")), pts)
  xyz = np.arange(9, dtype=np.float32).reshape(3, 3)
  np.save(tmp_path / "points" / "b.npy", xyz)
  out = custom.load_custom_points(custom.point_path(r, "b"))
  np.testing.assert_array_equal(out[:, :3], xyz)
  assert np.all(out[:, 3] == 0)


@pytest.mark.parametrize("line,match", [
    ("1 2 3 4 5 6 Car", "expected 8 columns"),
    ("1 2 3 4 5 6 0.1 Car extra", "expected 8 columns"),
    ("1 2 3 4 five 6 0.1 Car", "non-numeric"),
    ("1 2 nan 4 5 6 0.1 Car", "NaN"),
    ("1 2 3 4 -5 6 0.1 Car", "must be > 0"),
    ("1 2 3 4 5 6 0.1 Truck", "unknown class 'Truck'"),
])
def test_label_errors_name_file_and_line(tmp_path, line, match):
  p = tmp_path / "x.txt"
  p.write_text("0 0 0 1 1 1 0 Car\n" + line + "\n")
  with pytest.raises(ValueError, match=match) as e:
    custom.parse_labels(str(p), LIVOX_CLASSES)
  assert f"{p}:2" in str(e.value)


def test_missing_files(root, tmp_path):
  with pytest.raises(ValueError, match="ImageSets/test.txt"):
    custom.build_infos(root, "test", LIVOX_CLASSES)
  os.remove(os.path.join(root, "points", "000001.npy"))
  with pytest.raises(ValueError, match="000001"):
    custom.build_infos(root, "train", LIVOX_CLASSES)
  with pytest.raises(ValueError, match="not found"):
    custom.build_infos(str(tmp_path / "nope"), "train", LIVOX_CLASSES)


def test_nan_points_rejected(root):
  bad = np.zeros((5, 4), np.float32)
  bad[2, 0] = np.nan
  np.save(os.path.join(root, "points", "000000.npy"), bad)
  with pytest.raises(ValueError, match="row 2"):
    custom.build_infos(root, "train", LIVOX_CLASSES)


def test_pipeline_on_custom(root, tmp_path):
  from mambakd_jax.data.pipeline import make_dataset
  c = make_config("livox")
  c.data.root = root
  c.data.point_cloud_range = [-12.8, -12.8, -3.0, 12.8, 12.8, 1.0]
  c.data.voxel_size = [0.4, 0.4, 0.5]
  c.data.max_points, c.data.max_voxels, c.data.max_boxes = 1000, 512, 8
  c.data.num_workers = 0
  if "capacity_buckets" in c.data:
    c.data.capacity_buckets = []   # the full static shape
  ds = make_dataset(c, "train", True, workdir=str(tmp_path / "wd"), progress=False)
  b = ds.get_batch([0, 1])
  check_batch(b)
  assert b["points"].shape == (2, 1000, 5)
  assert set(np.unique(b["gt_labels"])) <= {-1, 0, 1, 2}
  assert c.data.class_names == list(LIVOX_CLASSES) == list(custom.LIVOX_PRESET)


@pytest.mark.parametrize("content,match,line", [
    ("000000\n000001 000002\n", "one sample id per line", 2),
    ("000000\n# c\n../000001\n", "one sample id per line", 3),
    ("000000\n000001\n000000\n", "duplicate sample id '000000' \\(first on line 1\\)", 3),
])
def test_split_file_errors_name_file_and_line(root, content, match, line):
  p = os.path.join(root, "ImageSets", "train.txt")
  with open(p, "w") as f:
    f.write(content)
  with pytest.raises(ValueError, match=match) as e:
    custom.build_infos(root, "train", LIVOX_CLASSES)
  assert f"{p}:{line}:" in str(e.value)


def test_empty_split_and_missing_label_file(root):
  p = os.path.join(root, "ImageSets", "val.txt")
  with open(p, "w") as f:
    f.write("# nothing\n\n")
  with pytest.raises(ValueError, match="no sample ids") as e:
    custom.build_infos(root, "val", LIVOX_CLASSES)
  assert p in str(e.value)
  os.remove(os.path.join(root, "labels", "000002.txt"))
  with pytest.raises(ValueError, match="label file not found") as e:
    custom.build_infos(root, "train", LIVOX_CLASSES)
  assert os.path.join(root, "labels", "000002.txt") in str(e.value)


def test_malformed_dataset_through_the_pipeline(root, tmp_path):
  """make_dataset on a custom root reports the bad label file and line, and a bad point file by name."""
  from mambakd_jax.data.pipeline import make_dataset
  c = make_config("livox")
  c.data.root = root
  c.data.num_workers = 0
  c.data.augment.gt_sampling = False
  lp = os.path.join(root, "labels", "000001.txt")
  with open(lp, "a") as f:
    f.write("1 2 3 4 5 6 0.1 pedestrians\n")
  with pytest.raises(ValueError, match="unknown class 'pedestrians'") as e:
    make_dataset(c, "train", True, workdir=str(tmp_path / "wd"), progress=False)
  assert f"{lp}:5:" in str(e.value)
  bp = os.path.join(root, "points", "000003.bin")
  os.remove(os.path.join(root, "points", "000003.npy"))
  with open(bp, "wb") as f:
    f.write(b"\0" * 10)                       # not float32 x 4
  ds = make_dataset(c, "val", False, workdir=str(tmp_path / "wd"), progress=False)
  with pytest.raises(ValueError, match="not a multiple of 4") as e:
    ds[0]
  assert bp in str(e.value)
