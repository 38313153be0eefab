"""Selective scan as a Pallas kernel for the Triton GPU backend (`selective_scan(method="pallas")`).

Same math, shapes, mask / reverse / per-row A semantics as `mambakd_jax.ops.scan.selective_scan`.

Layout. The grid is (batch, d_inner / block_d): one program per row and block of channels. A
program holds its (block_d, d_state) state in registers and walks the L steps of its row in one
in-kernel loop, reading u_t, delta_t, z_t (block_d,) and B_t, C_t (d_state,) at each step: the
inputs are read once and y written once, no (batch, L, d_inner, d_state) array ever exists. dt
(bias, softplus, mask), the readout C_t.h_t, the D skip and the silu(z) gate are fused into the
same loop. This is the structure of the single-step Triton kernel of mamba-ssm
(state-spaces/mamba, mamba_ssm/ops/triton/selective_state_update.py: a grid over (channel
blocks, batch), a (BLOCK_SIZE_M, dstate) state tile) with the time loop moved inside the kernel,
and the chunked forward / recomputing backward of its CUDA scan (csrc/selective_scan/
selective_scan_fwd_kernel.cuh, selective_scan_bwd_kernel.cuh), done sequentially per program.

Backward (a custom VJP). The forward saves the state entering each chunk of `chunk` steps
(batch, n_chunks, d_inner, d_state). The backward kernel walks the chunks against the recurrence
order; for each chunk it recomputes the chunk's states from the saved one into a per-program
scratch slab (an extra output, (batch, chunk, d_inner, d_state)), then runs the adjoint
recurrence G_t = C_t dy_t + a_{t+1} G_{t+1} over the chunk in reverse, producing du, ddelta, dz
per step and accumulating dA, dD, d(delta_bias) in registers. dB_t and dC_t reduce over d_inner,
so each channel block writes its partial sums ((batch, n_blocks, L, d_state)) and they are summed
outside the kernel; the same for dA (shared A) over rows. No atomics: the result is deterministic.
Memory: (L / chunk + chunk) * batch * d_inner * d_state floats, chunk ~ sqrt(L).

Shape rules of the Triton lowering: tensors a program loads or stores must have a power-of-two
size, so d_state is zero-padded to a power of two and d_inner to a multiple of block_d (a power
of two) when needed; padded channels / states stay exactly 0 and are sliced away.

Not measured on a GPU yet, so it is not any default; it becomes the GPU default of "auto" once a
device run shows it ahead of "associative". On CPU it runs in Pallas interpret mode (correct,
slow: for tests). Forward-mode autodiff (jvp) is not defined; use "sequential" for that.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Optional

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

Array = jax.Array

_STATE_ELEMS = 2048   # most block_d * d_state elements in one program's state tile
_MAX_BLOCK_D = 128
_MIN_BLOCK_D = 16     # smaller power-of-two divisors of d_inner pad instead
_SOFTPLUS_LINEAR = 20.0  # softplus(x) = x above this (as mamba-ssm's kernels); error < 3e-9


def _next_pow2(n: int) -> int:
  return 1 << max(0, int(n) - 1).bit_length()


def default_block_d(d_inner: int, d_state: int) -> int:
  """Channels per program: a power of two, block_d * pow2(d_state) <= _STATE_ELEMS, at most
  _MAX_BLOCK_D; the largest such divisor of d_inner if it is >= _MIN_BLOCK_D (no padding),
  else the smallest block covering d_inner up to the cap (d_inner padded)."""
  cap = max(1, min(_MAX_BLOCK_D, _STATE_ELEMS // _next_pow2(d_state)))
  cap = 1 << (cap.bit_length() - 1)
  div = 1
  while div * 2 <= cap and d_inner % (div * 2) == 0:
    div *= 2
  if div >= min(_MIN_BLOCK_D, _next_pow2(d_inner)):
    return div
  return min(cap, _next_pow2(d_inner))


def default_chunk(length: int) -> int:
  """Steps per saved state: a power of two near sqrt(L) in [16, 256], at most L."""
  c = 1 << max(0, round(math.log2(max(1, length)) / 2))
  return int(max(1, min(int(length), max(16, min(256, c)))))


def _softplus(x):
  return jnp.where(x > _SOFTPLUS_LINEAR, x, jnp.log1p(jnp.exp(jnp.minimum(x, _SOFTPLUS_LINEAR))))


def _sigmoid(x):
  return 1.0 / (1.0 + jnp.exp(-x))


class _Cfg:
  """Static configuration of one scan (hashable: a nondiff argument of the custom VJP)."""

  def __init__(self, *, length, chunk, block_d, softplus, reverse, has_d, has_z, has_bias,
               has_keep, per_row_a, cdt, interpret, num_warps):
    self.length, self.chunk, self.block_d = int(length), int(chunk), int(block_d)
    self.n_chunks = -(-self.length // self.chunk)
    self.softplus, self.reverse = bool(softplus), bool(reverse)
    self.has_d, self.has_z, self.has_bias, self.has_keep = has_d, has_z, has_bias, has_keep
    self.per_row_a, self.cdt = per_row_a, jnp.dtype(cdt)
    self.interpret, self.num_warps = bool(interpret), num_warps
    self._key = tuple(sorted((k, v) for k, v in vars(self).items() if k != "_key"))

  def __hash__(self):
    return hash(self._key)

  def __eq__(self, other):
    return isinstance(other, _Cfg) and self._key == other._key

  def time(self, i):
    """Array index of recurrence step i."""
    return self.length - 1 - i if self.reverse else i

  def compiler_params(self):
    if self.interpret:
      return None
    return pltriton.CompilerParams(num_warps=self.num_warps, num_stages=1)


# ------------------------------------------------------------------------------------------------
# Block specs. Grid (i, j) = (row, channel block).

def _specs(cfg: _Cfg, d_state: int):
  length, bd = cfg.length, cfg.block_d
  seq_d = pl.BlockSpec((None, length, bd), lambda i, j: (i, 0, j))         # (b, L, d)
  seq_n = pl.BlockSpec((None, length, d_state), lambda i, j: (i, 0, 0))    # (b, L, n)
  vec_d = pl.BlockSpec((bd,), lambda i, j: (j,))                           # (d,)
  keep = pl.BlockSpec((None, length), lambda i, j: (i, 0))                 # (b, L)
  if cfg.per_row_a:
    a = pl.BlockSpec((None, bd, d_state), lambda i, j: (i, j, 0))
  else:
    a = pl.BlockSpec((bd, d_state), lambda i, j: (j, 0))
  return seq_d, seq_n, vec_d, keep, a


def _inputs(cfg, u, delta, A, B, C, D, z, bias, keep, d_state):
  """The kernel's operands (optional ones dropped) and their block specs, in kernel order."""
  seq_d, seq_n, vec_d, keep_spec, a_spec = _specs(cfg, d_state)
  ops = [(u, seq_d), (delta, seq_d), (A, a_spec), (B, seq_n), (C, seq_n)]
  ops += [(D, vec_d)] if cfg.has_d else []
  ops += [(z, seq_d)] if cfg.has_z else []
  ops += [(bias, vec_d)] if cfg.has_bias else []
  ops += [(keep, keep_spec)] if cfg.has_keep else []
  return [x for x, _ in ops], [s for _, s in ops]


