"""distill_step: gradients reach the student and projector only, the teacher is untouched, KD decreases.

Uses a tiny stand-in detector (flax, returns a DetectorOutput) so that the step is tested on its own;
the stand-in and `make_batch` are imported by test_resume.py / test_sharding.py too.
"""

from typing import Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.models.outputs import DetectorOutput, HeadOutput
from mambakd_jax.ops.voxels import SparseVoxels

GRID = (4, 16, 16)                         # (Z, Y, X)
VOXEL = (0.5, 0.5, 1.0)
PCR = (-4.0, -4.0, -2.0, 4.0, 4.0, 2.0)
NUM_CLASSES = 3
NUM_QUERIES = 4


class StandIn(nn.Module):
  """Voxel MLP + BatchNorm -> SparseVoxels; BEV scatter -> heatmap; pooled queries. Width `width`."""
  width: int = 8

  @nn.compact
  def __call__(self, batch, train: bool) -> DetectorOutput:
    b, v, _ = batch["voxel_coords"].shape
    zyx = batch["voxel_coords"].reshape(b * v, 3)
    mask = batch["voxel_mask"].reshape(b * v)
    bidx = jnp.repeat(jnp.arange(b, dtype=jnp.int32), v)
    coords = jnp.concatenate([bidx[:, None], zyx], axis=1)
    pos = zyx.astype(jnp.float32) / jnp.asarray(GRID, jnp.float32)
    x = nn.relu(nn.Dense(self.width, name="vfe")(jnp.concatenate([pos, jnp.sin(6 * pos)], -1)))
    x = nn.BatchNorm(use_running_average=not train, momentum=0.9, name="bn")(x)
    x = jnp.tanh(nn.Dense(self.width, name="mix")(x))
    x = jnp.where(mask[:, None], x, 0)
    vox = SparseVoxels(x, coords, mask, GRID, b)
    cell = zyx[:, 1] * GRID[2] + zyx[:, 2]
    seg = jnp.where(mask, bidx * GRID[1] * GRID[2] + cell, b * GRID[1] * GRID[2])
    bev = jax.ops.segment_sum(x, seg, num_segments=b * GRID[1] * GRID[2] + 1)[:-1]
    bev = bev.reshape(b, GRID[1], GRID[2], self.width)
    hm = nn.Dense(NUM_CLASSES, name="hm")(bev)
    pooled = jnp.mean(bev, axis=(1, 2))
    ql = nn.Dense(NUM_QUERIES * NUM_CLASSES, name="qcls")(pooled).reshape(b, NUM_QUERIES, NUM_CLASSES)
    qb = nn.Dense(NUM_QUERIES * 10, name="qbox")(pooled).reshape(b, NUM_QUERIES, 10)
    base = jnp.asarray([8.0, 8.0, 0.0, 0.5, 0.5, 0.3, 0.0, 1.0, 0.0, 0.0])
    qb = qb + base + jnp.arange(NUM_QUERIES)[:, None] * jnp.asarray([1.0] + [0.0] * 9)
    zeros = jnp.zeros((b, NUM_QUERIES), jnp.int32)
    head = HeadOutput(hm, ql, qb, jnp.zeros((b, NUM_QUERIES)), zeros, zeros, jnp.zeros((b, NUM_QUERIES)))
    return DetectorOutput(head=head, voxels=vox, block_voxels=(vox,), bev=bev)


def standin_loss(out: DetectorOutput, batch) -> Tuple[jax.Array, dict]:
  """Heatmap regression to GT cells + query class/box regression to the first GT box."""
  b = out.bev.shape[0]
  gt = batch["gt_boxes"]
  cx = jnp.clip(((gt[..., 0] - PCR[0]) / VOXEL[0]).astype(jnp.int32), 0, GRID[2] - 1)
  cy = jnp.clip(((gt[..., 1] - PCR[1]) / VOXEL[1]).astype(jnp.int32), 0, GRID[1] - 1)
  lab = jnp.clip(batch["gt_labels"], 0, NUM_CLASSES - 1)
  tgt = jnp.zeros_like(out.head.heatmap)
  bi = jnp.broadcast_to(jnp.arange(b)[:, None], cx.shape)
  tgt = tgt.at[bi, cy, cx, lab].max(batch["gt_mask"].astype(jnp.float32))
  hm = jnp.mean(jnp.square(jax.nn.sigmoid(out.head.heatmap) - tgt))
  code = jnp.concatenate([gt[:, :1, :2] / 0.5, gt[:, :1, 2:3], jnp.log(gt[:, :1, 3:6]),
                          jnp.sin(gt[:, :1, 6:7]), jnp.cos(gt[:, :1, 6:7]), gt[:, :1, 7:9]], -1)
  box = jnp.mean(jnp.square(out.head.query_boxes - code))
  loss = hm + 0.01 * box
  return loss, {"hm": hm, "box": box}


