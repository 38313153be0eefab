"""MambaBlock against an independent numpy implementation that really flips the sequence."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.models import mamba as mamba_lib
from mambakd_jax.models.mamba import MambaBlock, mamba_block_param_count

D_MODEL, D_STATE = 8, 4


def _silu(x):
  return x / (1.0 + np.exp(-x))


def _softplus(x):
  return np.log1p(np.exp(x))


def np_causal_conv(x, kernel, bias):
  """x (L, C), kernel (K, C): out[t] = bias + sum_k kernel[k] * x[t - (K-1) + k]."""
  k_size = kernel.shape[0]
  out = np.tile(bias, (x.shape[0], 1)).astype(np.float64)
  for t in range(x.shape[0]):
    for k in range(k_size):
      s = t - (k_size - 1) + k
      if s >= 0:
        out[t] += kernel[k] * x[s]
  return out


def np_ssm(u, dt, A, B, C, D, z):
  """Forward selective scan of one sequence, float64 loops. u, dt, z (L, d); B, C (L, n)."""
  h = np.zeros(A.shape)
  y = np.zeros(u.shape)
  for t in range(u.shape[0]):
    h = np.exp(dt[t][:, None] * A) * h + (dt[t] * u[t])[:, None] * B[t][None]
    y[t] = (h @ C[t] + D * u[t]) * _silu(z[t])
  return y


def np_direction(p, x_in, z, suffix, n_state):
  conv = p[f"conv1d{suffix}"]
  u = _silu(np_causal_conv(x_in, conv["kernel"], conv["bias"]))
  x_dbl = u @ p[f"x_proj{suffix}"]["kernel"]
  rank = x_dbl.shape[1] - 2 * n_state
  dt_low, b_mat, c_mat = x_dbl[:, :rank], x_dbl[:, rank:rank + n_state], x_dbl[:, rank + n_state:]
  dtp = p[f"dt_proj{suffix}"]
  dt = _softplus(dt_low @ dtp["kernel"] + dtp["bias"])
  a_log = p["A_b_log" if suffix else "A_log"]
  d_skip = p["D_b" if suffix else "D"]
  return np_ssm(u, dt, -np.exp(a_log), b_mat, c_mat, d_skip, z)


def np_block(params, x, n_state=D_STATE):
  """Reference block for one all-valid sequence x (L, C): the backward direction literally runs
  the forward recurrence on the flipped x and z and flips the result back."""
  p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params["params"])
  x = np.asarray(x, np.float64)
  xz = x @ p["in_proj"]["kernel"]
  d_inner = xz.shape[1] // 2
  x_in, z = xz[:, :d_inner], xz[:, d_inner:]
  y_f = np_direction(p, x_in, z, "", n_state)
  y_b = np_direction(p, x_in[::-1], z[::-1], "_b", n_state)[::-1]
  out = (y_f + y_b) @ p["out_proj"]["kernel"]
  mu = out.mean(-1, keepdims=True)
  var = ((out - mu) ** 2).mean(-1, keepdims=True)
  out = (out - mu) / np.sqrt(var + 1e-5) * p["norm"]["scale"] + p["norm"]["bias"]
  return x + out


def _init(block, g=2, length=6, seed=0):
  x = jax.random.normal(jax.random.PRNGKey(seed), (g, length, block.d_model))
  return jax.jit(block.init)(jax.random.PRNGKey(seed + 1), x, jnp.ones((g, length), bool))


_JITTED = {}


def _apply(block, params, x, mask=None, deterministic=True, rngs=None):
  """block.apply under one cached jit per (block, deterministic)."""
  key = (block, deterministic)
  if key not in _JITTED:
    _JITTED[key] = jax.jit(lambda p, x, m, r: block.apply(p, x, m, deterministic=deterministic,
                                                          rngs=r))
  return np.asarray(_JITTED[key](params, x, mask, rngs))


BLOCK = MambaBlock(D_MODEL, d_state=D_STATE)


@pytest.fixture(scope="module")
def params():
  """Randomised parameters of BLOCK (so the two directions really differ)."""
  return _randomize(_init(BLOCK), 3)


def _randomize(params, seed):
  """Perturbs every parameter so that the two directions really differ."""
  leaves, tree = jax.tree_util.tree_flatten(params)
  keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
  leaves = [a + 0.1 * jax.random.normal(k, a.shape) for a, k in zip(leaves, keys)]
  return jax.tree_util.tree_unflatten(tree, leaves)


@pytest.mark.parametrize("d_model,d_state,d_conv,expand", [(8, 4, 4, 2), (20, 16, 3, 1),
                                                           (33, 8, 4, 3)])
def test_param_count_closed_form(d_model, d_state, d_conv, expand):
  block = MambaBlock(d_model, d_state=d_state, d_conv=d_conv, expand=expand)
  shapes = jax.eval_shape(block.init, jax.random.PRNGKey(0), jnp.zeros((1, 5, d_model)),
                          jnp.ones((1, 5), bool))
  n = sum(math.prod(a.shape) for a in jax.tree_util.tree_leaves(shapes))
  assert n == mamba_block_param_count(d_model, d_state, d_conv, expand)


def test_lion_param_count_d128():
  # LION's Mamba layer at d_model 128 (mamba-ssm's Mamba block, expand 2): in 128*512, out 256*128, per direction conv 4*256+256,
  # x_proj 256*40, dt_proj 8*256+256, A_log 256*16, D 256; LayerNorm 2*128.
  per_dir = 4 * 256 + 256 + 256 * 40 + 8 * 256 + 256 + 256 * 16 + 256
  assert mamba_block_param_count(128, 16, 4, 2) == 128 * 512 + 256 * 128 + 2 * per_dir + 256


def test_initialisation_follows_mamba_ssm():
  block = MambaBlock(32, d_state=16)
  p = _init(block, g=1, length=2)["params"]
  expect_a = np.log(np.tile(np.arange(1, 17, dtype=np.float64), (64, 1)))
  for name in ("A_log", "A_b_log"):
    np.testing.assert_allclose(np.asarray(p[name]), expect_a, rtol=1e-6)
  for name in ("D", "D_b"):
    np.testing.assert_array_equal(np.asarray(p[name]), np.ones(64))
  rank = 2  # ceil(32 / 16)
  for name in ("dt_proj", "dt_proj_b"):
    dt = _softplus(np.asarray(p[name]["bias"], np.float64))
    assert dt.min() >= 1e-3 * (1 - 1e-4) and dt.max() <= 0.1 * (1 + 1e-4)
    assert np.abs(np.asarray(p[name]["kernel"])).max() <= rank ** -0.5
  assert np.abs(np.asarray(p["conv1d"]["kernel"])).max() <= 0.5  # 1/sqrt(K=4)
  assert np.abs(np.asarray(p["in_proj"]["kernel"])).max() <= 32 ** -0.5
  assert np.abs(np.asarray(p["out_proj"]["kernel"])).max() <= 64 ** -0.5
  lion = MambaBlock(32, d_state=16, lion_dt_proj_b_init=True)
  pl = _init(lion, g=1, length=2)["params"]
  assert np.abs(np.asarray(pl["dt_proj_b"]["bias"])).max() <= rank ** -0.5
  assert _softplus(np.asarray(pl["dt_proj_b"]["bias"])).min() > 0.3  # torch default, not dt init


def test_anti_causal_conv_equals_flipped_causal_conv():
  rng = np.random.default_rng(0)
  x = rng.standard_normal((2, 7, 3)).astype(np.float32)
  kernel = rng.standard_normal((4, 3)).astype(np.float32)
  bias = rng.standard_normal(3).astype(np.float32)
  fwd = mamba_lib.depthwise_conv1d(jnp.asarray(x), kernel, bias)
  bwd = mamba_lib.depthwise_conv1d(jnp.asarray(x), kernel, bias, anti_causal=True)
  for g in range(2):
    np.testing.assert_allclose(np.asarray(fwd[g]), np_causal_conv(x[g], kernel, bias), atol=1e-5)
    np.testing.assert_allclose(np.asarray(bwd[g]),
                               np_causal_conv(x[g, ::-1], kernel, bias)[::-1], atol=1e-5)


def _embed_with_padding(rng, seqs, total):
  """Places each (L_i, C) sequence in a row of length `total` at random sorted slots; the other
  slots hold garbage. Returns x (G, total, C), mask, list of valid slot indices."""
  c = seqs[0].shape[1]
  x = rng.standard_normal((len(seqs), total, c)).astype(np.float32) * 5.0
  mask = np.zeros((len(seqs), total), bool)
  slots = []
  for g, s in enumerate(seqs):
    pos = np.sort(rng.choice(total, len(s), replace=False))
    x[g, pos] = s
    mask[g, pos] = True
    slots.append(pos)
  return x, mask, slots


@pytest.mark.parametrize("scan_method", ["auto", "fused", "associative"])
def test_block_matches_numpy_reference_with_padding_anywhere(scan_method, params):
  rng = np.random.default_rng(1)
  block = MambaBlock(D_MODEL, d_state=D_STATE, scan_method=scan_method)
  seqs = [rng.standard_normal((n, D_MODEL)).astype(np.float32) for n in (7, 4)]
  x, mask, slots = _embed_with_padding(rng, seqs, 11)
  y = _apply(block, params, x, mask)
  for g, s in enumerate(seqs):
    np.testing.assert_allclose(y[g, slots[g]], np_block(params, s), rtol=1e-4, atol=1e-4)
  assert np.all(y[~mask] == 0.0)
  # The same sequences without padding (all-valid rows, mask None) give the same outputs.
  y_plain = _apply(block, params, seqs[0][None])
  np.testing.assert_allclose(y_plain[0], y[0, slots[0]], rtol=1e-5, atol=1e-5)


def test_backward_direction_equals_forward_on_flipped_sequence(params):
  """Swapping the two directions' parameters and flipping the valid tokens' order in place
  (padding stays where it is) flips the output: so the backward branch is exactly the forward
  computation on the flipped sequence, and padding does not disturb that."""
  rng = np.random.default_rng(2)
  block = BLOCK
  p = dict(params["params"])
  swapped = dict(p)
  for a, b in (("conv1d", "conv1d_b"), ("x_proj", "x_proj_b"), ("dt_proj", "dt_proj_b"),
               ("A_log", "A_b_log"), ("D", "D_b")):
    swapped[a], swapped[b] = p[b], p[a]
  seqs = [rng.standard_normal((n, D_MODEL)).astype(np.float32) for n in (9, 5)]
  x, mask, slots = _embed_with_padding(rng, seqs, 12)
  x_flip = x.copy()
  for g, pos in enumerate(slots):
    x_flip[g, pos] = x[g, pos[::-1]]
  y = _apply(block, params, x, mask)
  y_flip = _apply(block, {"params": swapped}, x_flip, mask)
  for g, pos in enumerate(slots):
    np.testing.assert_allclose(y_flip[g, pos], y[g, pos[::-1]], rtol=1e-4, atol=1e-4)


def test_drop_path_per_group(params):
  block = MambaBlock(D_MODEL, d_state=D_STATE, drop_path=0.5)
  x = jax.random.normal(jax.random.PRNGKey(9), (16, 6, D_MODEL))
  mask = jnp.ones((16, 6), bool)
  y_det = _apply(block, params, x, mask)
  y = _apply(block, params, x, mask, deterministic=False, rngs={"dropout": jax.random.PRNGKey(4)})
  xn = np.asarray(x)
  dropped = np.all(np.isclose(y, xn, atol=1e-6), axis=(1, 2))
  kept = np.all(np.isclose(y, xn + 2.0 * (y_det - xn), atol=1e-4), axis=(1, 2))
  assert np.all(dropped | kept) and dropped.any() and kept.any()
  with pytest.raises(Exception, match="dropout"):
    jax.eval_shape(lambda p: block.apply(p, x, mask, deterministic=False), params)  # no rng


def test_grad_under_jit_nan_padding_gets_zero_gradient(params):
  block = BLOCK
  mask = jnp.array([[1, 1, 0, 1, 1, 0], [0, 1, 1, 1, 1, 1]], bool)
  x = jax.random.normal(jax.random.PRNGKey(1), (2, 6, D_MODEL))
  x = jnp.where(mask[..., None], x, jnp.nan)  # non-finite padding must stay inert

  def loss(p, x):
    return jnp.sum(jnp.sin(block.apply(p, x, mask)))

  gp, gx = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, x)
  assert all(np.isfinite(np.asarray(a)).all() for a in jax.tree_util.tree_leaves(gp))
  assert np.all(np.asarray(gx)[~np.asarray(mask)] == 0.0)
  assert np.abs(np.asarray(gx)[np.asarray(mask)]).sum() > 0
  y = _apply(block, params, x, mask)
  assert np.isfinite(y).all() and np.all(y[~np.asarray(mask)] == 0.0)


def test_two_scan_and_one_scan_paths_have_equal_gradients(params):
  """The native kernel's path (a forward and a reverse scan) and the pure-JAX path (one scan over the
  directions interleaved along the batch, the backward one flipped) are the same function."""
  from mambakd_jax.ops import scan_cpu
  if not scan_cpu.available():
    pytest.skip(scan_cpu.unavailable_reason())
  mask = jnp.array([[1, 1, 0, 1, 1, 0, 1], [0, 0, 0, 0, 0, 0, 0], [0, 1, 1, 1, 1, 1, 1]], bool)
  x = jax.random.normal(jax.random.PRNGKey(3), (3, 7, D_MODEL))
  grads = {}
  for method in ("native", "fused"):
    block = MambaBlock(D_MODEL, d_state=D_STATE, scan_method=method)
    grads[method] = jax.jit(jax.grad(lambda p, x: jnp.sum(jnp.sin(block.apply(p, x, mask))), argnums=(0, 1)))(
        params, x)
  for a, b in zip(jax.tree_util.tree_leaves(grads["native"]), jax.tree_util.tree_leaves(grads["fused"])):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-5)


def test_value_errors(params):
  block = BLOCK
  x = jnp.zeros((2, 6, D_MODEL))
  with pytest.raises(ValueError, match="x must be"):
    jax.eval_shape(block.apply, params, jnp.zeros((2, 6, D_MODEL + 1)), jnp.ones((2, 6), bool))
  with pytest.raises(ValueError, match="x must be"):
    jax.eval_shape(block.apply, params, jnp.zeros((6, D_MODEL)), jnp.ones((6,), bool))
  with pytest.raises(ValueError, match="mask must have shape"):
    jax.eval_shape(block.apply, params, x, jnp.ones((2, 5), bool))
  with pytest.raises(ValueError, match="mask must be bool"):
    jax.eval_shape(block.apply, params, x, jnp.ones((2, 6), jnp.int32))


@pytest.mark.parametrize("anti_causal", [False, True])
@pytest.mark.parametrize("length", [1, 3, 9])
def test_depthwise_conv1d_gradients_match_naive_loop(anti_causal, length):
  """Values and the custom VJP (x, kernel, bias) against a naive numpy loop and its own
  hand-derived transpose, incl. sequences shorter than the kernel."""
  rng = np.random.default_rng(length)
  x = rng.standard_normal((2, length, 3))
  kernel = rng.standard_normal((4, 3))
  bias = rng.standard_normal(3)
  w = rng.standard_normal((2, length, 3))      # loss = sum(w * conv(x))

  def naive(x, kernel, bias):
    out = np.zeros_like(x) + bias
    k_size = kernel.shape[0]
    for g in range(x.shape[0]):
      for t in range(length):
        for k in range(k_size):
          src = t - (k_size - 1) + k if not anti_causal else t + (k_size - 1) - k
          if 0 <= src < length:
            out[g, t] += kernel[k] * x[g, src]
    return out

  # d loss / d x[g, src] = sum over (t, k) reading src of w[g, t] * kernel[k]; d kernel, d bias likewise.
  dx, dk = np.zeros_like(x), np.zeros_like(kernel)
  for g in range(2):
    for t in range(length):
      for k in range(4):
        src = t - 3 + k if not anti_causal else t + 3 - k
        if 0 <= src < length:
          dx[g, src] += w[g, t] * kernel[k]
          dk[k] += w[g, t] * x[g, src]
  db = w.sum(axis=(0, 1))
  f = lambda x_, k_, b_: jnp.sum(jnp.asarray(w, jnp.float32) * mamba_lib.depthwise_conv1d(x_, k_, b_, anti_causal))
  args = [jnp.asarray(v, jnp.float32) for v in (x, kernel, bias)]
  np.testing.assert_allclose(np.asarray(mamba_lib.depthwise_conv1d(*args, anti_causal)), naive(x, kernel, bias),
                             rtol=1e-5, atol=1e-5)
  got = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(*args)
  for a, b in zip(got, (dx, dk, db)):
    np.testing.assert_allclose(np.asarray(a), b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("method", ["native", "fused"])
def test_prefix_masks_need_no_packing(params, method):
  """With masks whose valid positions are a prefix of each row (LION's whole window groups), the
  block with `mask_is_prefix` (no packing) gives the packed block's outputs and gradients."""
  from mambakd_jax.ops import scan_cpu
  if method == "native" and not scan_cpu.available():
    pytest.skip(scan_cpu.unavailable_reason())
  lengths = np.array([7, 0, 4])
  mask = jnp.asarray(np.arange(7)[None, :] < lengths[:, None])
  x = jax.random.normal(jax.random.PRNGKey(5), (3, 7, D_MODEL))
  res = {}
  for prefix in (False, True):
    block = MambaBlock(D_MODEL, d_state=D_STATE, scan_method=method, mask_is_prefix=prefix)
    f = lambda p, x: jnp.sum(jnp.sin(block.apply(p, x, mask)))
    res[prefix] = (block.apply(params, x, mask), jax.jit(jax.grad(f, argnums=(0, 1)))(params, x))
  np.testing.assert_allclose(np.asarray(res[True][0]), np.asarray(res[False][0]), rtol=1e-6, atol=1e-6)
  assert not np.asarray(res[True][0])[~np.asarray(mask)].any()
  for a, b in zip(jax.tree_util.tree_leaves(res[True][1]), jax.tree_util.tree_leaves(res[False][1])):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
