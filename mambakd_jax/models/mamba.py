"""The bidirectional Mamba block as LION uses it (Vim style), flax linen.

Block (post-norm residual):  x <- x + DropPath(LayerNorm(Mamba(x)))

Mamba (d_inner = expand * d_model, dt_rank = ceil(d_model / 16)):
  in_proj (shared, no bias)   d_model -> 2 d_inner, split into x and z
  per direction (forward: conv1d, x_proj, dt_proj, A_log, D; backward: the same names + "_b"):
    u  = silu(depthwise conv over L (k = d_conv, with bias))   causal forward, anti-causal backward
    x_proj (no bias) u -> (dt_low, B, C);  delta = softplus(dt_proj(dt_low)) (kernel + bias),
    y = selective_scan(u, delta, -exp(A_log), B, C, D, z)
    the backward direction scans from the end over the same tokens, i.e. exactly the forward
    computation on the sequence flipped along L (x and z), flipped back; both directions run as
    one scan (the flipped backward rows stacked under the forward rows, A per row).
  out_proj (shared, no bias)  d_inner -> d_model applied to y_fwd + y_bwd.

Padding. Tokens with mask False are inert: they never influence a valid token (not through the
scan, not through either convolution) and the block outputs 0 at their positions. The valid
tokens of each group are first packed to the front in their original order (an O(L) stable
partition, no sort), so every convolution window sees the previous / next *valid* tokens, and a
sequence gives the same result whether or not padding tokens are interleaved with it. Callers whose
masks are already prefixes (LION's window groups) set `mask_is_prefix` and skip the packing.

Initialisation follows mamba-ssm: dt_proj.kernel ~ U(+-dt_rank^-0.5), dt_proj.bias = inverse
softplus of dt ~ logUniform[dt_min, dt_max] floored at dt_init_floor, A_log = log(1..d_state) per
channel, D = 1; Linear / Conv1d weights use PyTorch's default U(+-1/sqrt(fan_in)). LION leaves
dt_proj_b at PyTorch's Linear default; `lion_dt_proj_b_init=True` reproduces that.
Parameter names: in_proj, out_proj, conv1d, conv1d_b, x_proj, x_proj_b, dt_proj, dt_proj_b,
A_log, A_b_log, D, D_b, norm (LayerNorm scale / bias).
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mambakd_jax.ops.linear import dense_dot_general
from mambakd_jax.ops.scan import resolve_method, selective_scan

Array = jax.Array


def torch_linear_init(fan_in_axes: Tuple[int, ...] = (-2,)):
  """PyTorch nn.Linear / nn.Conv default weight init: U(+-1/sqrt(fan_in))."""
  return nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform", in_axis=fan_in_axes)


def _uniform(bound: float):
  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -bound, bound)
  return init


def dt_bias_init(dt_min: float = 1e-3, dt_max: float = 0.1, dt_init_floor: float = 1e-4):
  """mamba-ssm's dt bias: inverse softplus of dt ~ logUniform[dt_min, dt_max], floored."""
  def init(key, shape, dtype=jnp.float32):
    r = jax.random.uniform(key, shape, jnp.float32)
    dt = jnp.exp(r * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
    dt = jnp.maximum(dt, dt_init_floor)
    return (dt + jnp.log(-jnp.expm1(-dt))).astype(dtype)
  return init


def a_log_init(d_inner: int, d_state: int):
  """S4D-real: A_log[d, n] = log(n + 1)."""
  def init(key, shape, dtype=jnp.float32):
    del key
    if tuple(shape) != (d_inner, d_state):
      raise ValueError(f"A_log shape {shape} != {(d_inner, d_state)}")
    a = np.tile(np.arange(1, d_state + 1, dtype=np.float64)[None], (d_inner, 1))
    return jnp.asarray(np.log(a), dtype)
  return init


def dt_rank_of(d_model: int) -> int:
  return int(math.ceil(d_model / 16))


def mamba_block_param_count(d_model: int, d_state: int = 16, d_conv: int = 4,
                            expand: int = 2) -> int:
  """Closed-form parameter count of `MambaBlock` (LayerNorm included)."""
  d_inner = expand * d_model
  dt_rank = dt_rank_of(d_model)
  per_direction = (d_inner * d_conv + d_inner             # conv1d kernel + bias
                   + d_inner * (dt_rank + 2 * d_state)    # x_proj
                   + dt_rank * d_inner + d_inner          # dt_proj kernel + bias
                   + d_inner * d_state + d_inner)         # A_log, D
  return d_model * 2 * d_inner + d_inner * d_model + 2 * per_direction + 2 * d_model


def pack_valid_first(mask: Array) -> Tuple[Array, Array]:
  """Stable partition of each row: valid positions first, in order, then padding.

  Args:
    mask: (G, L) bool.
  Returns:
    dest: (G, L) int32, the packed slot of each position (a permutation of 0..L-1 per row).
    packed_mask: (G, L) bool, True on the first count(valid) slots.
  """
  m = mask.astype(jnp.int32)
  n_valid = jnp.sum(m, axis=1, keepdims=True)
  rank_valid = jnp.cumsum(m, axis=1) - 1
  rank_pad = jnp.cumsum(1 - m, axis=1) - 1
  dest = jnp.where(mask, rank_valid, n_valid + rank_pad).astype(jnp.int32)
  packed_mask = jnp.arange(mask.shape[1])[None, :] < n_valid
  return dest, packed_mask


def _pack(x: Array, dest: Array) -> Array:
  """x (G, L, C) -> packed (G, L, C) with packed[g, dest[g, t]] = x[g, t]."""
  g = jnp.arange(x.shape[0])[:, None]
  return jnp.zeros_like(x).at[g, dest].set(x, unique_indices=True)


def _unpack(y: Array, dest: Array) -> Array:
  """Inverse of `_pack`: out[g, t] = y[g, dest[g, t]]."""
  return jnp.take_along_axis(y, dest[..., None], axis=1)


def depthwise_conv1d(x: Array, kernel: Array, bias: Array, anti_causal: bool = False) -> Array:
  """Depthwise conv over L, output length L, zero padding.

  Causal: out[t] = sum_k kernel[k] * x[t - (K-1) + k] (PyTorch Conv1d with K-1 left padding).
  Anti-causal: out[t] = sum_k kernel[k] * x[t + (K-1) - k], i.e. the causal conv of the
  L-flipped sequence, flipped back.

  Args:
    x: (G, L, C); kernel: (K, C); bias: (C,).
  Returns:
    (G, L, C).
  """
  k_size = kernel.shape[0]
  length = x.shape[1]
  pad = ((0, 0), (k_size - 1, 0), (0, 0)) if not anti_causal else ((0, 0), (0, k_size - 1), (0, 0))
  xp = jnp.pad(x, pad)
  out = jnp.zeros_like(x) + bias
  for k in range(k_size):
    start = k if not anti_causal else k_size - 1 - k
    out = out + kernel[k] * jax.lax.dynamic_slice_in_dim(xp, start, length, axis=1)
  return out


class DepthwiseConv1D(nn.Module):
  """Depthwise Conv1d with bias; params kernel (K, C), bias (C,). silu: return silu(conv), with
  `native` (float32) as one native CPU kernel forward and backward (`ops/scan_cpu.conv1d_silu`)."""
  features: int
  kernel_size: int
  anti_causal: bool = False
  silu: bool = False
  native: bool = False

  @nn.compact
  def __call__(self, x: Array) -> Array:
    bound = 1.0 / math.sqrt(self.kernel_size)  # fan_in = (C / groups) * K = K
    kernel = self.param("kernel", _uniform(bound), (self.kernel_size, self.features))
    bias = self.param("bias", _uniform(bound), (self.features,))
    kernel, bias = kernel.astype(x.dtype), bias.astype(x.dtype)
    if self.silu and self.native and x.dtype == jnp.float32:
      from mambakd_jax.ops import scan_cpu
      return scan_cpu.conv1d_silu(x, kernel, bias, self.anti_causal)
    out = depthwise_conv1d(x, kernel, bias, self.anti_causal)
    return jax.nn.silu(out) if self.silu else out


class DropPath(nn.Module):
  """Stochastic depth per sample (axis 0); rng stream 'dropout'."""
  rate: float

  @nn.compact
  def __call__(self, x: Array, deterministic: bool) -> Array:
    if deterministic or self.rate <= 0.0:
      return x
    keep = 1.0 - self.rate
    key = self.make_rng("dropout")
    shape = (x.shape[0],) + (1,) * (x.ndim - 1)
    m = jax.random.bernoulli(key, keep, shape)
    return jnp.where(m, x / keep, jnp.zeros((), x.dtype))


class MambaBlock(nn.Module):
  """Bidirectional Mamba + post-norm residual. __call__: x (G, L, C), mask (G, L) -> (G, L, C)."""
  d_model: int
  d_state: int = 16
  d_conv: int = 4
  expand: int = 2
  drop_path: float = 0.2
  scan_method: str = "auto"
  dt_min: float = 1e-3
  dt_max: float = 0.1
  dt_init_floor: float = 1e-4
  lion_dt_proj_b_init: bool = False
  norm_epsilon: float = 1e-5
  # True: the caller guarantees each row's valid positions are a prefix (LION's window groups are
  # whole: every slot of a used group is computed), so the valid-first packing is skipped.
  mask_is_prefix: bool = False

  def _direction(self, x_in: Array, suffix: str, backward: bool):
    """One direction's scan inputs: u, delta (before softplus, bias included), B, C, A, D."""
    d_inner = self.expand * self.d_model
    dt_rank = dt_rank_of(self.d_model)
    u = DepthwiseConv1D(d_inner, self.d_conv, anti_causal=backward, silu=True,
                        native=resolve_method(self.scan_method) == "native", name=f"conv1d{suffix}")(x_in)
    x_dbl = nn.Dense(dt_rank + 2 * self.d_state, use_bias=False, kernel_init=torch_linear_init(),
                     dot_general=dense_dot_general, name=f"x_proj{suffix}")(u)
    dt_low = x_dbl[..., :dt_rank]
    b_mat = x_dbl[..., dt_rank:dt_rank + self.d_state]
    c_mat = x_dbl[..., dt_rank + self.d_state:]
    if backward and self.lion_dt_proj_b_init:
      k_init, b_init = torch_linear_init(), _uniform(1.0 / math.sqrt(dt_rank))
    else:
      k_init = _uniform(dt_rank ** -0.5)
      b_init = dt_bias_init(self.dt_min, self.dt_max, self.dt_init_floor)
    delta = nn.Dense(d_inner, use_bias=True, kernel_init=k_init, bias_init=b_init,
                     dot_general=dense_dot_general, name=f"dt_proj{suffix}")(dt_low)
    a_name = "A_b_log" if backward else "A_log"
    d_name = "D_b" if backward else "D"
    a_log = self.param(a_name, a_log_init(d_inner, self.d_state), (d_inner, self.d_state))
    d_skip = self.param(d_name, nn.initializers.ones, (d_inner,))
    return u, delta, b_mat, c_mat, -jnp.exp(a_log.astype(jnp.float32)), d_skip

  def _bidirectional_scan(self, x_in: Array, z: Array, mask: Optional[Array]) -> Array:
    """(y_fwd + y_bwd) * silu(z), (G, L, d_inner).

    With the native CPU kernel: a forward scan and a reverse scan (its loop is in C++, so two
    calls cost no compile time, and no input is flipped or copied). Otherwise ONE selective scan:
    the backward direction's inputs are flipped along L and interleaved with the forward's along
    the batch axis (row 2g forward, 2g + 1 backward of group g), with a per-row A: the same math,
    half the scan loops to compile and run; all-padding groups stay whole rows at the end, which
    the fused scan skips."""
    g = x_in.shape[0]
    fwd = self._direction(x_in, "", backward=False)
    bwd = self._direction(x_in, "_b", backward=True)
    if resolve_method(self.scan_method) == "native":
      y_f, y_b = (selective_scan(u, delta, a, b_mat, c_mat, d_skip, delta_softplus=True, mask=mask,
                                 reverse=rev, method="native")
                  for (u, delta, b_mat, c_mat, a, d_skip), rev in ((fwd, False), (bwd, True)))
      out = (y_f + y_b) * jax.nn.silu(z)
      return out if mask is None else jnp.where(mask[..., None], out, jnp.zeros((), out.dtype))
    flip = lambda t: jnp.flip(t, axis=1)
    interleave = lambda f, b: jnp.stack([f, b], axis=1).reshape((2 * g,) + f.shape[1:])
    u, delta, b_mat, c_mat = (interleave(f, flip(b)) for f, b in zip(fwd[:4], bwd[:4]))
    a = jnp.broadcast_to(jnp.stack([fwd[4], bwd[4]])[None], (g, 2) + fwd[4].shape)
    a = a.reshape((2 * g,) + fwd[4].shape)
    m = None if mask is None else interleave(mask, flip(mask))
    y = selective_scan(u, delta, a, b_mat, c_mat, delta_softplus=True, mask=m, method=self.scan_method)
    pair = lambda t: t.reshape((g, 2) + t.shape[1:])
    y = pair(y) + pair(u) * jnp.stack([fwd[5], bwd[5]]).astype(u.dtype)[None, :, None, :]
    out = (y[:, 0] + flip(y[:, 1])) * jax.nn.silu(z)
    if mask is not None:
      out = jnp.where(mask[..., None], out, jnp.zeros((), out.dtype))
    return out

  @nn.compact
  def __call__(self, x: Array, mask: Optional[Array] = None, deterministic: bool = True) -> Array:
    if x.ndim != 3 or x.shape[-1] != self.d_model:
      raise ValueError(f"MambaBlock: x must be (G, L, d_model={self.d_model}), got {x.shape}")
    if mask is not None:
      if tuple(mask.shape) != tuple(x.shape[:2]):
        raise ValueError(f"MambaBlock: mask must have shape {x.shape[:2]}, got {mask.shape}")
      if mask.dtype != jnp.bool_:
        raise ValueError(f"MambaBlock: mask must be bool, got {mask.dtype}")
    d_inner = self.expand * self.d_model
    if mask is not None and self.mask_is_prefix:
      dest, pmask = None, mask
      xp = jnp.where(mask[..., None], x, jnp.zeros((), x.dtype))
    elif mask is not None:
      dest, pmask = pack_valid_first(mask)
      xp = jnp.where(pmask[..., None], _pack(x, dest), jnp.zeros((), x.dtype))  # even NaN is inert
    else:
      dest, pmask, xp = None, None, x
    xz = nn.Dense(2 * d_inner, use_bias=False, kernel_init=torch_linear_init(),
                  dot_general=dense_dot_general, name="in_proj")(xp)
    x_in, z = xz[..., :d_inner], xz[..., d_inner:]
    if pmask is not None:
      x_in = jnp.where(pmask[..., None], x_in, jnp.zeros((), x_in.dtype))
    y = self._bidirectional_scan(x_in, z, pmask)
    out = nn.Dense(self.d_model, use_bias=False, kernel_init=torch_linear_init(),
                   dot_general=dense_dot_general, name="out_proj")(y)
    out = nn.LayerNorm(epsilon=self.norm_epsilon, name="norm")(out)
    out = DropPath(self.drop_path, name="drop_path")(out, deterministic)
    out = xp + out
    if pmask is not None:
      out = jnp.where(pmask[..., None], out, jnp.zeros((), out.dtype))
    return out if dest is None else _unpack(out, dest)