def make_batch(seed: int, b: int = 2, v: int = 48, m: int = 3, p: int = 8) -> dict:
  """A random but valid batch per data/batch.py: unique voxel coords, boxes around some of them."""
  rng = np.random.default_rng(seed)
  z, y, x = GRID
  coords = np.zeros((b, v, 3), np.int32)
  vmask = np.zeros((b, v), bool)
  boxes = np.zeros((b, m, 9), np.float32)
  labels = np.full((b, m), -1, np.int32)
  gmask = np.zeros((b, m), bool)
  for i in range(b):
    n = int(rng.integers(v // 2, v + 1))
    flat = rng.choice(z * y * x, size=n, replace=False)
    coords[i, :n] = np.stack(np.unravel_index(flat, GRID), -1)
    vmask[i, :n] = True
    k = int(rng.integers(1, m + 1))
    boxes[i, :k, :2] = rng.uniform(-3, 3, size=(k, 2))
    boxes[i, :k, 2] = 0.0
    boxes[i, :k, 3:6] = rng.uniform(1.5, 3.0, size=(k, 3))
    boxes[i, :k, 6] = rng.uniform(-np.pi, np.pi, size=k)
    labels[i, :k] = rng.integers(0, NUM_CLASSES, size=k)
    gmask[i, :k] = True
  return {"points": rng.normal(size=(b, p, 5)).astype(np.float32), "point_mask": np.ones((b, p), bool),
          "point_voxel": np.zeros((b, p), np.int32), "voxel_coords": coords, "voxel_mask": vmask,
          "gt_boxes": boxes, "gt_labels": labels, "gt_mask": gmask}


def standin_fns(width: int = 8):
  from mambakd_jax.train.loop import ModelFns, flax_apply
  module = StandIn(width=width)
  return ModelFns(init=lambda rng, batch: module.init({"params": rng}, batch, False),
                  apply=flax_apply(module), loss=standin_loss)


class StandInDataset:
  """In-memory dataset with `__len__` / `get_batch(indices, epoch, rng)` like data/pipeline.py."""

  def __init__(self, n: int = 8, seed: int = 0):
    self.samples = [make_batch(seed * 1000 + i, b=1) for i in range(n)]

  def __len__(self):
    return len(self.samples)

  def get_batch(self, indices, epoch, rng):
    out = {k: np.concatenate([self.samples[int(i)][k] for i in indices]) for k in self.samples[0]}
    out["points"] = out["points"] + rng.normal(scale=0.01, size=out["points"].shape).astype(np.float32)
    return out


# ----------------------------------------------------------------------------------------------- tests

def _setup(projector_kind="conv1x1", box_aware=True, lr=0.01):
  from mambakd_jax.config import make_config
  from mambakd_jax.distill import projectors
  from mambakd_jax.distill.step import DistillSpec, paper_method
  from mambakd_jax.train.loop import create_state
  from mambakd_jax.train.step import init_kd_params
  cfg = make_config("tiny")
  cfg.train.lr = lr
  spec = DistillSpec(box_aware=box_aware, voxel_size=VOXEL, point_cloud_range=PCR, head_stride=1.0)
  teacher, student = standin_fns(16), standin_fns(8)
  batch = make_batch(0)
  t_vars = jax.jit(teacher.init)(jax.random.PRNGKey(1), batch)
  s_vars = jax.jit(student.init)(jax.random.PRNGKey(2), batch)
  proj = projectors.make_projector(projector_kind, 16, cfg.model)
  if projector_kind in ("mamba", "transformer"):
    proj = proj.clone(window_shape=(8, 8, 2), group_size=16)
  p_params = jax.jit(lambda v, tv, b, r: init_kd_params(paper_method(proj, spec), student, v, teacher, tv, b, r))(
      s_vars, t_vars, batch, jax.random.PRNGKey(3))
  state = jax.jit(lambda v, p, r: create_state(cfg.train, v, 20, r, {"projector": p}))(
      s_vars, p_params, jax.random.PRNGKey(4))
  return cfg, spec, teacher, student, proj, t_vars, state, batch


@pytest.fixture(scope="module")
def setup_conv():
  items = _setup("conv1x1", lr=0.02)
  cfg, spec, teacher, student, proj, t_vars, state, batch = items
  return items + (jax.jit(distill_step(student, teacher, proj, spec)),)


def distill_step(student, teacher, proj, spec, teacher_decode=None, one_function=True):
  """The paper's KD step (train.step.make_step with distill.step.paper_method): step(state,
  teacher_variables, batch), or step(state, teacher_out, batch) with one_function=False."""
  from mambakd_jax.distill.step import paper_method
  from mambakd_jax.train.step import make_step
  kd = paper_method(proj, spec, teacher_decode)
  return make_step(student, None, kd, teacher if one_function else None)


def _changed(a, b):
  return any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_gradients_reach_student_and_projector_only(setup_conv):
  cfg, spec, teacher, student, proj, t_vars, state, batch, step = setup_conv
  t_before = jax.tree.map(np.array, t_vars)
  new, metrics = step(state, t_vars, batch)
  assert float(metrics["kd_num_common"]) > 0 and float(metrics["kd_feat"]) > 0
  assert float(metrics["grad_norm_projector"]) > 0
  for a, b in zip(jax.tree.leaves(t_before), jax.tree.leaves(t_vars)):
    np.testing.assert_array_equal(a, np.asarray(b))          # teacher bit-identical
  assert _changed(new.params["projector"], state.params["projector"])
  assert _changed(new.params["detector"], state.params["detector"])
  # The KD gradient w.r.t. the teacher variables is exactly zero.
  from mambakd_jax.distill.step import kd_losses

  def kd_of_teacher(tv):
    t_out, _ = teacher.apply(tv, batch, False, None)
    s_out, _ = student.apply({"params": state.params["detector"], "batch_stats": state.batch_stats}, batch,
                             False, None)
    k = kd_losses(spec, proj, state.params["projector"], jax.lax.stop_gradient(t_out), s_out, batch, False)
    return k["kd_feat"] + k["kd_head"]
  g = jax.jit(jax.grad(kd_of_teacher))(t_vars)
  assert all(float(jnp.abs(x).sum()) == 0.0 for x in jax.tree.leaves(g))


def test_mamba_projector_step():
  cfg, spec, teacher, student, proj, t_vars, state, batch = _setup("mamba")
  new, metrics = jax.jit(distill_step(student, teacher, proj, spec))(state, t_vars, batch)
  assert np.isfinite(float(metrics["loss"])) and float(metrics["grad_norm_projector"]) > 0
  assert _changed(new.params["projector"], state.params["projector"])


def test_two_executables_equal_one(setup_conv):
  """The pipeline jits the teacher forward and the student's KD step separately: the same update
  as the one-function step."""
  from mambakd_jax.train.step import teacher_forward
  cfg, spec, teacher, student, proj, t_vars, state, batch, step = setup_conv
  one_state, one_m = step(state, t_vars, batch)
  t_out = jax.jit(teacher_forward(teacher))(t_vars, batch)
  two_state, two_m = jax.jit(distill_step(student, teacher, proj, spec, one_function=False))(state, t_out, batch)
  for a, b in zip(jax.tree.leaves(one_state.params), jax.tree.leaves(two_state.params)):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-7)
  np.testing.assert_allclose(float(two_m["loss"]), float(one_m["loss"]), rtol=1e-6)


def test_total_loss_composition(setup_conv):
  cfg, spec, teacher, student, proj, t_vars, state, batch, step = setup_conv
  _, m = step(state, t_vars, batch)
  expect = float(m["loss_gt"]) + spec.alpha * float(m["kd_feat"]) + spec.beta * float(m["kd_head"])
  np.testing.assert_allclose(float(m["loss"]), expect, rtol=1e-5)
  np.testing.assert_allclose(float(m["kd_head"]), float(m["kd_cls"]) + float(m["kd_reg"]) + float(m["kd_hm"]),
                             rtol=1e-5)


def test_twenty_steps_reduce_kd_loss(setup_conv):
  cfg, spec, teacher, student, proj, t_vars, state, _, step = setup_conv
  data = [make_batch(100 + i) for i in range(4)]
  first = None
  for i in range(20):
    state, m = step(state, t_vars, data[i % 4])
    if i < 4:
      first = (first or 0.0) + float(m["kd_feat"]) / 4
  last = 0.0
  for b in data:   # evaluate after training on the same four batches
    _, m = step(state, t_vars, b)
    last += float(m["kd_feat"]) / 4
  assert last < 0.7 * first, (first, last)


def test_bad_feature_source(setup_conv):
  from mambakd_jax.distill.step import select_level
  cfg, spec, teacher, student, proj, t_vars, state, batch, step = setup_conv
  o, _ = teacher.apply(t_vars, batch, False, None)
  with pytest.raises(ValueError, match="block"):
    select_level(o, "block7")
  with pytest.raises(ValueError, match="feature_source"):
    select_level(o, "middle")


@pytest.mark.parametrize("kind", ["conv1x1", "mlp", "transformer", "mamba"])
def test_projectors_shape_and_inert_padding(kind):
  from mambakd_jax.distill import projectors
  batch = make_batch(7)
  out, _ = standin_fns(8).apply(jax.jit(standin_fns(8).init)(jax.random.PRNGKey(0), batch), batch, False, None)
  vox = out.voxels
  proj = projectors.make_projector(kind, 12)
  if kind in ("mamba", "transformer"):
    proj = proj.clone(window_shape=(8, 8, 2), group_size=16)
  params = jax.jit(lambda v: proj.init(jax.random.PRNGKey(1), v, False))(vox)
  fwd = jax.jit(lambda p, v: proj.apply(p, v, False))
  y = fwd(params, vox)
  assert y.features.shape == (vox.capacity, 12)
  mask = np.asarray(vox.mask)
  assert np.all(np.asarray(y.features)[~mask] == 0)
  # Garbage in padded rows does not change any valid output.
  noisy = vox.replace(features=jnp.where(vox.mask[:, None], vox.features, 123.0))
  np.testing.assert_allclose(np.asarray(fwd(params, noisy).features)[mask], np.asarray(y.features)[mask],
                             rtol=1e-5, atol=1e-5)


def test_unknown_projector():
  from mambakd_jax.distill import projectors
  with pytest.raises(ValueError, match="unknown projector"):
    projectors.make_projector("rnn", 8)


def test_box_source_teacher_and_union_regions(setup_conv):
  """KD regions from the teacher's detections: detections equal to the GT boxes give the GT
  regions ("teacher" and "union" == "gt"); detections under the score threshold give none
  ("teacher": nothing distilled; "union" == "gt")."""
  import dataclasses
  from mambakd_jax.models.heads.common import Detections
  from mambakd_jax.train.step import teacher_forward
  cfg, spec, teacher, student, proj, t_vars, state, batch, step = setup_conv
  t_out = jax.jit(teacher_forward(teacher))(t_vars, batch)

  def decode_as(score):
    return lambda out: Detections(boxes=jnp.asarray(batch["gt_boxes"]), scores=jnp.full(batch["gt_mask"].shape, score),
                                  labels=jnp.asarray(batch["gt_labels"]), mask=jnp.asarray(batch["gt_mask"]))

  def metrics(source, decode=None):
    sp = dataclasses.replace(spec, box_source=source, teacher_box_score=0.5)
    return jax.jit(distill_step(student, teacher, proj, sp, decode, one_function=False))(state, t_out, batch)[1]

  gt = metrics("gt")
  assert int(gt["kd_num_common"]) > 0
  for source, score, expect in (("teacher", 0.9, gt), ("union", 0.9, gt), ("union", 0.1, gt)):
    m = metrics(source, decode_as(score))
    assert int(m["kd_num_common"]) == int(expect["kd_num_common"]), (source, score)
    np.testing.assert_allclose(float(m["kd_feat"]), float(expect["kd_feat"]), rtol=1e-6, err_msg=source)
  low = metrics("teacher", decode_as(0.1))
  assert int(low["kd_num_common"]) == 0 and float(low["kd_feat"]) == 0.0
  with pytest.raises(ValueError, match="needs teacher_decode"):
    metrics("teacher")
  with pytest.raises(ValueError, match="box_source must be one of"):
    metrics("boxes", decode_as(1.0))


def test_unlabelled_frame_distilled_through_teacher_regions(setup_conv):
  """A frame with labelled=False and no boxes: GT regions give it no box-aware KD; "union" regions
  from teacher detections (here: its true boxes) give it exactly the GT regions it would have had."""
  import dataclasses
  from mambakd_jax.models.heads.common import Detections
  from mambakd_jax.train.step import teacher_forward
  cfg, spec, teacher, student, proj, t_vars, state, batch, step = setup_conv
  t_out = jax.jit(teacher_forward(teacher))(t_vars, batch)
  stripped = dict(batch)
  stripped["gt_mask"] = np.asarray(batch["gt_mask"]).copy()
  stripped["gt_mask"][1] = False
  stripped["labelled"] = np.array([True, False])
  only0 = dict(stripped)
  only0.pop("labelled")

  def decode(out):   # the teacher "detects" every true box of both frames
    return Detections(boxes=jnp.asarray(batch["gt_boxes"]), scores=jnp.full(batch["gt_mask"].shape, 0.9),
                      labels=jnp.asarray(batch["gt_labels"]), mask=jnp.asarray(batch["gt_mask"]))

  def metrics(source, b):
    sp = dataclasses.replace(spec, box_source=source, teacher_box_score=0.5)
    return jax.jit(distill_step(student, teacher, proj, sp, decode if source != "gt" else None,
                                one_function=False))(state, t_out, b)[1]

  full, gt_only, union = metrics("gt", batch), metrics("gt", stripped), metrics("union", stripped)
  assert 0 < int(gt_only["kd_num_common"]) < int(full["kd_num_common"])
  assert int(gt_only["kd_num_common"]) == int(metrics("gt", only0)["kd_num_common"])
  assert int(union["kd_num_common"]) == int(full["kd_num_common"])
  np.testing.assert_allclose(float(union["kd_feat"]), float(full["kd_feat"]), rtol=1e-6)
