"""The training executables' XLA compiler options (mambakd_jax/xla_flags.py)."""

import uuid

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax import compile_cache, xla_flags


def test_train_compiler_options_per_platform_and_opt_out(monkeypatch):
  monkeypatch.delenv(xla_flags.OPT_OUT, raising=False)
  assert xla_flags.train_compiler_options("cpu") == {"xla_cpu_use_fusion_emitters": False}
  assert xla_flags.train_compiler_options("gpu") is None
  assert xla_flags.train_compiler_options("tpu") is None
  assert xla_flags.train_compiler_options("cpu", loaded=True) is None
  monkeypatch.setenv(xla_flags.OPT_OUT, "0")
  assert xla_flags.train_compiler_options("cpu") is None
  monkeypatch.setenv(xla_flags.OPT_OUT, "1")
  assert xla_flags.train_compiler_options("cpu", loaded=True) == {"xla_cpu_use_fusion_emitters": False}
  assert xla_flags.train_compiler_options("gpu", loaded=True) is None
  monkeypatch.setenv(xla_flags.OPT_OUT, "yes")
  with pytest.raises(ValueError, match="MAMBAKD_XLA_CPU_FLAGS"):
    xla_flags.train_compiler_options("cpu")


# A constant of this run: the functions get new persistent-cache keys, so they are compiled, not loaded.
_TAG = 1.0 + (uuid.uuid4().int % 2**23) / 2**23


def _many_kernels(x):
  for i in range(48):   # reductions split the fusions: ~48 kernels
    x = jnp.cos(x * (_TAG + i)) - jnp.max(x, axis=i % 2, keepdims=True)
  return x


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU emitters")
def test_options_reach_the_compiler(monkeypatch):
  """With the options XLA:CPU's LLVM IR emitter builds the kernels in one module it splits into at most
  32 object files; the MLIR fusion emitters give each kernel its own. Same values either way."""
  monkeypatch.delenv(xla_flags.OPT_OUT, raising=False)
  x = jnp.linspace(-1.0, 1.0, 64 * 64, dtype=jnp.float32).reshape(64, 64)
  opts = xla_flags.train_compiler_options()
  default = jax.jit(_many_kernels).lower(x).compile()
  legacy = jax.jit(_many_kernels, compiler_options=opts).lower(x).compile()
  n_default = compile_cache.object_count(default.runtime_executable().serialize())
  n_legacy = compile_cache.object_count(legacy.runtime_executable().serialize())
  if n_default == 0 or n_legacy == 0:
    pytest.skip("an executable came from the persistent cache (re-serialized without object files)")
  assert n_default >= 48 and n_legacy <= 32
  np.testing.assert_allclose(np.asarray(legacy(x)), np.asarray(default(x)), rtol=1e-6, atol=1e-6)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU emitters")
def test_data_parallel_jit_compiles_with_the_training_options(monkeypatch):
  """The training steps' jit (`sharding.jit_data_parallel`) builds at most 32 object files for the
  48-kernel function, as the LLVM IR emitter does."""
  from mambakd_jax.train import sharding
  monkeypatch.delenv(xla_flags.OPT_OUT, raising=False)
  x = jnp.linspace(-2.0, 2.0, 64 * 64, dtype=jnp.float32).reshape(64, 64)
  step = sharding.jit_data_parallel(lambda s, b: _many_kernels(b["x"]) + s, sharding.make_mesh())
  compiled = step.lower(jnp.float32(0.5), {"x": x}).compile()
  n = compile_cache.object_count(compiled.runtime_executable().serialize())
  if n == 0:
    pytest.skip("the executable came from the persistent cache (re-serialized without object files)")
  assert n <= 32
  np.testing.assert_allclose(np.asarray(compiled(jnp.float32(0.5), {"x": x})),
                             np.asarray(jax.jit(_many_kernels)(x)) + 0.5, rtol=1e-6, atol=1e-6)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU emitters")
def test_a_loaded_step_keeps_xla_defaults(monkeypatch):
  """`loaded=True` (a step another process compiles for this one to load) gets XLA's default emitters:
  one object file per kernel of the 48-kernel function."""
  from mambakd_jax.train import sharding
  monkeypatch.delenv(xla_flags.OPT_OUT, raising=False)
  x = jnp.linspace(-3.0, 3.0, 64 * 64, dtype=jnp.float32).reshape(64, 64)
  step = sharding.jit_data_parallel(lambda s, b: _many_kernels(b["x"]) * s, sharding.make_mesh(), loaded=True)
  compiled = step.lower(jnp.float32(0.25), {"x": x}).compile()
  n = compile_cache.object_count(compiled.runtime_executable().serialize())
  if n == 0:
    pytest.skip("the executable came from the persistent cache (re-serialized without object files)")
  assert n >= 48


def test_child_compiles_only_in_process_mode_with_a_cache():
  """The run's stages are marked loaded exactly when `run` hands the compiles to a child process."""
  from mambakd_jax import pipeline
  from mambakd_jax.config import make_config
  c = make_config("tiny", name="student_h")
  can = bool(jax.config.jax_compilation_cache_dir) and jax.default_backend() == "cpu" and jax.process_count() == 1
  for mode in ("process", "threads", "off"):
    c.run.precompile = mode
    assert pipeline.child_compiles(c) == (mode == "process" and can)
