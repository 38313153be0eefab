"""The Pallas selective-scan kernel: interpret-mode equality with the sequential reference (values
and gradients of every float input) and lowering for CUDA (Triton) without a GPU."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mambakd_jax.ops import scan_pallas as sp
from mambakd_jax.ops.scan import selective_scan

NAMES = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")
TRITON_TARGET = "__gpu$xla.gpu.triton"


def _inputs(rng, batch, length, d_inner, d_state, per_row_a=False, dtype=np.float32):
  x = dict(u=rng.standard_normal((batch, length, d_inner)),
           delta=rng.uniform(-1.5, 0.5, (batch, length, d_inner)),
           A=-rng.uniform(0.2, 2.0, ((batch,) if per_row_a else ()) + (d_inner, d_state)),
           B=rng.standard_normal((batch, length, d_state)),
           C=rng.standard_normal((batch, length, d_state)),
           D=rng.standard_normal(d_inner), z=rng.standard_normal((batch, length, d_inner)),
           delta_bias=rng.uniform(-1.0, 1.0, d_inner))
  return {k: v.astype(dtype) for k, v in x.items()}


def _value_and_grads(fn, x, w, mask, names, **kw):
  """y and the gradients of sum(y * w) w.r.t. the inputs `names` (others passed as given)."""
  def loss(*args):
    y = fn(**dict(x, **dict(zip(names, args))), mask=mask, **kw)
    return jnp.sum(y * w), y
  (_, y), g = jax.jit(jax.value_and_grad(loss, argnums=tuple(range(len(names))), has_aux=True))(
      *[x[k] for k in names])
  return np.asarray(y), [np.asarray(a) for a in g]


options = st.fixed_dictionaries({
    "batch": st.integers(1, 3), "length": st.sampled_from([1, 6, 13]),
    "d_inner": st.sampled_from([3, 8]), "d_state": st.sampled_from([1, 3, 4]),
    "block_d": st.sampled_from([None, 4]), "chunk": st.sampled_from([None, 1, 4]),
    "use_D": st.booleans(), "use_z": st.booleans(), "use_bias": st.booleans(),
    "softplus": st.booleans(), "reverse": st.booleans(), "use_mask": st.booleans(),
    "per_row_a": st.booleans(), "seed": st.integers(0, 2**31 - 1)})


@settings(max_examples=6, deadline=None)
@given(options)
def test_interpret_matches_sequential_values_and_grads(o):
  """Random shapes (padded d_inner / d_state, several channel blocks, ragged chunks) and options:
  y and the gradient of every float input equal "sequential"; masked positions give exactly 0,
  and so do the gradients of u, delta, z there."""
  rng = np.random.default_rng(o["seed"])
  x = _inputs(rng, o["batch"], o["length"], o["d_inner"], o["d_state"], o["per_row_a"])
  if not o["softplus"]:
    x["delta"] = np.abs(x["delta"])
  for k, flag in (("D", "use_D"), ("z", "use_z"), ("delta_bias", "use_bias")):
    if not o[flag]:
      x[k] = None
  mask = rng.random((o["batch"], o["length"])) < 0.7 if o["use_mask"] else None
  names = tuple(k for k in NAMES if x[k] is not None)
  w = rng.standard_normal(x["u"].shape).astype(np.float32)
  kw = dict(delta_softplus=o["softplus"], reverse=o["reverse"])
  y, g = _value_and_grads(partial(sp.selective_scan_pallas, block_d=o["block_d"],
                                  chunk=o["chunk"], interpret=True), x, w, mask, names, **kw)
  y_ref, g_ref = _value_and_grads(partial(selective_scan, method="sequential"), x, w, mask, names,
                                  **kw)
  np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
  for k, a, b in zip(names, g, g_ref):
    assert a.shape == b.shape and a.dtype == b.dtype, k
    scale = max(1.0, float(np.abs(b).max()))
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=2e-5 * scale, err_msg=f"d{k}")
  if mask is not None:
    assert np.all(y[~mask] == 0.0)
    for k, a in zip(names, g):
      if k in ("u", "delta", "z"):
        assert np.all(a[~mask] == 0.0), k


@pytest.mark.parametrize("reverse", [False, True])
def test_float64_every_feature_at_once(reverse):
  """float64, so any mismatch is a bug, not rounding: per-row A, a mask, softplus, D, z, bias,
  d_inner 6 in two padded blocks of 4, d_state 3 padded to 4, L = 11 in ragged chunks of 4."""
  rng = np.random.default_rng(5 + reverse)
  with jax.enable_x64(True):
    x = _inputs(rng, 2, 11, 6, 3, per_row_a=True, dtype=np.float64)
    mask = rng.random((2, 11)) < 0.6
    w = rng.standard_normal(x["u"].shape)
    kw = dict(delta_softplus=True, reverse=reverse)
    y, g = _value_and_grads(partial(sp.selective_scan_pallas, block_d=4, chunk=4, interpret=True),
                            x, w, mask, NAMES, **kw)
    y_ref, g_ref = _value_and_grads(partial(selective_scan, method="sequential"), x, w, mask,
                                    NAMES, **kw)
  assert y.dtype == np.float64
  np.testing.assert_allclose(y, y_ref, rtol=1e-11, atol=1e-12)
  for k, a, b in zip(NAMES, g, g_ref):
    assert a.dtype == np.float64, k
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-11, err_msg=f"d{k}")


def test_method_pallas_dispatch_and_dtypes():
  """selective_scan(method="pallas") on CPU runs the kernel in interpret mode; bfloat16 inputs give
  bfloat16 outputs and gradients; L = 0 gives an empty result."""
  rng = np.random.default_rng(1)
  x = _inputs(rng, 2, 7, 3, 2, per_row_a=True)
  mask = rng.random((2, 7)) < 0.6
  kw = dict(delta_softplus=True, reverse=True, mask=mask)
  y = selective_scan(**x, method="pallas", **kw)
  y_ref = selective_scan(**x, method="sequential", **kw)
  np.testing.assert_allclose(np.asarray(y), np.asarray(y_ref), rtol=1e-5, atol=1e-5)
  xb = {k: jnp.asarray(v, jnp.bfloat16) for k, v in x.items()}
  yb, vjp = jax.vjp(lambda u, a: selective_scan(**dict(xb, u=u, A=a), method="pallas", **kw),
                    xb["u"], xb["A"])
  assert yb.dtype == jnp.bfloat16
  assert all(g.dtype == jnp.bfloat16 for g in vjp(jnp.ones_like(yb)))
  empty = {k: (v[:, :0] if v.ndim == 3 and k != "A" else v) for k, v in x.items()}
  assert selective_scan(**empty, method="pallas").shape == (2, 0, 3)
  with pytest.raises(ValueError, match="power of two"):
    sp.selective_scan_pallas(**x, block_d=3)


def test_default_tiling():
  assert sp.default_block_d(256, 16) == 128      # 128 x 16 state tile, two blocks per row
  assert sp.default_block_d(96, 16) == 32        # largest power-of-two divisor: no padding
  assert sp.default_block_d(3, 4) == 4           # tiny d_inner: one padded block
  assert sp.default_block_d(100, 16) == 128      # divisor 4 too small: pad to 128
  assert sp.default_block_d(512, 128) == 16      # block_d * d_state <= 2048
  assert sp.default_chunk(4096) == 64 and sp.default_chunk(1024) == 32
  assert sp.default_chunk(5) == 5 and sp.default_chunk(100) == 16


# ------------------------------------------------------------------------------------------------
# Lowering for CUDA without a GPU. The Pallas Triton lowering (jaxpr -> Triton MLIR, where the
# power-of-two and block-shape rules live) runs on the host; the Triton compiler (MLIR -> PTX)
# runs later inside XLA's CUDA backend and needs a CUDA jaxlib, so it is not exercised here.


def _triton_calls(lowered):
  """(name, backend_config) of every Triton custom call of a lowered module."""
  from jax._src.lib.mlir import ir
  found = []

  def walk(op):
    for region in op.regions:
      for block in region.blocks:
        for o in block.operations:
          if (o.name == "stablehlo.custom_call" and
              ir.StringAttr(o.attributes["call_target_name"]).value == TRITON_TARGET):
            cfg = ir.DictAttr(o.attributes["mhlo.backend_config"])
            found.append((ir.StringAttr(cfg["name"]).value, cfg))
          walk(o)

  walk(lowered.compiler_ir("stablehlo").operation)
  return found


def _verify_triton_ir(cfg) -> None:
  """Parses a call's serialized Triton module in a Triton-dialect context and runs the verifier."""
  from jax._src.lib.mlir import ir
  from jax._src.pallas.triton import lowering as triton_lowering
  with triton_lowering._new_ir_context():
    module = ir.Module.parse(ir.StringAttr(cfg["ir"]).value_bytes)
    assert module.operation.verify()
    assert "tt.func" in str(module.operation)


