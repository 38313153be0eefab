"""config.train.compute_dtype="bfloat16": bf16 activations, float32 params / optimiser state.

Tolerance: bf16 keeps 8 significant bits (relative rounding 2**-8 = 0.4%); through a few layers and a
mean over the batch the loss moves by well under 3%, so the losses of the bf16 forward must match
the float32 ones within rtol 3e-2 (the stand-in training: at every one of 5 steps; the tiny
detector: the loss of one batch).
"""

import jax
import numpy as np
import pytest

from mambakd_jax.train import loop
from mambakd_jax.train.step import make_step

RTOL = 3e-2


def _dtypes(tree):
  return {str(x.dtype) for x in jax.tree.leaves(tree) if hasattr(x, "dtype")}


def test_bf16_training_matches_fp32_and_keeps_fp32_state():
  from test_distill_step import make_batch, standin_fns
  from mambakd_jax.config import make_config
  cfg = make_config("tiny")
  cfg.train.lr = 0.01
  fns = standin_fns(8)
  bf = loop.mixed_precision(fns, "bfloat16")
  assert loop.mixed_precision(fns, "float32") is fns
  batches = [make_batch(40 + i, b=2) for i in range(5)]
  variables = jax.jit(fns.init)(jax.random.PRNGKey(0), batches[0])
  # The forward really computes in bf16 (the jaxpr holds bf16 matmuls), outputs come back as float32.
  jaxpr = str(jax.make_jaxpr(lambda v, b: bf.apply(v, b, True, jax.random.PRNGKey(1)))(variables, batches[0]))
  assert "bf16" in jaxpr
  out, _ = jax.jit(lambda v, b: bf.apply(v, b, False, None))(variables, batches[0])
  assert _dtypes(out) <= {"float32", "int32", "bool"}
  losses = {}
  for name, f in (("fp32", fns), ("bf16", bf)):
    state = loop.create_state(cfg.train, variables, 10, jax.random.PRNGKey(1))
    step = jax.jit(make_step(f))
    ls = []
    for b in batches:
      state, m = step(state, b)
      ls.append(float(m["loss"]))
    assert _dtypes(state.params) == {"float32"} and "bfloat16" not in _dtypes(state.opt_state)
    assert _dtypes(state.batch_stats) == {"float32"}
    losses[name] = np.asarray(ls)
  assert np.all(np.isfinite(losses["bf16"]))
  np.testing.assert_allclose(losses["bf16"], losses["fp32"], rtol=RTOL)
  assert not np.array_equal(losses["bf16"], losses["fp32"])   # it did run in another precision


def test_unknown_compute_dtype():
  from test_distill_step import standin_fns
  with pytest.raises(ValueError, match="compute_dtype"):
    loop.mixed_precision(standin_fns(8), "float16")


@pytest.mark.slow
def test_tiny_detector_bf16_loss_matches_fp32(tiny_config, tmp_path):
  from mambakd_jax.data.pipeline import make_dataset
  ds = make_dataset(tiny_config, "train", False, str(tmp_path), progress=False)
  batch = ds.get_batch([0, 1], 0)
  fns = loop.detector_fns(tiny_config)
  variables = jax.jit(fns.init)(jax.random.PRNGKey(0), batch)
  cfg = tiny_config.copy_and_resolve_references()
  with cfg.unlocked():
    cfg.train.compute_dtype = "bfloat16"
  bf = loop.detector_fns(cfg)

  def loss(f):
    return jax.jit(lambda v, b: f.loss(f.apply(v, b, False, None)[0], b)[0])(variables, batch)
  l32, l16 = float(loss(fns)), float(loss(bf))
  assert np.isfinite(l16)
  np.testing.assert_allclose(l16, l32, rtol=RTOL)
