"""Tests of the detector assembly (models/detector.py), the pruning depth mapping and the
complexity helpers (bench/complexity.py).

References: hand-made scenes (points filled into known boxes), closed-form parameter counts of
the LION / MBB layers written from the architecture spec, numpy voxelization counts.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mambakd_jax.bench.complexity import count_params, make_point_batch, stack_sweeps
from mambakd_jax.config import make_config
from mambakd_jax.models.detector import build_detector, detector_decode, detector_loss, init_detector


def scene(config, boxes, labels, points_per_box=150, ground=200, seed=0, max_points=None, max_voxels=1024):
  """Batch of one scene: uniform points inside each box (x, y, z, dx, dy, dz, yaw, vx, vy) + ground."""
  rng = np.random.default_rng(seed)
  pts = []
  r = config.data.point_cloud_range
  for bx in boxes:
    u = rng.uniform(-0.5, 0.5, size=(points_per_box, 3)) * bx[3:6]
    cs, sn = np.cos(bx[6]), np.sin(bx[6])
    x = bx[0] + u[:, 0] * cs - u[:, 1] * sn
    y = bx[1] + u[:, 0] * sn + u[:, 1] * cs
    pts.append(np.stack([x, y, bx[2] + u[:, 2], np.full_like(x, 50.0), np.zeros_like(x)], 1))
  g = np.stack([rng.uniform(r[0], r[3], ground), rng.uniform(r[1], r[4], ground), np.full(ground, r[2] + 0.4),
                np.full(ground, 5.0), np.zeros(ground)], 1)
  pts = np.concatenate(pts + [g]).astype(np.float32)
  return make_point_batch([pts], config, max_points=max_points or len(pts), max_voxels=max_voxels,
                          gt_boxes=[np.asarray(boxes, np.float32)], gt_labels=[np.asarray(labels)])


def small_config():
  """The tiny scale with one MBB and a 32 x 32 x 8 grid, for a fast overfitting run."""
  c = make_config("tiny")
  c.data.point_cloud_range = [-6.4, -6.4, -3.0, 6.4, 6.4, 1.0]
  b = c.model.backbone3d
  b.num_blocks = 1
  b.depths = [1]
  b.shallow_layers = [1]
  b.window_shapes = [[8, 8, 8]]
  b.group_sizes = [64]
  b.dow_strides_z = [4]
  b.d_state = 8
  c.model.head.num_proposals = 8
  c.model.head.max_detections = 8
  return c


def test_tiny_teacher_output_structure():
  """The full tiny teacher: every DetectorOutput field, loss terms and decoding (abstractly)."""
  c = make_config("tiny")
  boxes = [[3.0, 2.0, -1.0, 4.0, 1.8, 1.6, 0.3, 0.0, 0.0]]
  batch = {k: jnp.asarray(v) for k, v in scene(c, boxes, [0], max_voxels=512).items()}
  model = build_detector(c)

  def run(b):
    out, variables = model.init_with_output({"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)},
                                            b, train=False)
    loss, metrics = detector_loss(c, out, b)
    return out, variables, loss, metrics, detector_decode(c, out)

  out, variables, loss, metrics, det = jax.eval_shape(run, batch)
  assert set(variables) == {"params", "batch_stats"}
  assert set(variables["params"]) == {"vfe", "backbone3d", "backbone2d", "head"}
  k = len(c.data.class_names)
  q = int(c.model.head.num_proposals)
  assert out.head.heatmap.shape == (1, 32, 32, k)
  assert out.head.query_logits.shape == (1, q, k) and out.head.query_boxes.shape == (1, q, 10)
  # A batch below the config's max_voxels: the first block on its 512 rows, the dows write room for
  # diffusion (1.8x, then at most 2.5x the rung).
  assert out.block_voxels[0].features.shape == (512, 16) and out.block_voxels[1].features.shape == (1024, 16)
  assert out.voxels.features.shape == (1280, 16) and out.voxels.spatial_shape == (2, 64, 64)
  assert len(out.block_voxels) == 2 and out.block_voxels[1].spatial_shape == (4, 64, 64)
  assert out.bev_in.shape == (1, 64, 64, 32) and out.bev.shape == (1, 32, 32, 48)
  assert loss.shape == () and "dropped_voxels" in metrics and "num_voxels" in metrics
  assert det.boxes.shape == (1, int(c.model.head.max_detections), 9)


@pytest.mark.slow
def test_detector_overfits_one_scene():
  c = small_config()
  boxes = np.array([[2.5, 1.5, -1.0, 4.0, 1.8, 1.6, 0.3, 0.0, 0.0],
                    [-3.0, -2.5, -1.2, 0.8, 0.8, 1.7, 0.0, 0.0, 0.0]], np.float32)
  labels = np.array([0, 8])
  batch = {k: jnp.asarray(v) for k, v in scene(c, boxes, labels, max_voxels=512).items()}
  model = build_detector(c)
  variables = init_detector(c, jax.random.PRNGKey(0), batch)
  opt = optax.adam(4e-3)

  @jax.jit
  def step(params, bstats, opt_state, b, key):
    def loss_fn(p):
      out, new = model.apply({"params": p, "batch_stats": bstats}, b, train=True, mutable=["batch_stats"],
                             rngs={"dropout": key})
      loss, metrics = detector_loss(c, out, b)
      return loss, (new["batch_stats"], metrics)
    (loss, (bstats, metrics)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), bstats, opt_state, loss, metrics

  params, bstats = variables["params"], variables["batch_stats"]
  opt_state = opt.init(params)
  losses = []
  for i in range(250):
    params, bstats, opt_state, loss, metrics = step(params, bstats, opt_state, batch, jax.random.PRNGKey(i))
    losses.append(float(loss))
  assert np.isfinite(losses).all()
  assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])
  assert int(metrics["dropped_voxels"]) == 0

  det = jax.jit(lambda p, s, b: detector_decode(c, model.apply({"params": p, "batch_stats": s}, b, train=False)))(
      params, bstats, batch)
  pb, pl, pm = np.asarray(det.boxes[0]), np.asarray(det.labels[0]), np.asarray(det.mask[0])
  top, top_l = pb[:4][pm[:4]], pl[:4][pm[:4]]  # the 4 best detections (score order)
  for g, lab in zip(boxes, labels):
    d = np.linalg.norm(top[:, :2] - g[None, :2], axis=1)
    j = int(np.argmin(d))
    assert d[j] < 0.5, (g, top)
    assert top_l[j] == lab
    np.testing.assert_allclose(top[j, 3:6], g[3:6], rtol=0.35)


# ----------------------------------------------------------------------------- parameter counts
def _mamba(c, d_state=16, d_conv=4, expand=2):
  e, r = expand * c, math.ceil(c / 16)
  return (c * 2 * e + 2 * (e * d_conv + e) + 2 * e * (r + 2 * d_state) + 2 * (r * e + e) + 2 * e * d_state
          + 2 * e + e * c + 2 * c)


def _backbone3d_reference(b):
  """Closed-form parameter count of MambaBackbone3D from the spec (LION's blocks, paper Fig. 2)."""
  c = int(b.feature_dim)
  layer = 2 * _mamba(c, int(b.d_state), int(b.d_conv), int(b.expand))
  merge = 27 * c * c + 4 * c                  # subm conv (no bias) + 2 LayerNorms
  pos = (3 * c + c) + 2 * c + (c * c + c)     # Linear, BN (scale, bias), Linear
  total = 0
  for i in range(int(b.num_blocks)):
    d, s = int(b.depths[i]), int(b.shallow_layers[i])
    if "deep" in b.branches:
      total += d * (pos + layer + merge) + d * (layer + 2 * c)
    if "shallow" in b.branches:
      total += 27 * c * c + c + s * layer + 2 * c
    total += merge                            # dow
  return total + layer                        # linear_out


def test_backbone_param_count_matches_closed_form():
  for depth in (1.0, 0.5, 0.25):
    c = make_config("tiny", width_3db=0.5, depth_3db=depth)
    _, parts = count_params(c, by_module=True)
    assert parts["backbone3d"] == _backbone3d_reference(c.model.backbone3d)


def test_depth_pruning_mapping():
  t = make_config("nuscenes").model.backbone3d
  d = make_config("nuscenes", depth_3db=0.5).model.backbone3d
  g = make_config("nuscenes", depth_3db=0.25).model.backbone3d
  assert (t.num_blocks, list(t.depths), list(t.shallow_layers)) == (4, [2] * 4, [1] * 4)
  assert (d.num_blocks, list(d.depths), list(d.shallow_layers)) == (2, [1, 1], [1, 1])
  assert (g.num_blocks, list(g.depths), list(g.shallow_layers)) == (2, [1, 1], [0, 0])
  # the final grid height (BEV input) is kept
  assert math.prod(t.dow_strides_z) == math.prod(d.dow_strides_z) == math.prod(g.dow_strides_z) == 16
  assert list(d.window_shapes) == [[13, 13, 32], [13, 13, 8]] and list(d.group_sizes) == [4096, 1024]


def test_point_batch_and_sweeps():
  c = make_config("tiny")
  p = np.array([[0.1, 0.1, -1.2, 1.0], [0.15, 0.12, -1.3, 2.0], [5.0, 5.0, 0.0, 3.0], [100.0, 0.0, 0.0, 1.0]],
               np.float32)
  b = make_point_batch([p], c, max_voxels=8)
  assert b["points"].shape == (1, 4, 5) and b["point_mask"].sum() == 4
  assert b["voxel_mask"].sum() == 2 and b["point_voxel"][0, 3] == -1
  assert b["point_voxel"][0, 0] == b["point_voxel"][0, 1]
  s = stack_sweeps(p, num_sweeps=3, step_m=0.5, dt_s=0.05)
  assert s.shape == (12, 5)
  np.testing.assert_allclose(s[8:, 0], p[:, 0] - 1.0)
  np.testing.assert_allclose(s[8:, 4], 0.1)