def _split_refs(cfg, refs):
  """Named input refs from the kernel's positional refs; returns (dict, rest)."""
  refs = list(refs)
  out = dict(zip(("u", "delta", "A", "B", "C"), refs[:5]))
  rest = refs[5:]
  for name, flag in (("D", cfg.has_d), ("z", cfg.has_z), ("bias", cfg.has_bias),
                     ("keep", cfg.has_keep)):
    out[name] = rest.pop(0) if flag else None
  return out, rest


def _step_inputs(cfg, r, t, bias):
  """Loads step t; returns (u_t, raw dt_t (+bias), keep_t or None, B_t, C_t, z_t or None)."""
  f = lambda ref: ref[t, :].astype(cfg.cdt)
  dt = f(r["delta"])
  if bias is not None:
    dt = dt + bias
  k_t = r["keep"][t].astype(cfg.cdt) if cfg.has_keep else None
  return f(r["u"]), dt, k_t, f(r["B"]), f(r["C"]), (f(r["z"]) if cfg.has_z else None)


def _dt(cfg, raw, k_t):
  dt = _softplus(raw) if cfg.softplus else raw
  return dt if k_t is None else dt * k_t


def _is_chunk_entry(cfg, t):
  """Whether recurrence step at time t is the first of its chunk (the state is saved before it).
  t >= 0, so lax.rem / lax.div (truncating) are floor mod / div, without jnp's sign fix-ups."""
  if cfg.reverse:
    return jnp.logical_or(jax.lax.rem(t + 1, cfg.chunk) == 0, t == cfg.length - 1)
  return jax.lax.rem(t, cfg.chunk) == 0


# ------------------------------------------------------------------------------------------------
# Forward kernel.

