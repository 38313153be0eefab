"""train/precompile.py: background compiles are reused by the call, never repeated, and never change results."""

import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.train import precompile

_EVENT = "/jax/core/compile/backend_compile_duration"


@pytest.fixture
def compiles():
  """The number of XLA backend compiles since the fixture started, per thread name."""
  counts = {}
  lock = threading.Lock()

  def listener(event, duration, **kwargs):
    if event == _EVENT:
      with lock:
        name = threading.current_thread().name
        counts[name] = counts.get(name, 0) + 1

  jax.monitoring.register_event_duration_secs_listener(listener)
  yield counts
  jax.monitoring.unregister_event_duration_listener(listener)


def _fn(scale):
  def f(p, x):
    return {"y": jnp.tanh(x @ p["w"]) * scale, "n": jnp.sum(x * x)}
  return jax.jit(f)


def _args(n=8):
  rng = np.random.default_rng(0)
  return {"w": rng.normal(size=(n, n)).astype(np.float32)}, rng.normal(size=(3, n)).astype(np.float32)


def test_prepared_call_reuses_the_background_compile(compiles):
  p, x = _args()
  fn = precompile.Prepared(_fn(1.5), "f")
  pre = precompile.Precompiler()
  fut = pre.prepare(fn, p, lambda: jax.ShapeDtypeStruct(x.shape, x.dtype))   # a lazy argument too
  fut.result()
  assert sum(compiles.values()) == 1
  assert not any(k == threading.current_thread().name for k in compiles)   # compiled on the worker
  out = fn(p, x)
  assert sum(compiles.values()) == 1   # the call found the executable: no second compile
  np.testing.assert_allclose(np.asarray(out["y"]), np.tanh(x @ p["w"]) * 1.5, rtol=1e-5, atol=1e-6)
  assert pre.seconds["f"] > 0
  pre.close()


def test_call_waits_for_the_pending_compile_instead_of_compiling_twice(compiles):
  p, x = _args(16)
  fn = precompile.Prepared(_fn(2.0), "g")
  pre = precompile.Precompiler()
  pre.prepare(fn, p, x)
  fn(p, x)   # may run while the worker still compiles
  fn(p, x)
  assert sum(compiles.values()) == 1
  pre.close()


def test_disabled_or_failing_precompile_leaves_the_call_as_plain_jit(compiles):
  p, x = _args()
  fn = precompile.Prepared(_fn(3.0), "h")
  off = precompile.Precompiler(enabled=False)
  assert off.prepare(fn, p, x) is None
  np.testing.assert_allclose(np.asarray(fn(p, x)["y"]), np.tanh(x @ p["w"]) * 3.0, rtol=1e-5, atol=1e-6)
  assert sum(compiles.values()) == 1
  # A background compile that fails (shapes the function cannot take) is ignored by the call.
  fn2 = precompile.Prepared(_fn(4.0), "bad")
  pre = precompile.Precompiler()
  fut = pre.prepare(fn2, p, np.zeros((3, 5), np.float32))
  with pytest.raises(TypeError):
    fut.result()
  np.testing.assert_allclose(np.asarray(fn2(p, x)["y"]), np.tanh(x @ p["w"]) * 4.0, rtol=1e-5, atol=1e-6)
  pre.close()


def test_abstract_keeps_dtypes_weak_types_and_sets_sharding():
  sh = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  tree = {"a": np.zeros((2, 3), np.int32), "b": jnp.asarray(1.0), "c": jax.ShapeDtypeStruct((4,), jnp.bfloat16)}
  out = precompile.abstract(tree, sh)
  assert out["a"].shape == (2, 3) and out["a"].dtype == np.int32 and out["a"].sharding == sh
  assert out["b"].weak_type and out["b"].shape == ()
  assert out["c"].dtype == jnp.bfloat16 and out["c"].sharding == sh


def test_close_drops_queued_compiles_and_their_calls_compile_themselves(compiles):
  p, x = _args(32)
  pre = precompile.Precompiler()
  fns = [precompile.Prepared(_fn(float(k)), f"q{k}") for k in range(4)]
  for fn in fns:
    pre.prepare(fn, p, lambda: jax.ShapeDtypeStruct(x.shape, x.dtype))
  pre.close()   # at most the first job has started
  for k, fn in enumerate(fns):   # none of the calls hangs; each returns the right value
    np.testing.assert_allclose(np.asarray(fn(p, x)["y"]), np.tanh(x @ p["w"]) * k, rtol=1e-5, atol=1e-5)
  assert sum(compiles.values()) <= 5


def test_two_workers_and_wait(compiles):
  p, x = _args(24)
  pre = precompile.Precompiler(workers=2)
  fns = [precompile.Prepared(_fn(float(k + 1)), f"w{k}") for k in range(3)]
  for fn in fns:
    pre.prepare(fn, p, x)
  pre.wait()
  assert sum(compiles.values()) == 3 and set(pre.seconds) == {"w0", "w1", "w2"}
  for k, fn in enumerate(fns):
    np.testing.assert_allclose(np.asarray(fn(p, x)["y"]), np.tanh(x @ p["w"]) * (k + 1), rtol=1e-5, atol=1e-5)
  assert sum(compiles.values()) == 3
  pre.close()
  precompile.Precompiler(enabled=False).wait()   # nothing queued: returns at once


def test_precompile_mode_of_the_config():
  """config.run.precompile: the modes by name, the older booleans, and one clear error otherwise."""
  import ml_collections
  from mambakd_jax import pipeline
  from mambakd_jax.config import make_config
  assert pipeline.precompile_mode(make_config("tiny", name="student_h")) == "process"   # the default
  for value, mode in ((True, "threads"), (False, "off"), ("off", "off"), ("threads", "threads"),
                      ("process", "process")):
    assert pipeline.precompile_mode(ml_collections.ConfigDict({"run": {"precompile": value}})) == mode
  with pytest.raises(ValueError, match="config.run.precompile"):
    pipeline.precompile_mode(ml_collections.ConfigDict({"run": {"precompile": "gpu"}}))


def test_compile_in_child_falls_back_when_the_child_fails(tmp_path, monkeypatch):
  """A child that fails leaves the run to compile in its own process: False and a warning."""
  import subprocess
  from mambakd_jax import pipeline
  from mambakd_jax.config import make_config
  if not jax.config.jax_compilation_cache_dir:
    pytest.skip("needs the persistent compilation cache (tests/conftest.py switches it on)")
  calls = []
  monkeypatch.setattr(subprocess, "run", lambda cmd, **kw: calls.append(cmd) or subprocess.CompletedProcess(cmd, 3))
  with pytest.warns(UserWarning, match="status 3"):
    assert pipeline.compile_in_child(make_config("tiny", name="student_h"), str(tmp_path)) is False
  assert len(calls) == 1 and "child_compile" in calls[0][2]
  assert (tmp_path / pipeline.CHILD_CONFIG).is_file()
