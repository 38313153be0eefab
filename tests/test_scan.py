"""Selective scan: every method against an independent naive numpy double loop."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mambakd_jax.ops import scan as scan_lib
from mambakd_jax.ops.scan import selective_scan

METHODS = ("sequential", "associative", "fused", "native")


def naive_scan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False,
               mask=None, reverse=False):
  """mamba-ssm selective_scan_ref semantics, float64 numpy, explicit loops over batch and time."""
  u, delta, A, B, C = (np.asarray(x, np.float64) for x in (u, delta, A, B, C))
  batch, length, d_inner = u.shape
  d_state = A.shape[1]
  y = np.zeros((batch, length, d_inner))
  for b in range(batch):
    h = np.zeros((d_inner, d_state))
    for t in (range(length - 1, -1, -1) if reverse else range(length)):
      if mask is not None and not mask[b, t]:
        continue  # inert: state unchanged, output 0
      dt = delta[b, t].copy()
      if delta_bias is not None:
        dt = dt + np.asarray(delta_bias, np.float64)
      if delta_softplus:
        dt = np.log1p(np.exp(dt))
      h = np.exp(dt[:, None] * A) * h + (dt * u[b, t])[:, None] * B[b, t][None, :]
      out = h @ C[b, t]
      if D is not None:
        out = out + np.asarray(D, np.float64) * u[b, t]
      if z is not None:
        zz = np.asarray(z[b, t], np.float64)
        out = out * zz / (1.0 + np.exp(-zz))
      y[b, t] = out
  return y


def make_inputs(rng, batch, length, d_inner, d_state, dtype=np.float32, with_mask=False):
  u = rng.standard_normal((batch, length, d_inner))
  delta = rng.uniform(-1.5, 0.5, (batch, length, d_inner))
  A = -rng.uniform(0.2, 2.0, (d_inner, d_state))
  B = rng.standard_normal((batch, length, d_state))
  C = rng.standard_normal((batch, length, d_state))
  D = rng.standard_normal(d_inner)
  z = rng.standard_normal((batch, length, d_inner))
  bias = rng.uniform(-1.0, 1.0, d_inner)
  out = dict(u=u, delta=delta, A=A, B=B, C=C, D=D, z=z, delta_bias=bias)
  out = {k: v.astype(dtype) for k, v in out.items()}
  mask = rng.random((batch, length)) < 0.7 if with_mask else None
  return out, mask


options = st.fixed_dictionaries({
    "batch": st.integers(1, 2), "length": st.sampled_from([1, 2, 7, 19]),
    "d_inner": st.sampled_from([1, 3]), "d_state": st.sampled_from([1, 4]),
    "use_D": st.booleans(), "use_z": st.booleans(),
    "use_bias": st.booleans(), "softplus": st.booleans(), "reverse": st.booleans(),
    "use_mask": st.booleans(), "seed": st.integers(0, 2**31 - 1)})


def _run_case(o, dtype, tol):
  rng = np.random.default_rng(o["seed"])
  x, mask = make_inputs(rng, o["batch"], o["length"], o["d_inner"], o["d_state"], dtype,
                        o["use_mask"])
  kw = dict(D=x["D"] if o["use_D"] else None, z=x["z"] if o["use_z"] else None,
            delta_bias=x["delta_bias"] if o["use_bias"] else None,
            delta_softplus=o["softplus"])
  delta = x["delta"] if o["softplus"] else np.abs(x["delta"])  # keep dt >= 0 without softplus
  ref = naive_scan(x["u"], delta, x["A"], x["B"], x["C"], mask=mask, reverse=o["reverse"], **kw)
  for method in METHODS:
    fn = jax.jit(partial(selective_scan, reverse=o["reverse"], method=method,
                         delta_softplus=kw.pop("delta_softplus", o["softplus"])))
    y = fn(x["u"], delta, x["A"], x["B"], x["C"], mask=mask, **kw)
    kw["delta_softplus"] = o["softplus"]
    assert y.dtype == dtype
    np.testing.assert_allclose(np.asarray(y, np.float64), ref, rtol=tol, atol=tol,
                               err_msg=method)


@settings(max_examples=10, deadline=None)
@given(options)
def test_methods_match_naive_float32(o):
  _run_case(o, np.float32, 2e-4)


@settings(max_examples=5, deadline=None)
@given(options)
def test_methods_match_naive_float64(o):
  with jax.enable_x64(True):
    _run_case(o, np.float64, 1e-10)


@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("chunk", [1, 3, 8])
def test_chunked_paths_across_chunk_boundaries(reverse, chunk):
  """Many chunks, a ragged last chunk, masked positions: chunked methods == naive."""
  rng = np.random.default_rng(chunk + 10 * reverse)
  x, mask = make_inputs(rng, 2, 21, 3, 2, with_mask=True)
  dt = scan_lib._prep_dt(jnp.asarray(x["delta"], jnp.float32), jnp.asarray(x["delta_bias"], jnp.float32),
                         jnp.asarray(mask), True)
  args = (jnp.asarray(x["u"]), dt, jnp.asarray(x["A"]), jnp.asarray(x["B"]), jnp.asarray(x["C"]))
  ref = naive_scan(x["u"], x["delta"], x["A"], x["B"], x["C"], delta_bias=x["delta_bias"],
                   delta_softplus=True, mask=mask, reverse=reverse)
  ref_core = np.where(mask[..., None], ref, 0.0)  # the bare recurrence leaves masked outputs
  fused = lambda u, dt, A, B, C, reverse, chunk: scan_lib._fused_full(
      u, dt, A, B, C, None, None, None, None, False, reverse, chunk)  # the bare recurrence
  for fn in (partial(scan_lib._scan_associative, chunk=chunk), partial(fused, chunk=chunk)):
    y = np.where(mask[..., None], np.asarray(fn(*args, reverse)), 0.0)
    np.testing.assert_allclose(y, ref_core, rtol=2e-4, atol=2e-4)


def _padded_copy(rng, x, n_pad):
  """Inserts n_pad garbage tokens at random positions of every (batch, L, .) array."""
  length = x["u"].shape[1]
  total = length + n_pad
  pad_pos = np.sort(rng.choice(total, n_pad, replace=False))
  valid_pos = np.setdiff1d(np.arange(total), pad_pos)
  out = {}
  for k, v in x.items():
    if v.ndim == 3:
      big = rng.standard_normal((v.shape[0], total, v.shape[2])).astype(v.dtype) * 3.0
      big[:, valid_pos] = v
      out[k] = big
    else:
      out[k] = v
  mask = np.zeros((x["u"].shape[0], total), bool)
  mask[:, valid_pos] = True
  return out, mask, valid_pos


@pytest.mark.parametrize("reverse", [False, True])
def test_padding_anywhere_is_inert_values_and_grads(reverse):
  """Garbage tokens inserted anywhere: valid outputs unchanged, padded outputs 0; for the
  reference method also every gradient (padded entries 0). Gradients of the other methods are
  tied to the reference under masking by `test_gradients_of_all_inputs_match_sequential`."""
  rng = np.random.default_rng(7 + reverse)
  x, _ = make_inputs(rng, 2, 9, 3, 2)
  xp, mask, valid = _padded_copy(rng, x, 6)
  names = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")
  w = rng.standard_normal(x["u"].shape).astype(np.float32)
  wp = np.zeros(xp["u"].shape, np.float32)
  wp[:, valid] = w

  def loss(method, weights, m, *args):
    kw = dict(zip(names, args))
    y = selective_scan(delta_softplus=True, mask=m, reverse=reverse, method=method, **kw)
    return jnp.sum(y * weights), y

  ref = naive_scan(**x, delta_softplus=True, reverse=reverse)
  for method in METHODS:
    yp = jax.jit(partial(loss, method))(wp, mask, *[xp[k] for k in names])[1]
    np.testing.assert_allclose(np.asarray(yp)[:, valid], ref, rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(yp)[~mask] == 0.0)

  grad_fn = jax.value_and_grad(partial(loss, "sequential"), argnums=tuple(range(2, 10)),
                               has_aux=True)
  (_, y), g = jax.jit(grad_fn)(w, None, *[x[k] for k in names])
  (_, yp), gp = jax.jit(grad_fn)(wp, mask, *[xp[k] for k in names])
  for k, a, b in zip(names, g, gp):
    a, b = np.asarray(a), np.asarray(b)
    if a.ndim == 3:
      np.testing.assert_allclose(b[:, valid], a, rtol=1e-4, atol=1e-5, err_msg=k)
      assert np.all(b[~mask] == 0.0), k
    else:
      np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5, err_msg=k)


@pytest.mark.parametrize("reverse", [False, True])
def test_gradients_of_all_inputs_match_sequential(reverse):
  rng = np.random.default_rng(3)
  x, mask = make_inputs(rng, 2, 13, 3, 4, with_mask=True)
  names = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")

  def loss(method, *args):
    y = selective_scan(delta_softplus=True, mask=mask, reverse=reverse, method=method,
                       **dict(zip(names, args)))
    return jnp.sum(jnp.sin(y))

  args = [x[k] for k in names]
  ref = jax.jit(jax.grad(partial(loss, "sequential"), argnums=tuple(range(8))))(*args)
  for method in ("associative", "fused", "native"):
    g = jax.jit(jax.grad(partial(loss, method), argnums=tuple(range(8))))(*[x[k] for k in names])
    for k, a, b in zip(names, ref, g):
      np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5,
                                 err_msg=f"{method} d{k}")


def test_reverse_equals_forward_on_flipped_sequence():
  rng = np.random.default_rng(11)
  x, _ = make_inputs(rng, 2, 10, 3, 2)
  flip = {k: (v[:, ::-1].copy() if v.ndim == 3 else v) for k, v in x.items()}
  for method in METHODS:
    y_rev = selective_scan(**x, delta_softplus=True, reverse=True, method=method)
    y_flip = selective_scan(**flip, delta_softplus=True, method=method)
    np.testing.assert_allclose(np.asarray(y_rev), np.asarray(y_flip)[:, ::-1], rtol=1e-5,
                               atol=1e-5)


def test_jit_and_vmap():
  rng = np.random.default_rng(5)
  xs = [make_inputs(rng, 2, 7, 3, 2)[0] for _ in range(3)]
  stacked = {k: np.stack([x[k] for x in xs]) for k in xs[0]}
  for method in METHODS:
    f = jax.jit(jax.vmap(partial(selective_scan, delta_softplus=True, method=method)))
    y = f(**stacked)
    for i, x in enumerate(xs):
      ref = naive_scan(**x, delta_softplus=True)
      np.testing.assert_allclose(np.asarray(y[i]), ref, rtol=2e-4, atol=2e-4)


def test_bfloat16_inputs_return_bfloat16():
  rng = np.random.default_rng(2)
  x, _ = make_inputs(rng, 1, 6, 2, 2)
  xb = {k: jnp.asarray(v, jnp.bfloat16) for k, v in x.items()}
  y = selective_scan(**xb, delta_softplus=True)
  assert y.dtype == jnp.bfloat16
  ref = naive_scan(**{k: np.asarray(v, np.float32) for k, v in xb.items()}, delta_softplus=True)
  np.testing.assert_allclose(np.asarray(y, np.float32), ref, rtol=3e-2, atol=3e-2)


def test_auto_method_by_backend(monkeypatch):
  from mambakd_jax.ops import scan_cpu
  assert scan_lib.default_method("cpu") == ("native" if scan_cpu.available() else "fused")
  monkeypatch.setattr(scan_cpu, "available", lambda: False)   # no C++ compiler: the pure-JAX kernel
  assert scan_lib.default_method("cpu") == "fused"
  monkeypatch.undo()
  assert scan_lib.default_method("gpu") == "associative"
  assert scan_lib.default_method("tpu") == "associative"
  rng = np.random.default_rng(4)
  x, mask = make_inputs(rng, 1, 5, 2, 2, with_mask=True)
  np.testing.assert_allclose(
      np.asarray(selective_scan(**x, mask=mask)),
      np.asarray(selective_scan(**x, mask=mask, method="sequential")), rtol=1e-6, atol=1e-6)


def test_value_errors():
  rng = np.random.default_rng(0)
  x, _ = make_inputs(rng, 2, 5, 3, 2)

  def call(**over):
    kw = dict(x)
    kw.update(over)
    return selective_scan(**kw)

  with pytest.raises(ValueError, match="u must be"):
    call(u=x["u"][0])
  with pytest.raises(ValueError, match="delta must have shape"):
    call(delta=x["delta"][:, :4])
  with pytest.raises(ValueError, match="A must be"):
    call(A=x["A"][:2])
  with pytest.raises(ValueError, match="B must have shape"):
    call(B=x["B"][..., :1])
  with pytest.raises(ValueError, match="C must have shape"):
    call(C=x["C"][:1])
  with pytest.raises(ValueError, match="D must have shape"):
    call(D=x["D"][:2])
  with pytest.raises(ValueError, match="z must have shape"):
    call(z=x["z"][:, :, :2])
  with pytest.raises(ValueError, match="delta_bias must have shape"):
    call(delta_bias=np.zeros(4, np.float32))
  with pytest.raises(ValueError, match="mask must have shape"):
    call(mask=np.ones((2, 4), bool))
  with pytest.raises(ValueError, match="mask must be bool"):
    call(mask=np.ones((2, 5), np.int32))
  with pytest.raises(ValueError, match="delta dtype"):
    call(delta=x["delta"].astype(np.float16))
  with pytest.raises(ValueError, match="real floating"):
    call(u=np.ones((2, 5, 3), np.int32))
  with pytest.raises(ValueError, match="real floating"):
    call(A=x["A"].astype(np.complex64))
  with pytest.raises(ValueError, match="unknown method"):
    call(method="cuda")


@pytest.mark.parametrize("reverse", [False, True])
def test_fused_custom_vjp_matches_finite_differences_of_naive_loop(reverse):
  """float64: the hand-written adjoint of "fused" against central differences of `naive_scan`."""
  rng = np.random.default_rng(21 + reverse)
  with jax.enable_x64(True):
    x, mask = make_inputs(rng, 2, 7, 2, 3, np.float64, with_mask=True)
    names = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")
    w = rng.standard_normal(x["u"].shape)

    def f_jax(*args):
      y = selective_scan(**dict(zip(names, args)), delta_softplus=True, mask=mask,
                         reverse=reverse, method="fused")
      return jnp.sum(y * w)

    grads = jax.jit(jax.grad(f_jax, argnums=tuple(range(8))))(*[x[k] for k in names])
  for i, k in enumerate(names):
    for _ in range(2):
      idx = tuple(rng.integers(0, s) for s in x[k].shape)
      vals = []
      for sign in (1.0, -1.0):
        xx = {kk: vv.copy() for kk, vv in x.items()}
        xx[k][idx] += sign * 1e-6
        vals.append(np.sum(naive_scan(**xx, delta_softplus=True, mask=mask, reverse=reverse) * w))
      fd = (vals[0] - vals[1]) / 2e-6
      np.testing.assert_allclose(float(grads[i][idx]), fd, rtol=1e-5, atol=1e-7, err_msg=k)


@pytest.mark.parametrize("reverse", [False, True])
def test_per_row_A_matches_naive_and_per_row_gradients(reverse):
  """A of shape (batch, d_inner, d_state): row b scans with A[b] (values vs the naive loop run row by
  row); dA[b] equals the gradient of row b alone with a shared A."""
  rng = np.random.default_rng(11)
  x, mask = make_inputs(rng, 3, 11, 3, 4, with_mask=True)
  a_rows = -rng.uniform(0.2, 2.0, (3, 3, 4)).astype(np.float32)
  kw = dict(D=x["D"], z=x["z"], delta_bias=x["delta_bias"], delta_softplus=True, reverse=reverse)
  ref = np.concatenate([naive_scan(x["u"][b:b + 1], x["delta"][b:b + 1], a_rows[b], x["B"][b:b + 1],
                                   x["C"][b:b + 1], mask=mask[b:b + 1], **dict(kw, z=x["z"][b:b + 1]))
                        for b in range(3)])
  for method in ("sequential", "associative", "fused", "native"):
    y = selective_scan(x["u"], x["delta"], a_rows, x["B"], x["C"], mask=mask, method=method, **kw)
    np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-4, atol=1e-5, err_msg=method)

    def loss_rows(a):
      return jnp.sum(jnp.sin(selective_scan(x["u"], x["delta"], a, x["B"], x["C"], mask=mask,
                                            method=method, **kw)))

    def loss_one(a, b):
      sl = lambda t: t[b:b + 1]
      return jnp.sum(jnp.sin(selective_scan(sl(x["u"]), sl(x["delta"]), a, sl(x["B"]), sl(x["C"]),
                                            mask=mask[b:b + 1], method=method, D=x["D"],
                                            z=sl(x["z"]), delta_bias=x["delta_bias"],
                                            delta_softplus=True, reverse=reverse)))

    g = np.asarray(jax.grad(loss_rows)(jnp.asarray(a_rows)))
    for b in range(3):
      np.testing.assert_allclose(g[b], np.asarray(jax.grad(loss_one)(jnp.asarray(a_rows[b]), b)),
                                 rtol=1e-4, atol=1e-5, err_msg=f"{method} dA row {b}")
  with pytest.raises(ValueError, match="A must be"):
    selective_scan(x["u"], x["delta"], a_rows[:2], x["B"], x["C"])


@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("batch", [64, 50])
def test_fused_row_slabs_skip_empty_rows_values_and_grads(reverse, batch):
  """Batches big enough for row slabs (some all-masked, one with a single live row, a ragged
  last slab): fused values and gradients of every input equal the sequential reference; rows
  with no live position give 0 and get 0 gradient."""
  assert scan_lib.num_row_slabs(batch, True) > 1
  rng = np.random.default_rng(batch + reverse)
  x, mask = make_inputs(rng, batch, 5, 3, 2, with_mask=True)
  mask[16:32] = False                     # a whole slab of padding rows (skipped)
  mask[33:] = False
  mask[33, 2] = True                      # one live position keeps its slab
  a_rows = -rng.uniform(0.2, 2.0, (batch, 3, 2)).astype(np.float32)
  args = [jnp.asarray(x[k]) for k in ("u", "delta")] + [jnp.asarray(a_rows)] + [
      jnp.asarray(x[k]) for k in ("B", "C", "D", "z", "delta_bias")]

  def loss(method):
    def f(u, delta, a, b, c, d, z, bias):
      y = scan_lib.selective_scan(u, delta, a, b, c, d, z, bias, True, mask=jnp.asarray(mask),
                                  reverse=reverse, method=method)
      return jnp.sum(jnp.sin(y) * y), y
    return f

  (lf, yf), gf = jax.value_and_grad(loss("fused"), argnums=tuple(range(8)), has_aux=True)(*args)
  (ls, ys), gs = jax.value_and_grad(loss("sequential"), argnums=tuple(range(8)), has_aux=True)(*args)
  np.testing.assert_allclose(np.asarray(yf), np.asarray(ys), rtol=1e-4, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(yf)[16:32], 0.0)
  for a, b in zip(gf, gs):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-5)
  dead = ~mask.any(axis=1)
  assert np.all(np.asarray(gf[0])[dead] == 0) and np.all(np.asarray(gf[2])[dead] == 0)