def _fwd_kernel(cfg: _Cfg, save: bool, *refs):
  r, outs = _split_refs(cfg, refs)
  y_ref = outs[0]
  hs_ref = outs[1] if save else None
  a = r["A"][...].astype(cfg.cdt)                                 # (bd, n)
  d_skip = r["D"][...].astype(cfg.cdt) if cfg.has_d else None
  bias = r["bias"][...].astype(cfg.cdt) if cfg.has_bias else None

  def step(i, h):
    t = cfg.time(i)
    if save:
      @pl.when(_is_chunk_entry(cfg, t))
      def _():
        hs_ref[jax.lax.div(t, cfg.chunk)] = h.astype(hs_ref.dtype)
    u_t, raw, k_t, b_t, c_t, z_t = _step_inputs(cfg, r, t, bias)
    dt = _dt(cfg, raw, k_t)
    h = jnp.exp(dt[:, None] * a) * h + (dt * u_t)[:, None] * b_t[None, :]
    y = jnp.sum(h * c_t[None, :], axis=1)
    if d_skip is not None:
      y = y + d_skip * u_t
    if z_t is not None:
      y = y * (z_t * _sigmoid(z_t))
    if k_t is not None:
      y = y * k_t
    y_ref[t, :] = y.astype(y_ref.dtype)
    return h

  jax.lax.fori_loop(0, cfg.length, step, jnp.zeros(a.shape, cfg.cdt))


