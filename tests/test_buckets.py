"""Capacity buckets: the ladder, the cut of a batch, and that a detector gives the same result on
the full-capacity batch (the reference) and on the bucketed one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.bench.complexity import frame_batch, make_point_batch, synthetic_frame
from mambakd_jax.config import make_config
from mambakd_jax.data import buckets


def test_ladder_rungs_and_validation():
  assert buckets.ladder(9216, [0.5, 0.75, 1.0]) == (4608, 6912, 9216)
  # Rounded up to multiples of 256, capped, deduplicated, top rung always the capacity.
  assert buckets.ladder(1000, [0.1, 0.2, 0.5]) == (256, 512, 1000)
  assert buckets.ladder(60000, [0.125]) == (7680, 60000)
  for bad in ([0.5, 0.25], [0.0, 1.0], [1.5]):
    with pytest.raises(ValueError, match="ascending"):
      buckets.ladder(1000, bad)
  assert buckets.rung_for(1, (256, 512), headroom=1.0) == 256
  assert buckets.rung_for(256, (256, 512), headroom=1.0) == 256
  assert buckets.rung_for(257, (256, 512), headroom=1.0) == 512
  assert buckets.rung_for(10_000, (256, 512), headroom=1.0) == 512
  assert buckets.rung_for(256, (256, 512)) == 256 and buckets.rung_for(257, (256, 512)) == 512
  assert buckets.rung_for(128, (256, 512), headroom=2.0) == 256
  assert buckets.rung_for(129, (256, 512), headroom=2.0) == 512


def test_stage_rows_keep_headroom_for_diffusion():
  # Each dow can grow the voxel set by DIFFUSION_GROWTH (4 copies of the top 20 %); stages are capped
  # at VOXEL_HEADROOM x the rung, the measured growth over the real nuScenes frame being 2.41x.
  assert buckets.DIFFUSION_GROWTH == pytest.approx(1 + 4 * 0.2)
  assert buckets.VOXEL_HEADROOM >= 2.41
  assert buckets.stage_rows(9216, 60000, 4) == (16640, 23040, 23040, 23040)
  assert buckets.stage_rows(6912, 9216, 2) == (9216, 9216)      # capped at the top rung
  assert buckets.stage_rows(9216, 9216, 4) == (9216,) * 4        # the top rung keeps its rows
  assert buckets.stage_rows(300, 60000, 1) == (768,)             # rounded up to ROW_MULTIPLE
  assert buckets.stage_rows(70000, 60000, 2) == (70000, 70000)   # never fewer rows than the input


def _random_batch(rng, b=2, v=1024, p=4096, counts=(150, 350), pcounts=(900, 2500)):
  batch = {
      "points": rng.normal(size=(b, p, 5)).astype(np.float32),
      "point_mask": np.zeros((b, p), bool), "point_voxel": np.full((b, p), -1, np.int32),
      "voxel_coords": np.zeros((b, v, 3), np.int32), "voxel_mask": np.zeros((b, v), bool),
      "gt_boxes": np.zeros((b, 4, 9), np.float32), "gt_labels": np.full((b, 4), -1, np.int32),
      "gt_mask": np.zeros((b, 4), bool),
  }
  for i, (nv, npt) in enumerate(zip(counts, pcounts)):
    batch["voxel_mask"][i, :nv] = True
    batch["voxel_coords"][i, :nv] = rng.integers(0, 8, (nv, 3))
    batch["point_mask"][i, :npt] = True
    batch["point_voxel"][i, :npt] = rng.integers(0, nv, npt)
  return batch


def test_bucket_batch_keeps_every_real_row():
  rng = np.random.default_rng(0)
  batch = _random_batch(rng)
  vr, pr = buckets.ladder(1024, [0.25, 0.5, 0.75, 1.0]), buckets.ladder(4096, [0.25, 0.5, 0.75, 1.0])
  out = buckets.bucket_batch(batch, vr, pr)
  # Largest sample: 350 voxels -> rung 512; 2500 points -> rung 3072: one index, 2 (768 voxels).
  assert out["voxel_coords"].shape == (2, 768, 3) and out["voxel_mask"].shape == (2, 768)
  assert out["points"].shape == (2, 3072, 5) and out["point_voxel"].shape == (2, 3072)
  for k in ("voxel_mask", "point_mask"):
    assert out[k].sum() == batch[k].sum()
  np.testing.assert_array_equal(out["voxel_coords"], batch["voxel_coords"][:, :768])
  np.testing.assert_array_equal(out["points"], batch["points"][:, :3072])
  for k in ("gt_boxes", "gt_labels", "gt_mask"):
    assert out[k] is batch[k]
  # V and P share one rung index: many points lift V to the same rung.
  many_points = _random_batch(rng, counts=(100, 200), pcounts=(4000, 10))
  out = buckets.bucket_batch(many_points, vr, pr)
  assert out["voxel_mask"].shape[1] == 1024 and out["points"].shape[1] == 4096
  # A full batch stays as it is.
  full = _random_batch(rng, counts=(1024, 3), pcounts=(10, 10))
  assert buckets.bucket_batch(full, vr, pr)["voxel_mask"].shape[1] == 1024


def test_bucket_batch_refuses_points_past_the_rung():
  rng = np.random.default_rng(1)
  batch = _random_batch(rng, counts=(100, 100), pcounts=(50, 50))
  batch["point_voxel"][0, 0] = 900  # not a prefix layout
  with pytest.raises(ValueError, match="prefix"):
    buckets.bucket_batch(batch, (256, 1024))


def test_frame_batch_uses_the_smallest_rung_that_holds_the_frame():
  cfg = make_config("nuscenes", name="t")
  pts = synthetic_frame(cfg, seed=0, num_points=6000)
  b = frame_batch(cfg, pts)
  nvox = int(b["voxel_mask"].sum())
  rungs = buckets.ladders_from_config(cfg.data)[0]
  assert b["voxel_mask"].shape[1] == buckets.rung_for(nvox, rungs) < int(cfg.data.max_voxels)
  cfg.data.capacity_buckets = []
  assert frame_batch(cfg, pts)["voxel_mask"].shape[1] == int(cfg.data.max_voxels)


def test_detector_same_outputs_on_bucketed_batch():
  """Padding rows are inert: the tiny teacher's eval forward (head outputs) and train-mode loss on
  a batch cut to its bucket (its first block on the cut rows, the later stages on the rows
  `buckets.stage_rows` gives) equal those on the same batch at full capacity in every stage."""
  from mambakd_jax.models.detector import build_detector, detector_loss, init_detector
  cfg = make_config("tiny", name="tiny")
  cap = 2 * int(cfg.data.max_voxels)
  cfg.data.max_voxels = cap
  clouds = [synthetic_frame(cfg, seed=s, num_points=1000) for s in (0, 1)]
  rng = np.random.default_rng(0)
  boxes = [np.concatenate([rng.uniform(-8, 8, (3, 2)), np.full((3, 1), -1.0), np.full((3, 3), 2.0),
                           np.zeros((3, 3))], 1) for _ in clouds]
  labels = [np.zeros(3, np.int32) for _ in clouds]
  full = make_point_batch(clouds, cfg, max_points=2048, max_voxels=cap, gt_boxes=boxes, gt_labels=labels)
  nv = int(full["voxel_mask"].sum(1).max())
  assert nv <= cap // 2, nv
  cut = buckets.bucket_batch(full, buckets.ladder(cap, [0.5, 1.0]), buckets.ladder(4096, [0.5, 1.0]))
  assert cut["voxel_mask"].shape[1] == cap // 2
  model = build_detector(cfg)
  variables = init_detector(cfg, jax.random.PRNGKey(0), full)

  def run(b):
    jb = {k: jnp.asarray(v) for k, v in b.items()}
    out = model.apply(variables, jb, train=False)
    train_out, _ = model.apply(variables, jb, train=True, mutable=["batch_stats"],
                               rngs={"dropout": jax.random.PRNGKey(1)})
    rows = jnp.asarray([out.block_voxels[0].capacity, out.voxels.capacity])
    return out.head, detector_loss(cfg, train_out, jb)[0], out.stats["dropped_voxels"], rows

  head_full, loss_full, drop_full, rows_full = jax.jit(run)(full)
  head_cut, loss_cut, drop_cut, rows_cut = jax.jit(run)(cut)
  # Batch 2: the first block's rows and the later stages' rows.
  stages = buckets.stage_rows(cap // 2, cap, int(cfg.model.backbone3d.num_blocks))
  assert stages[-1] > cap // 2, stages
  assert rows_full.tolist() == [2 * cap, 2 * cap]
  assert rows_cut.tolist() == [2 * cap // 2, 2 * stages[-1]], (rows_cut, stages)
  assert int(drop_full) == 0 and int(drop_cut) == 0, (int(drop_full), int(drop_cut))
  np.testing.assert_allclose(float(loss_cut), float(loss_full), rtol=1e-4)
  for a, b in zip(jax.tree.leaves(head_full), jax.tree.leaves(head_cut)):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-3, atol=1e-4)
