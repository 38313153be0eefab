"""The native XLA:CPU selective-scan kernel (`ops/scan_cpu.py`) against the naive numpy loop and the
sequential reference: many chunks with a ragged last one, masks, reverse, per-row A, the
multi-threaded row split, and the switch that turns it off."""

import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.ops import scan_cpu
from mambakd_jax.ops.scan import selective_scan

from test_scan import make_inputs, naive_scan


def test_builds_where_a_compiler_exists():
  if not (os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")):
    pytest.skip("no C++ compiler on this machine")
  assert scan_cpu.available(), scan_cpu.unavailable_reason()


@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("rows,length,d_inner,per_row", [(3, 150, 5, False), (4, 70, 13, False),
                                                         (64, 130, 32, True)])
def test_native_matches_naive_and_sequential_grads(reverse, rows, length, d_inner, per_row):
  """L spans 3 chunks of 64 (the last ragged); (64, 130, 32, 16) runs the rows on 2+ threads; the kernel
  takes channels in blocks of 8: d_inner 5 is all remainder, 13 one block and a remainder, 32 four blocks."""
  if not scan_cpu.available():
    pytest.skip(scan_cpu.unavailable_reason())
  rng = np.random.default_rng(rows + length)
  x, mask = make_inputs(rng, rows, length, d_inner, 16, with_mask=True)
  if per_row:
    x["A"] = -rng.uniform(0.2, 2.0, (rows, d_inner, 16)).astype(np.float32)
  kw = dict(delta_softplus=True, mask=mask, reverse=reverse)
  y = selective_scan(**x, **kw, method="native")
  if per_row:
    row = lambda b: {k: (v[b] if k == "A" else v[b:b + 1] if np.ndim(v) == 3 else v) for k, v in x.items()}
    ref = np.concatenate([naive_scan(**row(b), delta_softplus=True, mask=mask[b:b + 1], reverse=reverse)
                          for b in range(0, rows, 16)])
    got = np.asarray(y)[::16]
  else:
    ref, got = naive_scan(**x, **kw), np.asarray(y)
  np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)
  names = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")

  def loss(method, *args):
    out = selective_scan(*args[:5], D=args[5], z=args[6], delta_bias=args[7], method=method, **kw)
    return jnp.sum(jnp.sin(out))

  grads = {m: jax.jit(jax.grad(lambda *a, m=m: loss(m, *a), argnums=tuple(range(8))))(*[x[k] for k in names])
           for m in ("sequential", "native")}
  for k, a, b in zip(names, grads["native"], grads["sequential"]):
    scale = float(np.max(np.abs(np.asarray(b)))) + 1e-6
    np.testing.assert_allclose(np.asarray(a) / scale, np.asarray(b) / scale, atol=2e-5, err_msg=k)


def test_switched_off_is_unavailable_with_its_reason():
  code = "from mambakd_jax.ops import scan_cpu; print(scan_cpu.available(), scan_cpu.unavailable_reason())"
  out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, MAMBAKD_NO_NATIVE="1"),
                       capture_output=True, text=True, check=True).stdout.split()
  assert out[0] == "False" and "MAMBAKD_NO_NATIVE" in " ".join(out)


def test_unavailable_native_gives_one_clear_error(monkeypatch):
  monkeypatch.setattr(scan_cpu, "_load", lambda: (None, "no C++ compiler found (set $CXX)"))
  x, _ = make_inputs(np.random.default_rng(0), 1, 4, 2, 2)
  with pytest.raises(RuntimeError, match="method 'native' is unavailable: no C\\+\\+ compiler"):
    selective_scan(**x, method="native")


@pytest.mark.parametrize("reverse", [False, True])
def test_native_skips_fully_masked_rows_exactly(reverse):
  """Rows with no unmasked position are skipped by the kernel (no row slabs on this path): outputs and
  every gradient equal the sequential reference's, including the rows next to skipped ones."""
  if not scan_cpu.available():
    pytest.skip(scan_cpu.unavailable_reason())
  rng = np.random.default_rng(7)
  x, mask = make_inputs(rng, 6, 70, 8, 16, with_mask=True)
  mask = np.array(mask)
  mask[1] = False
  mask[4] = False
  x["A"] = -rng.uniform(0.2, 2.0, (6, 8, 16)).astype(np.float32)
  names = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")

  def loss(method, *args):
    out = selective_scan(*args[:5], D=args[5], z=args[6], delta_bias=args[7], method=method,
                         delta_softplus=True, mask=mask, reverse=reverse)
    return jnp.sum(jnp.sin(out)), out

  res = {m: jax.jit(jax.value_and_grad(lambda *a, m=m: loss(m, *a), argnums=tuple(range(8)), has_aux=True))(
      *[x[k] for k in names]) for m in ("sequential", "native")}
  (_, y_n), g_n = res["native"]
  (_, y_s), g_s = res["sequential"]
  np.testing.assert_allclose(np.asarray(y_n), np.asarray(y_s), rtol=1e-4, atol=1e-5)
  assert not np.asarray(y_n)[[1, 4]].any()
  for k, a, b in zip(names, g_n, g_s):
    scale = float(np.max(np.abs(np.asarray(b)))) + 1e-6
    np.testing.assert_allclose(np.asarray(a) / scale, np.asarray(b) / scale, atol=2e-5, err_msg=k)


@pytest.mark.parametrize("softplus,with_d,with_mask,with_z,with_bias", [
    (True, True, True, True, True), (True, False, False, False, False), (False, True, False, True, False),
    (False, False, True, False, True)])
