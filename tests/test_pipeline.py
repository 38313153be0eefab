"""Input pipeline: static-shape batches, voxel bookkeeping vs a naive recomputation, determinism,
the training order (train/loop.StepSampler over the dataset: resumable, worker-count free), eval
iterator tokens, subset, TFDS round trip."""

import json
import sys

import numpy as np
import pytest

from mambakd_jax.config import make_config
from mambakd_jax.data import pipeline
from mambakd_jax.data.batch import check_batch


@pytest.fixture(scope="module")
def cfg():
  c = make_config("tiny")
  c.data.synthetic.azimuth_steps = 256
  c.data.synthetic.samples_per_scene = 4
  c.data.synthetic.scenes = 3
  c.data.num_workers = 2
  return c


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  return str(tmp_path_factory.mktemp("wd"))


@pytest.fixture(scope="module")
def train_ds(cfg, workdir):
  return pipeline.make_dataset(cfg, "train", True, workdir=workdir, progress=False)


@pytest.fixture(scope="module")
def val_ds(cfg, workdir):
  return pipeline.make_dataset(cfg, "val", False, workdir=workdir, progress=False)


def test_batch_shapes_and_voxel_bookkeeping(cfg, train_ds):
  assert len(train_ds) == 8
  b = train_ds.get_batch([0, 3], epoch=0)
  check_batch(b)
  d = cfg.data
  assert b["points"].shape == (2, d.max_points, 5)
  assert b["voxel_coords"].shape == (2, d.max_voxels, 3)
  assert b["gt_boxes"].shape == (2, d.max_boxes, 9)
  pcr = np.asarray(d.point_cloud_range)
  vs = np.asarray(d.voxel_size)
  for i in range(2):
    pm = b["point_mask"][i]
    assert pm.sum() > 100
    pts = b["points"][i][pm]
    assert np.all(pts[:, :3] >= pcr[:3]) and np.all(pts[:, :3] < pcr[3:])
    pv = b["point_voxel"][i][pm]
    assert np.all(b["voxel_mask"][i][pv])
    # naive recomputation of each point's voxel (z, y, x)
    idx = np.floor((pts[:, :3] - pcr[:3]) / vs).astype(int)[:, ::-1]
    np.testing.assert_array_equal(b["voxel_coords"][i][pv], idx)
    assert np.all(b["points"][i][~pm] == 0) and np.all(b["point_voxel"][i][~pm] == -1)
    gm = b["gt_mask"][i]
    assert np.all(b["gt_labels"][i][~gm] == -1) and np.all(b["gt_labels"][i][gm] >= 0)
    assert np.all(np.abs(b["gt_boxes"][i][gm][:, :2]) < 12.8)


def test_deterministic_and_epoch_dependent(cfg, workdir, train_ds):
  other = pipeline.make_dataset(cfg, "train", True, workdir=workdir, progress=False)
  a = train_ds.get_batch([1, 2], epoch=3)
  b = other.get_batch([1, 2], epoch=3)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k])
  c = train_ds.get_batch([1, 2], epoch=4)
  assert not np.array_equal(a["points"], c["points"])


def test_step_sampler_state_roundtrip_and_workers(cfg, workdir, train_ds):
  from mambakd_jax.train.loop import StepSampler
  it = StepSampler(train_ds, 2, seed=0)   # train_ds loads on 2 sample threads
  assert it.steps_per_epoch == 4
  first = [it.batch(s)[1] for s in range(5)]
  it.next_step = 5
  state = json.loads(json.dumps(it.get_state()))
  assert state["next_step"] == 5
  nxt = it.batch(5)[1]
  it.close()
  c = make_config("tiny")
  c.data.synthetic = cfg.data.synthetic
  c.data.num_workers = 0
  serial = pipeline.make_dataset(c, "train", True, workdir=workdir, progress=False)
  it2 = StepSampler(serial, 2, seed=0)
  it2.set_state(state)
  again = it2.batch(it2.next_step)[1]
  for k in nxt:
    np.testing.assert_array_equal(nxt[k], again[k])
  # same sequence without workers
  for s, want in enumerate(first[:2]):
    got = it2.batch(s)[1]
    np.testing.assert_array_equal(got["gt_boxes"], want["gt_boxes"])
  with pytest.raises(ValueError, match="batch_size"):
    it2.set_state(dict(state, batch_size=3))


