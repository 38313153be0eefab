"""Selective scan (the S6 recurrence of Mamba) in JAX, channel-last.

The math is mamba-ssm's `selective_scan_ref`:

  dt_t = delta_t (+ delta_bias) (-> softplus if `delta_softplus`)
  h_t  = exp(dt_t * A) * h_{t-1} + dt_t * B_t * u_t        h: (batch, d_inner, d_state)
  y_t  = C_t . h_t + D * u_t
  y    = y * silu(z)

Shapes: u, delta, z (batch, L, d_inner); B, C (batch, L, d_state); A (d_inner, d_state), or
(batch, d_inner, d_state) for a different A per row (e.g. both directions of a bidirectional block
stacked along batch, so one scan serves both); D, delta_bias (d_inner,); mask (batch, L) bool. Returns y (batch, L, d_inner) in u's dtype.
The recurrence runs in float32 (float64 when the inputs are float64).

Masked positions (mask False) are inert: their step has decay 1 and input 0, so the state passes
through them unchanged, and their outputs are 0 (any finite values may sit there; non-finite ones
are not guaranteed to be masked away, so sanitise them first, as `MambaBlock` does).
`reverse=True` runs the recurrence from the end of the sequence (h_t depends on t..L-1), with no
flipped copies of the inputs.

Methods:
  "sequential"  plain `lax.scan` over L with a (batch, d_inner, d_state) carry: the reference.
  "associative" `lax.associative_scan` over (decay, input) pairs inside chunks of `_ASSOC_CHUNK`
                steps, the state carried across chunks by an outer `lax.scan`; each chunk is
                rematerialised under autodiff, so memory stays O(batch*chunk*d_inner*d_state).
                The right form for GPU/TPU.
  "fused"       CPU variant: dt (bias/softplus/mask) in one pass, then discretisation, state
                update, readout, D skip and silu(z) gate in one `fori_loop` over L that slices
                the channel-last arrays in place (no transposes, no pass over B*L*D*N), the
                state laid out (batch, d_state, d_inner) so the minor axis is the wide,
                contiguous one, and the readout C_t.h_t a batched dot. Its reverse-mode
                gradient is a custom VJP (hand-written adjoint recurrence) that stores one
                state per chunk of `fused_chunk(...)` steps and recomputes the rest, never
                B*L*D*N; chunks are sized so a chunk's recomputed states (~16 MiB) stay in cache.
                Forward-mode (jvp) is not defined for it; use "sequential" for that. With a
                mask and >= 32 rows, the rows run in up to 4 slabs and a slab with no unmasked
                position is skipped (`num_row_slabs`): LION's unused groups cost nothing.
  "native"      CPU: the recurrence and its adjoint as a C++ kernel registered with XLA's FFI
                (`ops/scan_cpu.py`, built on first use), with dt and the epilogue as "fused"; no
                row slabs: the kernel skips each fully masked row itself.
                float32; other dtypes run "fused". "auto" picks it on CPU.
  "auto"        "native" on CPU where the native kernel builds, else "fused"; "associative" on
                GPU/TPU.
  "pallas"      a Pallas kernel for the Triton GPU backend (`ops/scan_pallas.py`): one program per
                (row, channel block) holds its state in registers over an in-kernel loop over L;
                custom-VJP backward from states saved per chunk. Interpret mode on CPU (tests).
                Not a default until measured on a GPU; it is meant to become "auto"'s GPU choice.
"""

from __future__ import annotations

from functools import partial
from typing import Optional

import jax
import jax.numpy as jnp

METHODS = ("auto", "sequential", "associative", "fused", "native", "pallas")
_ASSOC_CHUNK = 128
_FUSED_CHUNK = 128          # most steps per fused-backward chunk
_FUSED_CHUNK_ELEMS = 1 << 22  # target chunk * batch * d_state * d_inner (16 MiB of f32 states)

Array = jax.Array