def _forward(cfg: _Cfg, save: bool, u, delta, A, B, C, D, z, bias, keep):
  batch, length, d = u.shape
  n = A.shape[-1]
  xs, in_specs = _inputs(cfg, u, delta, A, B, C, D, z, bias, keep, n)
  seq_d = _specs(cfg, n)[0]
  out_shape = [jax.ShapeDtypeStruct(u.shape, u.dtype)]
  out_specs = [seq_d]
  if save:
    out_shape.append(jax.ShapeDtypeStruct((batch, cfg.n_chunks, d, n), cfg.cdt))
    out_specs.append(pl.BlockSpec((None, cfg.n_chunks, cfg.block_d, n), lambda i, j: (i, 0, j, 0)))
  outs = pl.pallas_call(
      partial(_fwd_kernel, cfg, save), out_shape=out_shape, grid=(batch, d // cfg.block_d),
      in_specs=in_specs, out_specs=out_specs, interpret=cfg.interpret,
      compiler_params=cfg.compiler_params(), name="selective_scan_fwd")(*xs)
  return outs if save else (outs[0], None)


# ------------------------------------------------------------------------------------------------
# Backward kernel.

def _bwd_kernel(cfg: _Cfg, *refs):
  r, rest = _split_refs(cfg, refs)
  hs_ref, gy_ref = rest[:2]
  outs = list(rest[2:])
  du_ref, ddelta_ref = outs.pop(0), outs.pop(0)
  dz_ref = outs.pop(0) if cfg.has_z else None
  db_ref, dc_ref, da_ref = outs.pop(0), outs.pop(0), outs.pop(0)
  dd_ref = outs.pop(0) if cfg.has_d else None
  dbias_ref = outs.pop(0) if cfg.has_bias else None
  scratch = outs.pop(0)                                            # (chunk, bd, n)
  cdt = cfg.cdt
  a = r["A"][...].astype(cdt)
  d_skip = r["D"][...].astype(cdt) if cfg.has_d else None
  bias = r["bias"][...].astype(cdt) if cfg.has_bias else None
  zeros_d = jnp.zeros(a.shape[:1], cdt)

  def chunk_body(k, carry):
    c = k if cfg.reverse else cfg.n_chunks - 1 - k   # chunks against the recurrence order
    lo = c * cfg.chunk
    steps = jnp.minimum(cfg.chunk, cfg.length - lo)
    hi = lo + steps

    def t_fwd(s):  # time of recurrence step s within the chunk
      return hi - 1 - s if cfg.reverse else lo + s

    def recompute(s, h):
      t = t_fwd(s)
      scratch[t - lo] = h
      u_t, raw, k_t, b_t, _, _ = _step_inputs(cfg, r, t, bias)
      dt = _dt(cfg, raw, k_t)
      return jnp.exp(dt[:, None] * a) * h + (dt * u_t)[:, None] * b_t[None, :]

    jax.lax.fori_loop(0, steps, recompute, hs_ref[c].astype(cdt))
    if not cfg.interpret:
      pltriton.debug_barrier()  # the slab written above is read back by other threads' loads

    def adjoint(s, carry):
      g, da, dd, dbias = carry
      t = t_fwd(steps - 1 - s)
      h_prev = scratch[t - lo]
      u_t, raw, k_t, b_t, c_t, z_t = _step_inputs(cfg, r, t, bias)
      dt_pos = _softplus(raw) if cfg.softplus else raw
      dt = dt_pos if k_t is None else dt_pos * k_t
      decay = jnp.exp(dt[:, None] * a)
      h = decay * h_prev + (dt * u_t)[:, None] * b_t[None, :]
      gy = gy_ref[t, :].astype(cdt)
      if k_t is not None:
        gy = gy * k_t
      dy = gy
      if z_t is not None:  # out = (y + D u) * silu(z)
        sig = _sigmoid(z_t)
        pre = jnp.sum(h * c_t[None, :], axis=1)
        if d_skip is not None:
          pre = pre + d_skip * u_t
        dz_ref[t, :] = (gy * pre * sig * (1.0 + z_t * (1.0 - sig))).astype(dz_ref.dtype)
        dy = gy * (z_t * sig)
      du_t = jnp.zeros_like(u_t)
      if d_skip is not None:
        dd = dd + dy * u_t
        du_t = dy * d_skip
      dc_ref[t, :] = jnp.sum(h * dy[:, None], axis=0).astype(dc_ref.dtype)
      g = g + dy[:, None] * c_t[None, :]                        # dL/dh_t
      gb = jnp.sum(g * b_t[None, :], axis=1)
      q = g * decay * h_prev
      ddt = jnp.sum(q * a, axis=1) + u_t * gb
      du_ref[t, :] = (du_t + dt * gb).astype(du_ref.dtype)
      db_ref[t, :] = jnp.sum(g * (dt * u_t)[:, None], axis=0).astype(db_ref.dtype)
      da = da + q * dt[:, None]
      if k_t is not None:
        ddt = ddt * k_t
      if cfg.softplus:
        ddt = ddt * _sigmoid(raw)
      ddelta_ref[t, :] = ddt.astype(ddelta_ref.dtype)
      return decay * g, da, dd, dbias + ddt

    carry = jax.lax.fori_loop(0, steps, adjoint, carry)
    if not cfg.interpret:
      pltriton.debug_barrier()  # all reads of the slab before the next chunk overwrites it
    return carry

  z2 = jnp.zeros(a.shape, cdt)
  _, da, dd, dbias = jax.lax.fori_loop(0, cfg.n_chunks, chunk_body, (z2, z2, zeros_d, zeros_d))
  da_ref[...] = da.astype(da_ref.dtype)
  if dd_ref is not None:
    dd_ref[...] = dd.astype(dd_ref.dtype)
  if dbias_ref is not None:
    dbias_ref[...] = dbias.astype(dbias_ref.dtype)


def _backward(cfg: _Cfg, u, delta, A, B, C, D, z, bias, keep, hs, gy):
  batch, length, d = u.shape
  n = A.shape[-1]
  bd, nb = cfg.block_d, d // cfg.block_d
  xs, in_specs = _inputs(cfg, u, delta, A, B, C, D, z, bias, keep, n)
  seq_d = _specs(cfg, n)[0]
  xs += [hs, gy]
  in_specs += [pl.BlockSpec((None, cfg.n_chunks, bd, n), lambda i, j: (i, 0, j, 0)), seq_d]
  f32 = cfg.cdt
  partial_seq = pl.BlockSpec((None, None, length, n), lambda i, j: (i, j, 0, 0))
  row_d = pl.BlockSpec((None, bd), lambda i, j: (i, j))
  outs = [(jax.ShapeDtypeStruct(u.shape, u.dtype), seq_d),
          (jax.ShapeDtypeStruct(delta.shape, delta.dtype), seq_d)]
  if cfg.has_z:
    outs.append((jax.ShapeDtypeStruct(z.shape, z.dtype), seq_d))
  outs += [(jax.ShapeDtypeStruct((batch, nb, length, n), f32), partial_seq),
           (jax.ShapeDtypeStruct((batch, nb, length, n), f32), partial_seq),
           (jax.ShapeDtypeStruct((batch, d, n), f32),
            pl.BlockSpec((None, bd, n), lambda i, j: (i, j, 0)))]
  if cfg.has_d:
    outs.append((jax.ShapeDtypeStruct((batch, d), f32), row_d))
  if cfg.has_bias:
    outs.append((jax.ShapeDtypeStruct((batch, d), f32), row_d))
  outs.append((jax.ShapeDtypeStruct((batch, cfg.chunk, d, n), f32),
               pl.BlockSpec((None, cfg.chunk, bd, n), lambda i, j: (i, 0, j, 0))))
  res = pl.pallas_call(
      partial(_bwd_kernel, cfg), out_shape=[s for s, _ in outs], grid=(batch, nb),
      in_specs=in_specs, out_specs=[s for _, s in outs], interpret=cfg.interpret,
      compiler_params=cfg.compiler_params(), name="selective_scan_bwd")(*xs)
  res = list(res[:-1])  # drop the scratch slab
  du, ddelta = res.pop(0), res.pop(0)
  dz = res.pop(0) if cfg.has_z else None
  db, dc, da = res.pop(0), res.pop(0), res.pop(0)
  dd = res.pop(0).sum(0).astype(D.dtype) if cfg.has_d else None
  dbias = res.pop(0).sum(0).astype(bias.dtype) if cfg.has_bias else None
  db = db.sum(1).astype(B.dtype)
  dc = dc.sum(1).astype(C.dtype)
  da = (da if cfg.per_row_a else da.sum(0)).astype(A.dtype)
  dkeep = None if keep is None else jnp.zeros_like(keep)
  return du, ddelta, da, db, dc, dd, dz, dbias, dkeep


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _scan(cfg, u, delta, A, B, C, D, z, bias, keep):
  return _forward(cfg, False, u, delta, A, B, C, D, z, bias, keep)[0]


def _scan_fwd(cfg, u, delta, A, B, C, D, z, bias, keep):
  y, hs = _forward(cfg, True, u, delta, A, B, C, D, z, bias, keep)
  return y, (u, delta, A, B, C, D, z, bias, keep, hs)


def _scan_bwd(cfg, res, gy):
  return _backward(cfg, *res, gy)


_scan.defvjp(_scan_fwd, _scan_bwd)


def _pad_axis(x: Optional[Array], axis: int, size: int) -> Optional[Array]:
  if x is None or x.shape[axis] == size:
    return x
  widths = [(0, 0)] * x.ndim
  widths[axis] = (0, size - x.shape[axis])
  return jnp.pad(x, widths)


def selective_scan_pallas(u: Array, delta: Array, A: Array, B: Array, C: Array,
                          D: Optional[Array] = None, z: Optional[Array] = None,
                          delta_bias: Optional[Array] = None, delta_softplus: bool = False, *,
                          mask: Optional[Array] = None, reverse: bool = False,
                          block_d: Optional[int] = None, chunk: Optional[int] = None,
                          num_warps: int = 4, interpret: Optional[bool] = None) -> Array:
  """`selective_scan` as the Pallas kernel (arguments and result as there; inputs not validated
  here: `selective_scan(method="pallas")` checks them first).

  block_d: channels per program (a power of two; default `default_block_d`). chunk: steps per
  saved state of the backward (default `default_chunk(L)`). num_warps: Triton warps per program.
  interpret: run the kernels in Pallas interpret mode (default: when jax's default backend is
  CPU, where Pallas has no compiled lowering).
  """
  batch, length, d = u.shape
  n = A.shape[-1]
  if length == 0:
    return jnp.zeros_like(u)
  if interpret is None:
    interpret = jax.default_backend() == "cpu"
  dts = [x.dtype for x in (u, delta, A, B, C, D, z, delta_bias) if x is not None]
  cdt = jnp.promote_types(jnp.result_type(*dts), jnp.float32)
  bd = int(block_d or default_block_d(d, n))
  if bd & (bd - 1):
    raise ValueError(f"selective_scan_pallas: block_d must be a power of two, got {bd}")
  chunk = int(min(chunk or default_chunk(length), length))
  d_p, n_p = -(-d // bd) * bd, _next_pow2(n)
  cfg = _Cfg(length=length, chunk=chunk, block_d=bd, softplus=delta_softplus, reverse=reverse,
             has_d=D is not None, has_z=z is not None, has_bias=delta_bias is not None,
             has_keep=mask is not None, per_row_a=A.ndim == 3, cdt=cdt, interpret=interpret,
             num_warps=num_warps)
  pd = lambda x: _pad_axis(x, x.ndim - 1, d_p) if x is not None else None
  pn = lambda x: _pad_axis(x, x.ndim - 1, n_p)
  a = _pad_axis(pn(A), A.ndim - 2, d_p)
  keep = None if mask is None else mask.astype(cdt)
  y = _scan(cfg, pd(u), pd(delta), a, pn(B), pn(C), pd(D), pd(z), pd(delta_bias), keep)
  return y[..., :d] if d_p != d else y
