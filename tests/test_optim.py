"""adam_onecycle: schedule values against hand-computed numbers, one update against a numpy torch-Adam."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.train import optim


def test_lr_schedule_hand_values():
  # total 100, LR 0.003, div 10, pct_start 0.4 -> boundary at step 40.
  f = lambda s: float(optim.onecycle_lr(s, 100, 0.003, 10.0, 0.4))
  assert f(0) == pytest.approx(0.0003, rel=1e-6)                       # LR / div
  assert f(20) == pytest.approx(0.00165, rel=1e-6)                     # halfway: (0.0003+0.003)/2
  assert f(40) == pytest.approx(0.003, rel=1e-6)                       # peak
  assert f(70) == pytest.approx((0.003 + 3e-8) / 2, rel=1e-5)          # halfway down to LR/10/1e4
  assert f(100) == pytest.approx(3e-8, rel=1e-4)                       # final LR/10/1e4
  # A quarter into phase 1: 0.003 + (0.0003 - 0.003)/2 * (cos(pi/4) + 1).
  assert f(10) == pytest.approx(0.003 - 0.00135 * (math.cos(math.pi / 4) + 1), rel=1e-6)


def test_momentum_schedule_hand_values():
  m = lambda s: float(optim.onecycle_momentum(s, 100, (0.95, 0.85), 0.4))
  assert m(0) == pytest.approx(0.95)
  assert m(20) == pytest.approx(0.90)
  assert m(40) == pytest.approx(0.85)
  assert m(70) == pytest.approx(0.90)
  assert m(100) == pytest.approx(0.95)


def test_weight_decay_mask_names():
  params = {"Dense_0": {"kernel": 1.0, "bias": 1.0}, "LayerNorm_0": {"scale": 1.0, "bias": 1.0},
            "mamba": {"A_log": 1.0, "D": 1.0, "A_b_log": 1.0, "D_b": 1.0, "in_proj": {"kernel": 1.0}},
            "BatchNorm_1": {"scale": 1.0}}
  mask = optim.weight_decay_mask(params)
  assert mask["Dense_0"] == {"kernel": True, "bias": False}
  assert mask["LayerNorm_0"] == {"scale": False, "bias": False}
  assert mask["mamba"] == {"A_log": False, "D": False, "A_b_log": False, "D_b": False,
                           "in_proj": {"kernel": True}}
  assert mask["BatchNorm_1"] == {"scale": False}


def _numpy_reference(params, grads_seq, total, lr, wd, moms, pct, div, clip, b2=0.99, eps=1e-8):
  """OpenPCDet: clip_grad_norm_, OptimWrapper true_wd p*=(1-lr*wd), then torch.optim.Adam step."""
  p = {k: v.astype(np.float64).copy() for k, v in params.items()}
  m = {k: np.zeros_like(v) for k, v in p.items()}
  v2 = {k: np.zeros_like(v) for k, v in p.items()}
  boundary = int(pct * total)
  cos = lambda a, b, t: b + (a - b) / 2 * (math.cos(math.pi * t) + 1)
  for it, g in enumerate(grads_seq):
    if it < boundary:
      cur_lr, b1 = cos(lr / div, lr, it / boundary), cos(moms[0], moms[1], it / boundary)
    else:
      t = (it - boundary) / (total - boundary)
      cur_lr, b1 = cos(lr, lr / div / 1e4, t), cos(moms[1], moms[0], t)
    norm = math.sqrt(sum(float(np.sum(x.astype(np.float64) ** 2)) for x in g.values()))
    scale = min(1.0, clip / (norm + 1e-6))
    for k in p:
      gk = g[k].astype(np.float64) * scale
      if k != "bias":
        p[k] *= 1 - cur_lr * wd
      m[k] = b1 * m[k] + (1 - b1) * gk
      v2[k] = b2 * v2[k] + (1 - b2) * gk * gk
      step = it + 1
      denom = np.sqrt(v2[k]) / math.sqrt(1 - b2 ** step) + eps
      p[k] -= cur_lr / (1 - b1 ** step) * m[k] / denom
  return p


def test_update_matches_numpy_torch_adam():
  rng = np.random.default_rng(0)
  params = {"kernel": rng.normal(size=(4, 3)).astype(np.float32),
            "bias": rng.normal(size=(3,)).astype(np.float32)}
  # Large gradients on some steps so that the global-norm clip (35) is active.
  grads_seq = [{k: (rng.normal(size=v.shape) * (40.0 if i % 2 else 0.5)).astype(np.float32)
                for k, v in params.items()} for i in range(7)]
  total, lr = 10, 0.01
  tx = optim.adam_onecycle(total, lr=lr, weight_decay=0.05, moms=(0.95, 0.85), pct_start=0.4,
                           div_factor=10.0, grad_clip=35.0)
  p = jax.tree.map(jnp.asarray, params)
  st = tx.init(p)
  update = jax.jit(tx.update)
  for g in grads_seq:
    u, st = update(jax.tree.map(jnp.asarray, g), st, p)
    p = jax.tree.map(lambda a, b: a + b, p, u)
  ref = _numpy_reference(params, grads_seq, total, lr, 0.05, (0.95, 0.85), 0.4, 10.0, 35.0)
  for k in params:
    np.testing.assert_allclose(np.asarray(p[k]), ref[k], rtol=2e-5, atol=2e-6)


def test_bad_arguments():
  with pytest.raises(ValueError, match="total_steps"):
    optim.onecycle_lr(0, 0, 0.1)
  with pytest.raises(ValueError, match="lr"):
    optim.adam_onecycle(10, lr=-1.0)


def test_update_uses_the_scalar_schedule_bit_for_bit():
  """The update reads lr / beta1 from tables: from zero moments and a unit gradient (no weight decay,
  no clipping), the new first moment is exactly 1 - beta1(count) of the jitted scalar schedule and the
  update is -lr(count) times the Adam step, at every count (past the end too)."""
  total = 37
  tx = optim.adam_onecycle(total, lr=0.003, weight_decay=0.0, grad_clip=0.0)
  params = {"w": jnp.zeros((3,))}
  lr_at = jax.jit(lambda s: optim.onecycle_lr(s, total, 0.003, 10.0, 0.4))
  b1_at = jax.jit(lambda s: optim.onecycle_momentum(s, total, (0.95, 0.85), 0.4))
  upd = jax.jit(tx.update)
  for count in (0, 5, 14, 36, 37, 50):   # 50: past the end, clipped like the schedule's phase
    st = optim.AdamOneCycleState(count=jnp.int32(count), mu=jnp.zeros((3,)), nu=jnp.zeros((3,)))
    u, new = upd({"w": jnp.ones((3,))}, st, params)
    b1 = b1_at(jnp.int32(count))
    np.testing.assert_array_equal(np.asarray(new.mu), np.full(3, np.float32(1.0) - np.asarray(b1), np.float32))
    c = np.float32(count + 1)
    mu, nu = 1.0 - np.asarray(b1, np.float32), np.float32(1.0 - 0.99)
    step = (mu / (1 - np.power(np.asarray(b1, np.float32), c))) / (np.sqrt(nu / (1 - np.float32(0.99) ** c)) + 1e-8)
    np.testing.assert_allclose(np.asarray(u["w"]), np.full(3, -np.asarray(lr_at(jnp.int32(count))) * step),
                               rtol=1e-5)