def test_native_op_options_and_softplus_tails(softplus, with_d, with_mask, with_z, with_bias):
  """The kernel applies the softplus (both tails: delta in [-30, 12]), the D skip and the mask itself;
  every combination of the optional inputs matches the sequential reference, outputs and gradients."""
  if not scan_cpu.available():
    pytest.skip(scan_cpu.unavailable_reason())
  rng = np.random.default_rng(11)
  x, mask = make_inputs(rng, 5, 75, 12, 16, with_mask=with_mask)
  if softplus:
    x["delta"] = rng.uniform(-30.0, 12.0, x["delta"].shape).astype(np.float32)
  else:
    x["delta"] = rng.uniform(0.01, 0.5, x["delta"].shape).astype(np.float32)  # dt > 0 without softplus
    x["delta_bias"] = np.abs(x["delta_bias"]) * 0.1
  names = ["u", "delta", "A", "B", "C"] + [k for k, on in (("D", with_d), ("z", with_z),
                                                           ("delta_bias", with_bias)) if on]

  def loss(method, *args):
    kw = dict(zip(names, args))
    out = selective_scan(**kw, delta_softplus=softplus, mask=mask, method=method)
    return jnp.sum(jnp.sin(out)), out

  res = {m: jax.jit(jax.value_and_grad(lambda *a, m=m: loss(m, *a), argnums=tuple(range(len(names))),
                                       has_aux=True))(*[x[k] for k in names]) for m in ("sequential", "native")}
  np.testing.assert_allclose(np.asarray(res["native"][0][1]), np.asarray(res["sequential"][0][1]),
                             rtol=1e-4, atol=1e-5)
  for k, a, b in zip(names, res["native"][1], res["sequential"][1]):
    scale = float(np.max(np.abs(np.asarray(b)))) + 1e-6
    np.testing.assert_allclose(np.asarray(a) / scale, np.asarray(b) / scale, atol=2e-5, err_msg=k)


@pytest.mark.parametrize("anti_causal", [False, True])
@pytest.mark.parametrize("rows,length,channels", [(2, 1, 3), (3, 9, 5), (40, 150, 48)])
def test_native_conv1d_silu_matches_naive_loop(anti_causal, rows, length, channels):
  """silu(depthwise conv + bias) and its gradients (x, kernel, bias) against a naive numpy loop in
  float64, incl. sequences shorter than the kernel; (40, 150, 48) splits the rows over threads."""
  if not scan_cpu.available():
    pytest.skip(scan_cpu.unavailable_reason())
  rng = np.random.default_rng(rows * length)
  x = rng.standard_normal((rows, length, channels))
  kernel = rng.standard_normal((4, channels))
  bias = rng.standard_normal(channels)
  w = rng.standard_normal((rows, length, channels))      # loss = sum(w * silu(conv(x)))
  taps = [(t, k, t - 3 + k if not anti_causal else t + 3 - k) for t in range(length) for k in range(4)]
  taps = [(t, k, s) for t, k, s in taps if 0 <= s < length]
  pre = np.zeros_like(x) + bias
  for t, k, s in taps:
    pre[:, t] += kernel[k] * x[:, s]
  sig = 1.0 / (1.0 + np.exp(-pre))
  dpre = w * sig * (1.0 + pre * (1.0 - sig))
  dx, dk = np.zeros_like(x), np.zeros_like(kernel)
  for t, k, s in taps:
    dx[:, s] += dpre[:, t] * kernel[k]
    dk[k] += np.sum(dpre[:, t] * x[:, s], axis=0)
  db = dpre.sum(axis=(0, 1))
  args = [jnp.asarray(v, jnp.float32) for v in (x, kernel, bias)]
  out = scan_cpu.conv1d_silu(*args, anti_causal)
  np.testing.assert_allclose(np.asarray(out), pre * sig, rtol=1e-5, atol=1e-5)
  f = lambda *a: jnp.sum(jnp.asarray(w, jnp.float32) * scan_cpu.conv1d_silu(*a, anti_causal))
  got = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(*args)
  for name, a, b in zip(("x", "kernel", "bias"), got, (dx, dk, db)):
    np.testing.assert_allclose(np.asarray(a), b, rtol=1e-4, atol=1e-4, err_msg=name)


@pytest.mark.parametrize("n", [2, 7, 255, 257, 20000])
def test_native_argsort_matches_numpy_stable(n):
  """Radix argsort vs numpy's stable argsort: ties (few distinct keys), negative keys, the int32
  extremes (the padding sentinel), all-equal keys (every digit pass skipped); and the portable
  lax.sort path of `sparse.stable_argsort` gives the same permutation."""
  if not scan_cpu.available():
    pytest.skip(scan_cpu.unavailable_reason())
  from mambakd_jax.ops.sparse import stable_argsort
  rng = np.random.default_rng(n)
  cases = [rng.integers(0, 3, n), rng.integers(-2 ** 31, 2 ** 31 - 1, n), np.full(n, 5),
           np.where(rng.random(n) < 0.3, np.iinfo(np.int32).max, rng.integers(-2 ** 20, 2 ** 20, n))]
  cases[1][:2] = [np.iinfo(np.int32).min, np.iinfo(np.int32).max]
  for keys in cases:
    keys = keys.astype(np.int32)
    ref = np.argsort(keys, kind="stable")
    np.testing.assert_array_equal(np.asarray(scan_cpu.argsort_s32(keys)), ref)
    np.testing.assert_array_equal(np.asarray(jax.jit(stable_argsort)(keys)), ref)
    portable = jax.lax.sort((jnp.asarray(keys), jnp.arange(n, dtype=jnp.int32)), num_keys=1, is_stable=True)[1]
    np.testing.assert_array_equal(np.asarray(portable), ref)
  rows = rng.integers(0, 4, (3, n)).astype(np.int32)   # leading axes: one sort per row
  np.testing.assert_array_equal(np.asarray(scan_cpu.argsort_s32(rows)), np.argsort(rows, axis=-1, kind="stable"))