def _check_inputs(u, delta, A, B, C, D, z, delta_bias, mask, method) -> None:
  """Raises ValueError with a clear message for bad shapes / dtypes / method."""
  if method not in METHODS:
    raise ValueError(f"selective_scan: unknown method {method!r}; choose one of {METHODS}")
  for name, x in (("u", u), ("delta", delta), ("A", A), ("B", B), ("C", C)):
    if x is None:
      raise ValueError(f"selective_scan: {name} is required")
  if u.ndim != 3:
    raise ValueError(f"selective_scan: u must be (batch, length, d_inner), got shape {u.shape}")
  batch, length, d_inner = u.shape
  if not ((A.ndim == 2 and A.shape[0] == d_inner) or (A.ndim == 3 and A.shape[:2] == (batch, d_inner))):
    raise ValueError(f"selective_scan: A must be (d_inner={d_inner}, d_state) or (batch={batch}, "
                     f"d_inner={d_inner}, d_state), got {A.shape}")
  d_state = A.shape[-1]
  expect = {"delta": (batch, length, d_inner), "z": (batch, length, d_inner),
            "B": (batch, length, d_state), "C": (batch, length, d_state),
            "D": (d_inner,), "delta_bias": (d_inner,), "mask": (batch, length)}
  given = {"delta": delta, "z": z, "B": B, "C": C, "D": D, "delta_bias": delta_bias, "mask": mask}
  for name, x in given.items():
    if x is not None and tuple(x.shape) != expect[name]:
      raise ValueError(f"selective_scan: {name} must have shape {expect[name]} "
                       f"(from u {u.shape} and A {A.shape}), got {tuple(x.shape)}")
  floats = {"u": u, "delta": delta, "A": A, "B": B, "C": C, "D": D, "z": z,
            "delta_bias": delta_bias}
  for name, x in floats.items():
    if x is not None and not jnp.issubdtype(x.dtype, jnp.floating):
      raise ValueError(f"selective_scan: {name} must be a real floating dtype, got {x.dtype}")
  for name in ("delta", "B", "C", "z"):
    x = floats[name]
    if x is not None and x.dtype != u.dtype:
      raise ValueError(f"selective_scan: {name} dtype {x.dtype} does not match u dtype {u.dtype}")
  if mask is not None and mask.dtype != jnp.bool_:
    raise ValueError(f"selective_scan: mask must be bool, got {mask.dtype}")


def _compute_dtype(*xs) -> jnp.dtype:
  dts = [x.dtype for x in xs if x is not None]
  return jnp.promote_types(jnp.result_type(*dts), jnp.float32)


def _pad_time(x: Array, multiple: int) -> Array:
  """Zero-pads axis 1 (time) of (batch, L, ...) to a multiple of `multiple`."""
  pad = (-x.shape[1]) % multiple
  if pad == 0:
    return x
  widths = [(0, 0)] * x.ndim
  widths[1] = (0, pad)
  return jnp.pad(x, widths)


