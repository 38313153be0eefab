"""A dense layer's matmul with a hand-written VJP that keeps XLA:CPU's weight gradient cheap.

`dense(x, kernel)` = `x @ kernel` over the last axis of x. Inside the Mamba block's gradient
(seen in the compiled HLO), XLA:CPU lowers autodiff's weight gradient `x^T g` as a transposing
copy of the cotangent g followed by an Eigen dot over the ~1e4-1e5 rows; here the rows are
flattened and the gradient is one `dot_general` contracting axis 0 of both operands, which XLA
lowers without the copy (`benchmarks/dense.py` times the demo train steps both ways).
Same math as autodiff up to float summation order.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
from jax import lax


@jax.custom_vjp
def _dense2d(x: jax.Array, kernel: jax.Array) -> jax.Array:
  return jnp.dot(x, kernel)


def _dense2d_fwd(x, kernel):
  return jnp.dot(x, kernel), (x, kernel)


def _dense2d_bwd(res, g):
  x, kernel = res
  dx = lax.dot_general(g, kernel, (((1,), (1,)), ((), ())))
  dk = lax.dot_general(x, g, (((0,), (0,)), ((), ())))
  return dx.astype(x.dtype), dk.astype(kernel.dtype)


_dense2d.defvjp(_dense2d_fwd, _dense2d_bwd)

_AUTODIFF = [False]


@contextlib.contextmanager
def autodiff_vjp():
  """Functions traced inside use plain `lax.dot_general` (autodiff's VJP, the code before this
  module): for side-by-side benchmarks (`benchmarks/dense.py`)."""
  _AUTODIFF[0] = True
  try:
    yield
  finally:
    _AUTODIFF[0] = False


def dense(x: jax.Array, kernel: jax.Array) -> jax.Array:
  """x (..., C_in) @ kernel (C_in, C_out) -> (..., C_out)."""
  if kernel.ndim != 2 or x.shape[-1] != kernel.shape[0]:
    raise ValueError(f"dense: x (..., {kernel.shape[0] if kernel.ndim == 2 else '?'}) and kernel "
                     f"(C_in, C_out) expected, got {x.shape} and {kernel.shape}")
  lead = x.shape[:-1]
  y = _dense2d(x.reshape((-1, x.shape[-1])), kernel)
  return y.reshape(lead + (kernel.shape[1],))


def dense_dot_general(lhs: jax.Array, rhs: jax.Array, dimension_numbers, precision=None,
                      preferred_element_type=None) -> jax.Array:
  """`lax.dot_general` for `flax.linen.Dense(dot_general=...)`: the Dense contraction (last axis
  of lhs with axis 0 of rhs, no batch axes) through `dense`."""
  (lc, rc), (lb, rb) = dimension_numbers
  if tuple(lc) != (lhs.ndim - 1,) or tuple(rc) != (0,) or tuple(lb) or tuple(rb) or rhs.ndim != 2:
    raise ValueError(f"dense_dot_general handles flax Dense's contraction only, got {dimension_numbers}")
  if precision is not None or preferred_element_type is not None:
    raise ValueError("dense_dot_general: precision / preferred_element_type are not supported")
  if _AUTODIFF[0]:
    return lax.dot_general(lhs, rhs, dimension_numbers)
  return dense(lhs, rhs)