def test_epoch_shuffle_is_a_permutation(train_ds):
  from mambakd_jax.train.loop import StepSampler
  it = StepSampler(train_ds, 2, seed=0)
  o0, o1 = (np.concatenate([it.indices(e * 4 + s)[1] for s in range(4)]) for e in (0, 1))
  assert sorted(o0) == list(range(len(train_ds))) == sorted(o1)
  assert not np.array_equal(o0, o1)


def test_eval_iterator_tokens(val_ds):
  seen = []
  for batch, toks in val_ds.eval_iterator(3, num_workers=1):
    check_batch(batch)
    assert len(toks) == 3
    seen += toks
  assert [t for t in seen if t] == val_ds.tokens
  assert seen.count("") == (-len(val_ds)) % 3
  # eval batches are not augmented: boxes equal the info boxes inside the range
  b, _ = next(val_ds.eval_iterator(1))
  raw = val_ds[0]["gt_boxes"]
  inr = np.all(np.abs(raw[:, :2]) < 12.8, axis=1)
  np.testing.assert_allclose(b["gt_boxes"][0][b["gt_mask"][0]], raw[inr][:val_ds.M])


def test_eval_iterator_same_with_and_without_threads(val_ds):
  threaded = list(val_ds.eval_iterator(3, num_workers=2))
  serial = list(val_ds.eval_iterator(3, num_workers=0))
  assert len(threaded) == len(serial) == -(-len(val_ds) // 3)
  for (a, ta), (b, tb) in zip(threaded, serial):
    assert ta == tb
    for k in a:
      np.testing.assert_array_equal(a[k], b[k])


def test_subsampling_and_truncation(cfg, workdir):
  c = make_config("tiny")
  c.data.synthetic = cfg.data.synthetic
  c.data.max_points, c.data.max_boxes = 500, 2
  ds = pipeline.make_dataset(c, "val", False, workdir=workdir, progress=False)
  b = ds.get_batch([0], 0)
  assert b["point_mask"].sum() == 500 and b["gt_mask"].sum() == 2
  full = ds[0]["points"]
  # subsampled points are a subset of the cropped cloud
  keys = {tuple(r) for r in np.round(full[:, :3], 5)}
  assert all(tuple(r) in keys for r in np.round(b["points"][0][:, :3], 5))
  assert ds.stats["points_subsampled"] >= 1


def test_subset_fraction(cfg, workdir):
  c = make_config("tiny")
  c.data.synthetic = cfg.data.synthetic
  c.data.subset = 0.5
  ds = pipeline.make_dataset(c, "train", True, workdir=workdir, progress=False)
  assert len(ds) == 4 and len(set(ds.tokens)) == 4


def test_labelled_fraction(cfg, workdir, train_ds):
  """labelled_fraction=0.5 keeps the labels of exactly the frames subset=0.5 trains on; the others
  have no boxes, no GT sampling, and batch rows with labelled=False. The GT database holds objects
  of the labelled frames only."""
  c = make_config("tiny")
  c.data.synthetic = cfg.data.synthetic
  c.data.augment.sample_groups = {k: 4 for k in c.data.augment.sample_groups}
  c.data.augment.min_points_in_gt = 1
  c.data.labelled_fraction = 0.5
  ds = pipeline.make_dataset(c, "train", True, workdir=workdir, total_epochs=10, progress=False)
  c2 = make_config("tiny")
  c2.data.synthetic = cfg.data.synthetic
  c2.data.augment = c.data.augment
  c2.data.subset = 0.5
  half = pipeline.make_dataset(c2, "train", True, workdir=workdir, progress=False)
  c3 = make_config("tiny")
  c3.data.synthetic = cfg.data.synthetic
  c3.data.augment = c.data.augment
  full = pipeline.make_dataset(c3, "train", True, workdir=workdir, progress=False)
  n_db = lambda d: sum(len(v["boxes"]) for v in d.sampler.db.values())
  assert n_db(ds) == n_db(half) < n_db(full)
  assert len(ds) == len(train_ds) == 8
  labelled = [t for i, t in enumerate(ds.tokens) if ds.is_labelled(i)]
  assert labelled == half.tokens
  for i in range(len(ds)):
    plain = train_ds.load_sample(i, 0, augment=False)
    mine = ds.load_sample(i, 0, augment=False)
    np.testing.assert_array_equal(mine["points"], plain["points"])
    if ds.is_labelled(i):
      np.testing.assert_array_equal(mine["gt_boxes"], plain["gt_boxes"])
    else:
      assert len(plain["gt_boxes"]) > 0 and len(mine["gt_boxes"]) == 0
      assert len(ds.load_sample(i, 0)["gt_boxes"]) == 0        # no GT sampling on it either
  b = ds.get_batch(list(range(len(ds))), 0)
  check_batch(b)
  want = np.array([ds.is_labelled(i) for i in range(len(ds))])
  np.testing.assert_array_equal(b["labelled"], want)
  assert not b["gt_mask"][~want].any() and b["gt_mask"][want].any()
  assert "labelled" not in train_ds.get_batch([0, 1], 0)      # the default adds no key
  c.data.labelled_fraction = 0.0
  with pytest.raises(ValueError, match="labelled_fraction"):
    pipeline.make_dataset(c, "train", True, workdir=workdir, progress=False)


def test_bad_config(cfg, workdir):
  c = make_config("tiny")
  c.data.synthetic = cfg.data.synthetic
  c.data.subset = 0.0
  with pytest.raises(ValueError, match="subset"):
    pipeline.make_dataset(c, "train", True, workdir=workdir, progress=False)
  c.data.subset = 1.0
  c.data.name = "kitti"
  with pytest.raises(ValueError, match="config.data.name"):
    pipeline.make_dataset(c, "train", True, workdir=workdir, progress=False)
  c.data.name = "nuscenes"
  c.data.root = ""
  with pytest.raises(ValueError, match="config.data.root"):
    pipeline.make_dataset(c, "train", True, workdir=workdir, progress=False)


def test_gt_sampling_adds_objects(cfg, workdir):
  c = make_config("tiny")
  c.data.synthetic = cfg.data.synthetic
  c.data.augment.sample_groups = {k: 4 for k in c.data.augment.sample_groups}
  c.data.augment.min_points_in_gt = 1
  ds = pipeline.make_dataset(c, "train", True, workdir=workdir, total_epochs=10, progress=False)
  plain = ds.load_sample(0, 0, augment=False)
  aug0 = ds.load_sample(0, 0)
  assert len(aug0["gt_boxes"]) > len(plain["gt_boxes"])
  faded = ds.load_sample(0, 9)  # last epoch: fade switches GT sampling off
  assert len(faded["gt_boxes"]) == len(plain["gt_boxes"])


def test_tfds_roundtrip(val_ds, tmp_path):
  from mambakd_jax.data import tfds_builder
  tfds_builder.prepare({"val": val_ds}, str(tmp_path))
  src = tfds_builder.data_source(str(tmp_path), "val")
  assert len(src) == len(val_ds)
  for i in range(len(src)):
    rec, ref = src[i], val_ds[i]
    assert rec["token"].decode() == ref["token"]
    np.testing.assert_array_equal(rec["points"], ref["points"])
    np.testing.assert_array_equal(rec["gt_boxes"], ref["gt_boxes"])
  assert "tensorflow" not in sys.modules