def _to_chunks(x: Array, chunk: int) -> Array:
  """(batch, L, X) with L = n*chunk -> (n, chunk, batch, X)."""
  b, length, f = x.shape
  return x.reshape(b, length // chunk, chunk, f).transpose(1, 2, 0, 3)


def _from_chunks(y: Array, length: int) -> Array:
  """(n, chunk, batch, X) -> (batch, length, X)."""
  n, chunk, b, f = y.shape
  return y.transpose(2, 0, 1, 3).reshape(b, n * chunk, f)[:, :length]


def _a_state_major(A: Array) -> Array:
  """A (d, n) -> (n, d); per-row A (b, d, n) -> (b, n, d): the layout of the fused/associative state."""
  return A.T if A.ndim == 2 else jnp.swapaxes(A, 1, 2)


def _scan_sequential(u, dt, A, B, C, reverse):
  """Reference recurrence. u, dt (b, L, d); B, C (b, L, n); A (d, n) or (b, d, n) -> (b, L, d)."""
  b, _, d = u.shape
  n = A.shape[-1]
  a_rows = A[None] if A.ndim == 2 else A

  def step(h, inputs):
    u_t, dt_t, b_t, c_t = inputs
    decay = jnp.exp(dt_t[:, :, None] * a_rows)
    h = decay * h + (dt_t * u_t)[:, :, None] * b_t[:, None, :]
    return h, jnp.sum(h * c_t[:, None, :], axis=-1)

  xs = tuple(jnp.swapaxes(x, 0, 1) for x in (u, dt, B, C))
  h0 = jnp.zeros((b, d, n), u.dtype)
  _, ys = jax.lax.scan(step, h0, xs, reverse=reverse)
  return jnp.swapaxes(ys, 0, 1)


def _fused_step(a_t):
  """One fused recurrence step on a (b, n, d) state; returns (h_t, y_t)."""
  def step(h, inputs):
    u_t, dt_t, b_t, c_t = inputs  # (b, d), (b, d), (b, n), (b, n)
    h = jnp.exp(dt_t[:, None, :] * a_t) * h + (dt_t * u_t)[:, None, :] * b_t[:, :, None]
    return h, jnp.einsum("bnd,bn->bd", h, c_t)
  return step


def _fused_fwd(u, dt, A, B, C, reverse, chunk):
  """Forward under autodiff: same y, plus the state entering each chunk (nc, b, n, d)."""
  b, length, d = u.shape
  step = _fused_step(_a_state_major(A))

  def chunk_fn(h, inputs):
    h_out, ys = jax.lax.scan(step, h, inputs, reverse=reverse)
    return h_out, (ys, h)

  xs = tuple(_to_chunks(_pad_time(x, chunk), chunk) for x in (u, dt, B, C))
  h0 = jnp.zeros((b, A.shape[-1], d), u.dtype)
  _, (ys, h_in) = jax.lax.scan(chunk_fn, h0, xs, reverse=reverse)
  return _from_chunks(ys, length), h_in


def _fused_bwd(u, dt, A, B, C, h_in, dy, reverse, chunk):
  """Hand-written adjoint of the recurrence, chunk by chunk against the recurrence order.

  Per step (recurrence order): h_t = a_t h_prev + dt_t u_t B_t, a_t = exp(dt_t A), y_t = C_t.h_t.
  With G_t = dL/dh_t = C_t (x) dy_t + a_next G_next:
    dC_t = sum_d dy h_t;   q = G_t a_t h_prev;   ddt_t = sum_n q A + u_t sum_n G_t B_t;
    du_t = dt_t sum_n G_t B_t;   dB_t = sum_d G_t dt_t u_t;   dA = sum_{b,t} q dt_t.
  The states of a chunk are recomputed from the saved state entering it.
  """
  b, length, d = u.shape
  n = A.shape[-1]
  a_t = _a_state_major(A)
  step = _fused_step(a_t)

  def prev_states(h, inputs):  # recompute: emit the state *before* each step, and dC_t = dy_t . h_t
    u_t, dt_t, b_t, c_t, dy_t = inputs
    h_new, _ = step(h, (u_t, dt_t, b_t, c_t))
    return h_new, (h, jnp.einsum("bnd,bd->bn", h_new, dy_t))

  def adjoint_step(carry, inputs):
    g, da_acc = carry
    u_t, dt_t, b_t, c_t, dy_t, h_prev = inputs
    decay = jnp.exp(dt_t[:, None, :] * a_t)
    g = g + c_t[:, :, None] * dy_t[:, None, :]
    # Reductions against a vector as contractions (dot_general): faster on XLA:CPU than sum(x * y).
    q = g * h_prev * decay
    gb = jnp.einsum("bnd,bn->bd", g, b_t)
    ddt_t = jnp.sum(q * a_t, axis=1) + u_t * gb
    du_t = dt_t * gb
    db_t = jnp.einsum("bnd,bd->bn", g, dt_t * u_t)
    da_acc = da_acc + q * dt_t[:, None, :]  # summed over batch once, after the scan
    return (decay * g, da_acc), (du_t, ddt_t, db_t)

  def chunk_bwd(carry, inputs):
    u_c, dt_c, b_c, c_c, dy_c, h0 = inputs
    _, (hp, dc) = jax.lax.scan(prev_states, h0, (u_c, dt_c, b_c, c_c, dy_c), reverse=reverse)
    carry, (du, ddt, db) = jax.lax.scan(adjoint_step, carry, (u_c, dt_c, b_c, c_c, dy_c, hp),
                                        reverse=not reverse)
    return carry, (du, ddt, db, dc)

  xs = tuple(_to_chunks(_pad_time(x, chunk), chunk) for x in (u, dt, B, C, dy))
  carry0 = (jnp.zeros((b, n, d), u.dtype), jnp.zeros((b, n, d), u.dtype))
  (_, da), grads = jax.lax.scan(chunk_bwd, carry0, xs + (h_in,), reverse=not reverse)
  du, ddt, db, dc = (_from_chunks(g, length) for g in grads)
  d_a = jnp.sum(da, axis=0).T if A.ndim == 2 else jnp.swapaxes(da, 1, 2)
  return du, ddt, d_a, db, dc


def _prep_dt(delta, delta_bias, keep, softplus):
  """dt = delta (+ bias) (-> softplus), zeroed where `keep` is off; inputs in the compute dtype.

  keep: None, a (b, L) bool mask (jnp.where: masked dt is exactly 0, whatever delta holds there;
  the "sequential" / "associative" paths), or (b, L) float 0/1 (dt * keep; the fused / native
  custom VJPs, which differentiate it with jax.vjp)."""
  dt = delta if delta_bias is None else delta + delta_bias
  if softplus:
    dt = jax.nn.softplus(dt)
  if keep is None:
    return dt
  if keep.dtype == jnp.bool_:
    return jnp.where(keep[..., None], dt, jnp.zeros((), dt.dtype))
  return dt * keep[..., None]


def _epilogue(y, u, D, z, keep):
  """(y + D u) * silu(z), zeroed where keep == 0."""
  if D is not None:
    y = y + u * D
  if z is not None:
    y = y * jax.nn.silu(z)
  return y if keep is None else y * keep[..., None]


def _fused_full_primal(u, delta, A, B, C, D, z, delta_bias, keep, softplus, reverse):
  """The whole op in one fori_loop over L on the channel-last arrays (no transposes): dt prepared
  in one pass, then per step the state update, readout and epilogue."""
  b, length, d = u.shape
  a_t = _a_state_major(A)

  def at(x, t):
    return None if x is None else jax.lax.dynamic_index_in_dim(x, t, 1, keepdims=False)

  # dt in one pass over (b, L, d): inside the loop XLA fuses the softplus into the (b, n, d) decay
  # and evaluates it d_state times per element.
  dt = _prep_dt(delta, delta_bias, keep, softplus)

  def body(i, carry):
    h, y = carry
    t = length - 1 - i if reverse else i
    u_t, b_t, c_t = at(u, t), at(B, t), at(C, t)
    k_t = at(keep, t)  # (b,) or None
    k_t = None if k_t is None else k_t[:, None]
    dt_t = at(dt, t)
    h = jnp.exp(dt_t[:, None, :] * a_t) * h + (dt_t * u_t)[:, None, :] * b_t[:, :, None]
    y_t = _epilogue(jnp.einsum("bnd,bn->bd", h, c_t), u_t, D, at(z, t), None)
    if k_t is not None:
      y_t = y_t * k_t
    return h, jax.lax.dynamic_update_index_in_dim(y, y_t, t, 1)

  h0 = jnp.zeros((b, A.shape[-1], d), u.dtype)
  _, y = jax.lax.fori_loop(0, length, body, (h0, jnp.zeros_like(u)))
  return y


@partial(jax.custom_vjp, nondiff_argnums=(9, 10, 11))
def _fused_full(u, delta, A, B, C, D, z, delta_bias, keep, softplus, reverse, chunk):
  return _fused_full_primal(u, delta, A, B, C, D, z, delta_bias, keep, softplus, reverse)


def _fused_full_fwd(u, delta, A, B, C, D, z, delta_bias, keep, softplus, reverse, chunk):
  dt = _prep_dt(delta, delta_bias, keep, softplus)
  y_core, h_in = _fused_fwd(u, dt, A, B, C, reverse, chunk)
  out = _epilogue(y_core, u, D, z, keep)
  return out, (u, delta, A, B, C, D, z, delta_bias, keep, y_core, h_in)


def _full_bwd(core_bwd, softplus, u, delta, A, B, C, D, z, delta_bias, keep, y_core, g_out):
  """Cotangents of (u, delta, A, B, C, D, z, delta_bias, keep) of a whole scan op: the epilogue and
  dt preparation by jax.vjp around `core_bwd(dt, dy) -> (du, ddt, dA, dB, dC)`, the recurrence's adjoint."""
  _, epi_vjp = jax.vjp(lambda y, u_, d_, z_: _epilogue(y, u_, d_, z_, keep), y_core, u, D, z)
  dy, du_epi, d_d, d_z = epi_vjp(g_out)
  dt, prep_vjp = jax.vjp(lambda de, bi: _prep_dt(de, bi, keep, softplus), delta, delta_bias)
  du, ddt, d_a, d_b, d_c = core_bwd(dt, dy)
  d_delta, d_bias = prep_vjp(ddt)
  d_keep = None if keep is None else jnp.zeros_like(keep)
  return du + du_epi, d_delta, d_a, d_b, d_c, d_d, d_z, d_bias, d_keep


def _fused_full_bwd(softplus, reverse, chunk, res, g_out):
  u, delta, A, B, C, D, z, delta_bias, keep, y_core, h_in = res
  core = lambda dt, dy: _fused_bwd(u, dt, A, B, C, h_in, dy, reverse, chunk)
  return _full_bwd(core, softplus, u, delta, A, B, C, D, z, delta_bias, keep, y_core, g_out)


_fused_full.defvjp(_fused_full_fwd, _fused_full_bwd)


def _rows_a(A, b):
  """A (d, n) or (b, d, n) -> (b, n, d), the native kernel's state-major layout."""
  return jnp.broadcast_to(_a_state_major(A), (b, A.shape[-1], A.shape[-2]))


def _live_rows(keep):
  """(b,) int32: 1 for rows with an unmasked position; the native kernel skips the others."""
  return jnp.any(keep > 0, axis=1).astype(jnp.int32)


@partial(jax.custom_vjp, nondiff_argnums=(7, 8))
def _native_op(u, delta, A, B, C, D, keep, softplus, reverse):
  """(recurrence + D u) * keep with dt = softplus(delta) * keep, forward and adjoint each one native
  kernel (`ops/scan_cpu.py`), which skips fully masked rows itself. D (d,), keep (b, L) float 0 / 1."""
  return _native_op_fwd(u, delta, A, B, C, D, keep, softplus, reverse)[0]


def _native_op_fwd(u, delta, A, B, C, D, keep, softplus, reverse):
  from mambakd_jax.ops import scan_cpu
  live = _live_rows(keep)
  y, starts = scan_cpu.core_fwd(u, delta, _rows_a(A, u.shape[0]), B, C, D, keep, live, reverse, softplus)
  return y, (u, delta, A, B, C, D, keep, live, starts)


def _native_op_bwd(softplus, reverse, res, g):
  from mambakd_jax.ops import scan_cpu
  u, delta, A, B, C, D, keep, live, starts = res
  du, d_delta, d_a, d_b, d_c, d_d = scan_cpu.core_bwd(u, delta, _rows_a(A, u.shape[0]), B, C, D, keep,
                                                      live, g, starts, reverse, softplus)
  d_a = jnp.sum(d_a, axis=0).T if A.ndim == 2 else jnp.swapaxes(d_a, 1, 2)
  return du, d_delta, d_a, d_b, d_c, jnp.sum(d_d, axis=0), jnp.zeros_like(keep)


_native_op.defvjp(_native_op_fwd, _native_op_bwd)


def _native_full(u, delta, A, B, C, D, z, delta_bias, keep, softplus, reverse):
  """As `_fused_full`, in the native kernel; the delta bias and the silu(z) gate around it are
  differentiated by JAX."""
  if delta_bias is not None:
    delta = delta + delta_bias
  D = jnp.zeros(u.shape[-1:], u.dtype) if D is None else D
  keep = jnp.ones(u.shape[:2], u.dtype) if keep is None else keep
  y = _native_op(u, delta, A, B, C, D, keep, softplus, reverse)
  return y if z is None else y * jax.nn.silu(z)


def fused_chunk(batch: int, length: int, d_state: int, d_inner: int) -> int:
  """Steps per chunk of the fused backward: the largest power of two in [8, _FUSED_CHUNK] with
  chunk * batch * d_state * d_inner <= _FUSED_CHUNK_ELEMS, at most L. The backward stores the
  chunk's states and reads them back in the adjoint pass; on CPU that is memory-bound, and
  chunks that fit in cache measured 1.1-1.3x faster than 128 steps (b*n*d = 1e5..3e5)."""
  per_step = max(1, int(batch) * int(d_state) * int(d_inner))
  t = max(8, min(_FUSED_CHUNK, _FUSED_CHUNK_ELEMS // per_step))
  return int(max(1, min(1 << (t.bit_length() - 1), int(length))))


def _combine(left, right):
  """Associative combine of (decay, input) pairs: apply `left` first, then `right`."""
  a_l, b_l = left
  a_r, b_r = right
  return a_l * a_r, a_r * b_l + b_r


def _scan_associative(u, dt, A, B, C, reverse, chunk=_ASSOC_CHUNK):
  """Chunked associative recurrence. Same shapes as `_scan_sequential`."""
  b, length, d = u.shape
  n = A.shape[-1]
  chunk = min(chunk, length)
  a_t = _a_state_major(A)  # (n, d) or (b, n, d)

  @jax.checkpoint
  def chunk_fn(h, inputs):
    u_c, dt_c, b_c, c_c = inputs  # (T, b, d), (T, b, d), (T, b, n), (T, b, n)
    decay = jnp.exp(dt_c[:, :, None, :] * a_t)                      # (T, b, n, d)
    drive = (dt_c * u_c)[:, :, None, :] * b_c[..., None]             # (T, b, n, d)
    cum_a, cum_b = jax.lax.associative_scan(_combine, (decay, drive), reverse=reverse, axis=0)
    hs = cum_a * h[None] + cum_b                                       # (T, b, n, d)
    h_next = hs[0] if reverse else hs[-1]
    return h_next, jnp.einsum("tbnd,tbn->tbd", hs, c_c)

  xs = tuple(_to_chunks(_pad_time(x, chunk), chunk) for x in (u, dt, B, C))
  h0 = jnp.zeros((b, n, d), u.dtype)
  _, ys = jax.lax.scan(chunk_fn, h0, xs, reverse=reverse)
  return _from_chunks(ys, length)


# Row slabs of the fused path: padded inputs (LION's unused groups) are whole rows at the end of
# the batch; the rows are cut into at most _MAX_SLABS slabs of >= _SLAB_MIN_ROWS rows and a slab
# with no unmasked position is skipped (lax.cond), forward and backward.
_MAX_SLABS = 4
_SLAB_MIN_ROWS = 16


def num_row_slabs(batch: int, masked: bool) -> int:
  """How many row slabs the fused path cuts a (batch, L, .) scan into (1 = no skipping)."""
  return 1 if not masked else max(1, min(_MAX_SLABS, int(batch) // _SLAB_MIN_ROWS))


def _fused_skipping_empty_slabs(u, delta, A, B, C, D, z, delta_bias, keep, softplus, reverse):
  """`_fused_full` over row slabs, skipping slabs whose rows are all masked (their output is 0,
  exactly what the full scan gives there; gradients through skipped slabs are 0 too)."""
  b, length, d = u.shape
  k = num_row_slabs(b, keep is not None)
  if k == 1:
    return _fused_full(u, delta, A, B, C, D, z, delta_bias, keep, softplus, reverse,
                       fused_chunk(b, length, A.shape[-1], d))
  rows = -(-b // k)
  pad = rows * k - b

  def slabs(x):
    if x is None:
      return None
    if pad:
      x = jnp.concatenate([x, jnp.zeros((pad,) + x.shape[1:], x.dtype)], axis=0)
    return x.reshape((k, rows) + x.shape[1:])

  per_row_a = A.ndim == 3
  chunk = fused_chunk(rows, length, A.shape[-1], d)
  xs = {"u": slabs(u), "delta": slabs(delta), "B": slabs(B), "C": slabs(C), "z": slabs(z),
        "keep": slabs(keep), "A": slabs(A) if per_row_a else None}

  def one(x):
    a = x["A"] if per_row_a else A

    def run(_):
      return _fused_full(x["u"], x["delta"], a, x["B"], x["C"], D, x["z"], delta_bias, x["keep"],
                         softplus, reverse, chunk)

    return jax.lax.cond(jnp.any(x["keep"] > 0), run, lambda _: jnp.zeros_like(x["u"]), None)

  y = jax.lax.map(one, xs)
  return y.reshape((rows * k, length, d))[:b]


def default_method(backend: Optional[str] = None) -> str:
  """The method "auto" resolves to on `backend` (default: jax's default backend): on CPU "native"
  where the native kernel builds (`ops/scan_cpu.py`), else "fused"; "associative" on GPU / TPU.
  (Demo student-h train step on a 2-core CPU: 2.15 s fused vs 1.11 s native, KD step 3.21 vs
  2.49 s; benchmarks/steps.py, docs/bench_steps_native.txt.)"""
  backend = backend or jax.default_backend()
  if backend != "cpu":
    return "associative"
  from mambakd_jax.ops import scan_cpu
  return "native" if scan_cpu.available() else "fused"


def resolve_method(method: str, backend: Optional[str] = None) -> str:
  """`method` with "auto" replaced by what it runs on `backend` (see `default_method`)."""
  return default_method(backend) if method == "auto" else method


def selective_scan(u: Array, delta: Array, A: Array, B: Array, C: Array,
                   D: Optional[Array] = None, z: Optional[Array] = None,
                   delta_bias: Optional[Array] = None, delta_softplus: bool = False, *,
                   mask: Optional[Array] = None, reverse: bool = False,
                   method: str = "auto") -> Array:
  """Selective scan. See the module docstring for the math, shapes and methods.

  Args:
    u: (batch, L, d_inner) input.
    delta: (batch, L, d_inner) step sizes (before bias / softplus).
    A: (d_inner, d_state) state matrix (negative reals for a stable scan), or (batch, d_inner,
      d_state) for one per row.
    B: (batch, L, d_state) input projection.
    C: (batch, L, d_state) readout.
    D: optional (d_inner,) skip weight.
    z: optional (batch, L, d_inner) gate; the output is multiplied by silu(z).
    delta_bias: optional (d_inner,) added to delta.
    delta_softplus: apply softplus to delta (+ bias).
    mask: optional (batch, L) bool; False positions are inert and output 0.
    reverse: scan from the last position to the first.
    method: "auto" | "sequential" | "associative" | "fused" | "native" | "pallas".

  Returns:
    y: (batch, L, d_inner) in u's dtype.
  """
  _check_inputs(u, delta, A, B, C, D, z, delta_bias, mask, method)
  method = resolve_method(method)
  cdt = _compute_dtype(u, delta, A, B, C, D, z, delta_bias)
  if method == "native" and cdt != jnp.float32:
    method = "fused"  # the native kernel is float32; float64 (x64 tests) runs the same math in JAX
  if u.shape[1] == 0:
    return jnp.zeros_like(u)
  if method == "pallas":
    from mambakd_jax.ops.scan_pallas import selective_scan_pallas  # imports Pallas only when used
    return selective_scan_pallas(u, delta, A, B, C, D, z, delta_bias, bool(delta_softplus),
                                 mask=mask, reverse=bool(reverse))
  cast = lambda x: None if x is None else x.astype(cdt)
  if method in ("fused", "native"):
    keep = None if mask is None else mask.astype(cdt)
    args = (cast(u), cast(delta), cast(A), cast(B), cast(C), cast(D), cast(z), cast(delta_bias), keep,
            bool(delta_softplus), bool(reverse))
    # native skips fully masked rows itself; fused runs row slabs
    y = _native_full(*args) if method == "native" else _fused_skipping_empty_slabs(*args)
    return y.astype(u.dtype)
  dt = _prep_dt(cast(delta), cast(delta_bias), mask, bool(delta_softplus))
  uc, a, bc, cc = cast(u), cast(A), cast(B), cast(C)
  if method == "sequential":
    y = _scan_sequential(uc, dt, a, bc, cc, reverse)
  else:
    y = _scan_associative(uc, dt, a, bc, cc, reverse)
  if D is not None:
    y = y + uc * D.astype(cdt)
  if z is not None:
    y = y * jax.nn.silu(z.astype(cdt))
  if mask is not None:
    y = jnp.where(mask[..., None], y, jnp.zeros((), cdt))
  return y.astype(u.dtype)