def _abstract(batch, length, d, n, per_row_a, dtype=jnp.float32):
  s = lambda *shape: jax.ShapeDtypeStruct(shape, dtype)
  return dict(u=s(batch, length, d), delta=s(batch, length, d),
              A=s(batch, d, n) if per_row_a else s(d, n), B=s(batch, length, n),
              C=s(batch, length, n), D=s(d), z=s(batch, length, d), delta_bias=s(d))


@pytest.mark.parametrize("case", [
    # LION's scan shapes (benchmarks/scan.py), every optional input, shared A
    dict(shape=(8, 1024, 256, 16), per_row_a=False, optional=True, reverse=False),
    # MambaBlock's call: per-row A, mask, softplus, no D / z / bias; reverse
    dict(shape=(16, 256, 128, 16), per_row_a=True, optional=False, reverse=True),
    # shapes that need padding (d_inner 100 -> 128, d_state 12 -> 16), bfloat16
    dict(shape=(2, 37, 100, 12), per_row_a=False, optional=True, reverse=False,
         dtype=jnp.bfloat16),
])
def test_lowers_for_cuda_without_a_gpu(case):
  batch, length, d, n = case["shape"]
  dtype = case.get("dtype", jnp.float32)
  x = _abstract(batch, length, d, n, case["per_row_a"], dtype)
  if not case["optional"]:
    for k in ("D", "z", "delta_bias"):
      x[k] = None
  names = tuple(k for k in NAMES if x[k] is not None)
  mask = jax.ShapeDtypeStruct((batch, length), jnp.bool_)

  def fwd(m, *args):
    return sp.selective_scan_pallas(**dict(x, **dict(zip(names, args))), delta_softplus=True,
                                    mask=m, reverse=case["reverse"], interpret=False)

  def grads(m, *args):
    return jax.grad(lambda *a: jnp.sum(fwd(m, *a).astype(jnp.float32)),
                    argnums=tuple(range(len(names))))(*args)

  args = [mask] + [x[k] for k in names]
  block_d = sp.default_block_d(d, n)
  n_blocks = -(-d // block_d)
  for fn, kernels in ((fwd, ["selective_scan_fwd"]),
                      (grads, ["selective_scan_fwd", "selective_scan_bwd"])):
    lowered = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",))
    calls = _triton_calls(lowered)
    assert sorted(name for name, _ in calls) == sorted(kernels)
    for _, cfg in calls:
      assert [cfg[k].value for k in ("grid_x", "grid_y", "grid_z")] == [batch, n_blocks, 1]
      assert cfg["num_warps"].value == 4
      _verify_triton_ir(cfg)


def test_cuda_export_serializes():
  """jax.export for CUDA (with the Triton custom call allowed explicitly: it has no stability
  guarantee) round-trips through serialize / deserialize."""
  x = _abstract(2, 64, 32, 16, per_row_a=False)
  f = partial(sp.selective_scan_pallas, delta_softplus=True, interpret=False)
  exported = jax.export.export(
      jax.jit(f), platforms=["cuda"],
      disabled_checks=[jax.export.DisabledSafetyCheck.custom_call(TRITON_TARGET)])(**x)
  again = jax.export.deserialize(exported.serialize())
  assert again.platforms == ("cuda",)
  assert again.out_avals[0].shape == (2, 64, 32)
  assert TRITON_TARGET in again.mlir_module()


def test_lowering_enforces_power_of_two_tiles(monkeypatch):
  """The check above has teeth: without the d_state padding, a (12,)-wide load is rejected by the
  Triton lowering's power-of-two rule."""
  monkeypatch.setattr(sp, "_next_pow2", lambda n: n)
  x = _abstract(2, 16, 32, 12, per_row_a=False)
  f = partial(sp.selective_scan_pallas, block_d=32, interpret=False)
  with pytest.raises(Exception, match="power of 2"):
    jax.jit(f).trace(**x).lower(lowering_platforms=("cuda",))
