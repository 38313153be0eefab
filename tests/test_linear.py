"""ops.linear: the dense matmul and its hand-written VJP against float64 numpy."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.ops import linear


@pytest.mark.parametrize("lead", [(7,), (3, 5), (2, 3, 4), (0,)])
def test_dense_value_and_gradients_match_numpy(lead):
  rng = np.random.default_rng(0)
  x = rng.normal(size=lead + (6,)).astype(np.float32)
  k = rng.normal(size=(6, 9)).astype(np.float32)
  w = rng.normal(size=lead + (9,)).astype(np.float32)   # loss = sum(w * y): dL/dy = w
  y = linear.dense(jnp.asarray(x), jnp.asarray(k))
  x64, k64, w64 = (a.astype(np.float64) for a in (x, k, w))
  np.testing.assert_allclose(np.asarray(y), x64 @ k64, rtol=1e-5, atol=1e-5)
  dx, dk = jax.grad(lambda a, b: jnp.sum(jnp.asarray(w) * linear.dense(a, b)), argnums=(0, 1))(
      jnp.asarray(x), jnp.asarray(k))
  np.testing.assert_allclose(np.asarray(dx), w64 @ k64.T, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(dk), x64.reshape(-1, 6).T @ w64.reshape(-1, 9), rtol=1e-5, atol=1e-4)
  assert dx.shape == x.shape and dk.shape == k.shape


def test_flax_dense_with_it_has_the_same_params_and_outputs():
  x = jax.random.normal(jax.random.PRNGKey(0), (4, 11, 5))
  plain = nn.Dense(3, name="d")
  ours = nn.Dense(3, name="d", dot_general=linear.dense_dot_general)
  p0, p1 = plain.init(jax.random.PRNGKey(1), x), ours.init(jax.random.PRNGKey(1), x)
  assert jax.tree.structure(p0) == jax.tree.structure(p1)
  for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(p1)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  np.testing.assert_allclose(np.asarray(ours.apply(p0, x)), np.asarray(plain.apply(p0, x)), rtol=1e-6, atol=1e-6)
  g = lambda m: jax.grad(lambda p: jnp.sum(jnp.tanh(m.apply(p, x))))(p0)
  for a, b in zip(jax.tree.leaves(g(plain)), jax.tree.leaves(g(ours))):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


def test_dense_dot_general_rejects_other_contractions():
  a, b = jnp.ones((4, 3)), jnp.ones((4, 2))
  with pytest.raises(ValueError, match="Dense's contraction"):
    linear.dense_dot_general(a, b, (((0,), (0,)), ((), ())))
  with pytest.raises(ValueError, match="dense: x"):
    linear.dense(jnp.ones((4, 3)), jnp.ones((2, 5)))


def test_autodiff_vjp_traces_plain_dot_general_and_resets():
  x, k = jnp.ones((5, 3)), jnp.ones((3, 2))
  with linear.autodiff_vjp():
    jaxpr = str(jax.make_jaxpr(lambda a, b: linear.dense_dot_general(a, b, (((1,), (0,)), ((), ()))))(x, k))
  assert "custom_vjp" not in jaxpr and "dot_general" in jaxpr
  with pytest.raises(RuntimeError):
    with linear.autodiff_vjp():
      raise RuntimeError("inside")
  jaxpr = str(jax.make_jaxpr(lambda a, b: linear.dense_dot_general(a, b, (((1,), (0,)), ((), ()))))(x, k))
  assert "custom_vjp" in jaxpr
