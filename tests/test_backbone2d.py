"""BaseBEVResBackbone: shapes for the LION config, and BasicBlock / deblocks vs a numpy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn
import pytest

from mambakd_jax.config import make_config
from mambakd_jax.models.backbone2d import BaseBEVResBackbone, BasicBlock, PatchConv


def _np_conv(x, k, stride, pad):
  """Naive cross-correlation: x (H, W, Ci), k (kh, kw, Ci, Co) -> (Ho, Wo, Co)."""
  x = np.pad(x, ((pad, pad), (pad, pad), (0, 0)))
  kh, kw = k.shape[:2]
  ho = (x.shape[0] - kh) // stride + 1
  wo = (x.shape[1] - kw) // stride + 1
  out = np.zeros((ho, wo, k.shape[3]))
  for i in range(ho):
    for j in range(wo):
      patch = x[i * stride:i * stride + kh, j * stride:j * stride + kw]
      out[i, j] = np.einsum("abc,abcd->d", patch, k)
  return out


def _np_bn(x, p, s, eps=1e-3):
  return (x - s["mean"]) / np.sqrt(s["var"] + eps) * p["scale"] + p["bias"]


def _randomise_stats(variables, rng):
  """Random BN scale/bias and running stats so eval mode is a non-trivial affine map."""
  params = jax.tree.map(lambda a: a + 0.1 * rng.normal(size=a.shape).astype(np.float32), variables["params"])
  stats = jax.tree.map(lambda a: np.abs(a + 0.3 * rng.normal(size=a.shape)).astype(np.float32),
                       variables["batch_stats"])
  return {"params": params, "batch_stats": stats}


@pytest.mark.parametrize("stride,downsample,cin", [(2, True, 3), (1, False, 4)])
def test_basic_block_vs_numpy(stride, downsample, cin):
  rng = np.random.default_rng(0)
  x = rng.normal(size=(1, 6, 6, cin)).astype(np.float32)
  blk = BasicBlock(4, stride, downsample)
  v = _randomise_stats(jax.jit(lambda k, a: blk.init(k, a, train=False))(jax.random.PRNGKey(0), x), rng)
  got = np.asarray(jax.jit(lambda v, a: blk.apply(v, a, train=False))(v, x))[0]
  p, s = v["params"], v["batch_stats"]
  y = _np_conv(x[0], np.asarray(p["conv1"]["kernel"]), stride, 1)
  y = np.maximum(_np_bn(y, p["bn1"], s["bn1"]), 0)
  y = _np_bn(_np_conv(y, np.asarray(p["conv2"]["kernel"]), 1, 1), p["bn2"], s["bn2"])
  if downsample:
    idt = _np_bn(_np_conv(x[0], np.asarray(p["down_conv"]["kernel"]), stride, 0), p["down_bn"], s["down_bn"])
  else:
    idt = x[0]
  np.testing.assert_allclose(got, np.maximum(y + idt, 0), rtol=1e-4, atol=1e-4)


def test_lion_config_shapes_and_bn_settings():
  cfg = make_config("tiny")
  b = cfg.model.bev
  net = BaseBEVResBackbone(b.layer_nums, b.layer_strides, b.num_filters, b.upsample_strides, b.num_upsample_filters)
  x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 16, 24, 8)), jnp.float32)
  v = jax.jit(lambda k, a: net.init(k, a, train=False))(jax.random.PRNGKey(0), x)
  # Train mode: running mean <- 0.99 * old + 0.01 * batch mean (PyTorch momentum 0.01), eps 1e-3.
  y, upd = jax.jit(lambda v, a: net.apply(v, a, train=True, mutable=["batch_stats"]))(v, x)
  assert y.shape == (2, 8, 12, sum(b.num_upsample_filters)) and net.out_stride == 2.0
  assert net.out_channels == y.shape[-1]
  h = jax.lax.conv_general_dilated(x, v["params"]["level0_block0"]["conv1"]["kernel"], (1, 1), ((1, 1), (1, 1)),
                                   dimension_numbers=("NHWC", "HWIO", "NHWC"))
  expect = 0.01 * np.asarray(h).mean(axis=(0, 1, 2))
  np.testing.assert_allclose(np.asarray(upd["batch_stats"]["level0_block0"]["bn1"]["mean"]), expect, atol=1e-5)
  # Deblock 0 is a stride-2 conv (upsample 0.5); deblock 2 a stride-2 transposed conv (upsample 2).
  assert v["params"]["deblock0_conv"]["kernel"].shape[:2] == (2, 2)
  assert v["params"]["deblock2_conv"]["kernel"].shape[:2] == (2, 2)
  assert "bias" not in v["params"]["deblock0_conv"]


def test_transposed_deblock_places_each_cell_in_its_own_block():
  # Stride-2 kernel-2 transposed conv: output block (2i:2i+2, 2j:2j+2) depends only on input cell (i, j).
  net = BaseBEVResBackbone([0], [1], [4], [2], [3])
  rng = np.random.default_rng(1)
  x = rng.normal(size=(1, 4, 4, 2)).astype(np.float32)
  v = jax.jit(lambda k, a: net.init(k, a, train=False))(jax.random.PRNGKey(0), x)
  fwd = jax.jit(lambda a: net.apply(v, a, train=False))
  y0 = np.asarray(fwd(x))
  x2 = x.copy()
  x2[0, 1, 2] += 5.0
  y1 = np.asarray(fwd(x2))
  assert y0.shape == (1, 8, 8, 3)
  diff = np.abs(y1 - y0).sum(-1)[0] > 1e-6
  # The level block is a 3x3 conv stack, so cell (1, 2) influences a neighbourhood of input cells;
  # the output rows/cols changed must be exactly the 2x upsampled footprint of that neighbourhood.
  rows, cols = np.nonzero(diff)
  assert rows.min() % 2 == 0 and (rows.max() + 1) % 2 == 0
  assert cols.min() % 2 == 0 and (cols.max() + 1) % 2 == 0


@pytest.mark.parametrize("size,stride,transpose,hw", [
    (1, 1, False, (5, 7)), (1, 2, False, (5, 7)), (2, 2, False, (6, 8)), (2, 2, False, (7, 9)),
    (3, 3, False, (7, 6)), (2, 2, True, (3, 5)), (1, 1, True, (4, 4))])
def test_patch_conv_is_flax_conv(size, stride, transpose, hw):
  # Same parameter tree and initial values as flax's conv; same output (up to float order).
  x = jnp.asarray(np.random.default_rng(2).normal(size=(2, *hw, 6)), jnp.float32)
  mine = PatchConv(5, size, stride, transpose=transpose)
  if transpose:
    ref = nn.ConvTranspose(5, (size, size), (stride, stride), padding="VALID", use_bias=False)
  else:
    ref = nn.Conv(5, (size, size), (stride, stride), padding="VALID", use_bias=False)
  v_mine, v_ref = mine.init(jax.random.PRNGKey(3), x), ref.init(jax.random.PRNGKey(3), x)
  assert jax.tree.structure(v_mine) == jax.tree.structure(v_ref)
  np.testing.assert_array_equal(np.asarray(v_mine["params"]["kernel"]), np.asarray(v_ref["params"]["kernel"]))
  v = {"params": {"kernel": jax.random.normal(jax.random.PRNGKey(4), v_ref["params"]["kernel"].shape)}}
  got, want = np.asarray(mine.apply(v, x)), np.asarray(ref.apply(v, x))
  assert got.shape == want.shape
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="stride == size"):
    PatchConv(5, 3, 2).init(jax.random.PRNGKey(0), x)


def test_bad_config_raises():
  with pytest.raises(ValueError, match="len"):
    BaseBEVResBackbone([1, 2], [1], [8, 8], [1, 1], [8, 8]).init(jax.random.PRNGKey(0), jnp.zeros((1, 8, 8, 4)), False)
  with pytest.raises(ValueError, match="different sizes"):
    net = BaseBEVResBackbone([0, 0], [1, 2], [4, 4], [1, 1], [4, 4])
    net.init(jax.random.PRNGKey(0), jnp.zeros((1, 8, 8, 4)), False)


def _sparse_map(rng, shape, frac):
  x = rng.normal(size=shape).astype(np.float32)
  x[rng.random(shape[:3]) > frac] = 0
  x[0, 0, 0] = 1.0          # corners: the taps that leave the map
  x[-1, -1, -1] = -2.0
  return x


@pytest.mark.parametrize("frac,chunk", [(0.1, 16), (0.0, 16), (1.0, 64)])
def test_occupied_convs_vs_numpy(frac, chunk):
  """conv3x3_occupied / dense_occupied against a naive float64 conv, over several loop chunks, an
  all-empty map (one occupied corner per sample only) and a fully occupied one."""
  from mambakd_jax.ops.bev import conv3x3_occupied, dense_occupied, occupied_cells
  rng = np.random.default_rng(3)
  x = _sparse_map(rng, (2, 13, 11, 5), frac)
  k3 = rng.normal(size=(3, 3, 5, 4)).astype(np.float32)
  k1 = rng.normal(size=(5, 4)).astype(np.float32)
  cells = occupied_cells(jnp.asarray(x), chunk)
  assert int(cells.count) == int(np.any(x != 0, axis=-1).sum())
  y3 = np.asarray(jax.jit(conv3x3_occupied)(jnp.asarray(x), jnp.asarray(k3), cells))
  y1 = np.asarray(jax.jit(dense_occupied)(jnp.asarray(x), jnp.asarray(k1), cells))
  for b in range(2):
    np.testing.assert_allclose(y3[b], _np_conv(x[b].astype(np.float64), k3.astype(np.float64), 1, 1),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(y1[b], x[b].astype(np.float64) @ k1, rtol=1e-5, atol=1e-5)


def test_occupied_first_block_is_the_dense_backbone():
  """At inference the first block's conv1 / shortcut on the occupied cells give the dense backbone's
  output (same variables); init creates the same parameters in both modes; training is dense."""
  cfg = make_config("tiny", name="teacher", width_3db=1, width_bb=1, width_dh=1, depth_3db=1)
  bev = cfg.model.bev
  kw = dict(layer_nums=tuple(bev.layer_nums), layer_strides=tuple(bev.layer_strides),
            num_filters=tuple(bev.num_filters), upsample_strides=tuple(bev.upsample_strides),
            num_upsample_filters=tuple(bev.num_upsample_filters))
  rng = np.random.default_rng(0)
  x = jnp.asarray(_sparse_map(rng, (2, 16, 16, 8), 0.15))
  occ, dense = BaseBEVResBackbone(**kw), BaseBEVResBackbone(**kw, occupied_first=False)
  v_eval = occ.init(jax.random.PRNGKey(0), x, train=False)
  v_train = dense.init(jax.random.PRNGKey(0), x, train=True)
  assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), v_eval, v_train))
  variables = _randomise_stats(v_eval, rng)
  out = occ.apply(variables, x, train=False)
  ref = dense.apply(variables, x, train=False)
  np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=2e-5, atol=2e-5)
  jaxpr = str(jax.make_jaxpr(lambda v: occ.apply(v, x, train=False))(variables))
  assert "while" in jaxpr
  g = jax.grad(lambda v: jnp.sum(occ.apply(v, x, train=True, mutable=["batch_stats"])[0]))(variables)
  assert all(np.isfinite(np.asarray(a)).all() for a in jax.tree.leaves(g))
