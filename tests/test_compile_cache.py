"""The persistent-cache guard: executables with too many object files are neither written nor loaded."""

import os
import uuid

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax import compile_cache


def _multi_kernel_fn(tag: float, layers: int = 6, op=jnp.cos):
  """A function XLA:CPU compiles into several kernels (reductions split the fusions); with `op` =
  jnp.cos each kernel calls libm's cosf (a linked object file)."""
  def f(x):
    for i in range(layers):
      x = op(x * (tag + i)) - jnp.max(x, axis=i % 2, keepdims=True)
    return x
  return f


def _fresh_tag() -> float:
  """A constant no earlier run used: the function gets a new cache key, so it is compiled, not loaded
  (an executable loaded from the persistent cache re-serializes without its object files). One of the
  2**23 float32 values in [1, 2): the cache directory outlives a run, so a few thousand tags collide."""
  return 1.0 + (uuid.uuid4().int % 2**23) / 2**23


def _entries(cache_dir: str, module: str):
  return [f for f in os.listdir(cache_dir) if f.startswith(f"jit_{module}-") and f.endswith("-cache")]


def test_object_count_counts_elf_images():
  assert compile_cache.object_count(b"xx\x7fELFabc\x7fELF" + b"\x00" * 10) == 2
  assert compile_cache.object_count(b"no objects") == 0


def test_serialized_cpu_executable_objects_grow_with_kernels():
  tag = _fresh_tag()

  def objects(layers):
    compiled = jax.jit(_multi_kernel_fn(tag, layers)).lower(jnp.ones((8, 8))).compile()
    return compile_cache.object_count(compiled.runtime_executable().serialize())
  small, big = objects(6), objects(24)
  assert 2 <= small < big


def _serialized(fn, *args) -> bytes:
  return jax.jit(fn).lower(*args).compile().runtime_executable().serialize()


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="object files of XLA:CPU executables")
def test_linked_objects_are_the_kernels_that_call_outside_symbols():
  tag, x = _fresh_tag(), jnp.ones((8, 8))
  with_cos = _serialized(_multi_kernel_fn(tag, 12), x)
  arithmetic = _serialized(_multi_kernel_fn(tag, 12, op=lambda v: v * v + 1.0), x)
  n_cos, n_arith = compile_cache.object_count(with_cos), compile_cache.object_count(arithmetic)
  assert n_cos >= 12 and n_arith >= 12
  assert compile_cache.linked_object_count(with_cos) >= 12   # one cosf call per layer's kernel
  assert compile_cache.linked_object_count(arithmetic) <= 1
  assert compile_cache.linked_object_count(b"x\x7fELF\x00truncated") == 1   # unreadable: counted


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="object files of XLA:CPU executables")
def test_optimizer_update_links_few_objects():
  """The update of a 300-leaf model: the one-cycle schedule's cos is not copied into every leaf's
  kernel (each copy would be a linked object file, and ~1,000 of them crash the cached load)."""
  from mambakd_jax.train import optim
  params = {f"layer{i}": {"kernel": jnp.full((6, 4), float(i)), "bias": jnp.zeros((4,))} for i in range(150)}
  tx = optim.adam_onecycle(100, lr=0.003 * _fresh_tag())   # a new cache key: compiled, not loaded

  def update(g, st, p):
    u, st = tx.update(g, st, p)
    return jax.tree.map(jnp.add, p, u), st
  ser = _serialized(update, params, tx.init(params), params)
  assert compile_cache.object_count(ser) >= 150
  assert compile_cache.linked_object_count(ser) <= 5


class _FakeBackend:
  def __init__(self, platform):
    self.platform = platform
    self.loaded = []

  def deserialize_executable(self, serialized, devices, options):
    self.loaded.append(serialized)
    return "executable"


def test_guarded_read_treats_oversized_entry_as_miss():
  calls, gets = [], []
  store = {"small": b"\x7fELF" * 2, "big": b"\x7fELF" * 5}

  class FakeCache:
    def get(self, key):
      gets.append(key)
      return store.get(key)

  def read(key, *args):
    calls.append(key)
    return ("executable", 1)

  guarded = compile_cache._guarded_read(read, lambda backend: FakeCache(), lambda b: b, lambda b: (b, 1),
                                        max_linked=3)
  cpu = _FakeBackend("cpu")
  assert guarded("small", None, cpu, None) == ("executable", 1)
  assert guarded("big", None, cpu, None) == (None, None)
  assert guarded("absent", None, cpu, None) == (None, None)   # a miss, as jax's own read returns
  assert cpu.loaded == [store["small"]], "only the entry within the limit is loaded"
  assert gets == ["small", "big", "absent"], "each entry is read once"
  gpu = _FakeBackend("gpu")
  assert guarded("big", None, gpu, None) == ("executable", 1)   # other backends: jax's read, unguarded
  assert calls == ["big"] and not gpu.loaded


def test_guarded_write_skips_only_oversized_cpu_executables():
  written = []

  class FakeExecutable:
    def __init__(self, n):
      self.n = n

    def serialize(self):
      return b"\x7fELF" * self.n

  def write(key, module_name, executable, backend, compile_time):
    written.append(key)

  guarded = compile_cache._guarded_write(write, max_linked=3)
  guarded("small", "m", FakeExecutable(2), _FakeBackend("cpu"), 1)
  guarded("big", "m", FakeExecutable(5), _FakeBackend("cpu"), 1)
  guarded("big_gpu", "m", FakeExecutable(5), _FakeBackend("gpu"), 1)
  assert written == ["small", "big_gpu"]


def test_guard_is_installed_only_for_the_affected_jaxlib(monkeypatch):
  assert compile_cache.jaxlib_is_affected("0.10.2")
  assert compile_cache.jaxlib_is_affected("0.10.0.dev20260101")
  assert not compile_cache.jaxlib_is_affected("0.9.1")
  assert not compile_cache.jaxlib_is_affected("0.11.0")
  from jax._src import compilation_cache as cc
  before = cc.get_executable_and_time, cc.put_executable_and_time
  monkeypatch.setattr(compile_cache, "jaxlib_is_affected", lambda version=None: False)
  assert compile_cache.guard_oversized_entries() is False
  assert (cc.get_executable_and_time, cc.put_executable_and_time) == before


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="object-file counting is about XLA:CPU executables")
def test_oversized_executables_are_not_written_to_the_persistent_cache():
  cache_dir = jax.config.jax_compilation_cache_dir
  if not cache_dir:
    pytest.skip("persistent cache not enabled in this session")
  old_min = jax.config.jax_persistent_cache_min_compile_time_secs
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  tag = _fresh_tag()
  x = jnp.ones((8, 8))
  try:
    def make_kept():   # a new function object each call: same module, so the same cache key
      def kept(x):
        return _multi_kernel_fn(tag)(x)
      return kept

    def refused(x):
      return _multi_kernel_fn(tag + 0.5)(x)

    compile_cache.guard_oversized_entries(max_linked=10_000)
    want = np.asarray(jax.jit(make_kept())(x))
    assert _entries(cache_dir, "kept"), "a small executable is cached"
    compile_cache.guard_oversized_entries(max_linked=1)
    jax.jit(refused)(x).block_until_ready()
    assert not _entries(cache_dir, "refused"), "an executable over the limit is not cached"
    # an existing entry over the (now lower) limit is a miss: recompiled, same values, no crash
    real_load = compile_cache._load

    def loads_of_kept():
      reads = []
      compile_cache._load = lambda *args: reads.append(args) or real_load(*args)
      try:
        np.testing.assert_allclose(np.asarray(jax.jit(make_kept())(x)), want)
      finally:
        compile_cache._load = real_load
      return reads
    assert not loads_of_kept(), "the oversized entry was not handed to jax's loader"
    compile_cache.guard_oversized_entries(max_linked=10_000)
    assert len(loads_of_kept()) == 1, "within the limit the entry is loaded from the cache"
  finally:
    compile_cache.guard_oversized_entries()
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old_min)


def test_enabling_the_cache_installs_the_guard(tmp_path):
  from jax._src import compilation_cache as cc
  old = jax.config.jax_compilation_cache_dir
  try:
    assert compile_cache.enable_compilation_cache(str(tmp_path)) == str(tmp_path)
    assert hasattr(cc.get_executable_and_time, "_unguarded")
    assert hasattr(cc.put_executable_and_time, "_unguarded")
    assert not hasattr(cc.get_executable_and_time._unguarded, "_unguarded"), "wrapped once, not stacked"
  finally:
    jax.config.update("jax_compilation_cache_dir", old)


_SECOND_PROCESS = r"""
import sys
import jax, jax.numpy as jnp
from mambakd_jax.compile_cache import enable_compilation_cache
enable_compilation_cache(sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
hits = []
jax.monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name == "/jax/compilation_cache/cache_hits" else None)
from tests.test_backbone3d import random_voxels
from mambakd_jax.models.backbone3d import LIONLayer
v = random_voxels(3, n_per_sample=(40, 25), capacity=96, channels=8)
layer = LIONLayer(8, (8, 8, 4), 16, shift=True, d_state=4, drop_path=0.0)
params = layer.init(jax.random.PRNGKey(0), v, False)["params"]
grad = jax.jit(jax.grad(lambda p: jnp.sum(jnp.sin(layer.apply({"params": p}, v, True).features))))
hits.clear()  # count only the gradient's own compile
g = grad(params)
print("HITS", len(hits), float(sum(jnp.sum(x) for x in jax.tree.leaves(g))))
"""


def test_second_process_loads_the_train_gradient_from_the_cache(tmp_path):
  """A LIONLayer gradient (stacked directions, fused-scan custom VJP) compiled by one process is
  loaded, not recompiled, by the next, and gives the same values."""
  import subprocess
  import sys
  root = os.path.join(os.path.dirname(__file__), "..")
  env = dict(os.environ, PYTHONPATH=root)
  env.pop("MAMBAKD_XLA_CACHE", None)
  out = []
  for _ in range(2):
    p = subprocess.run([sys.executable, "-c", _SECOND_PROCESS, str(tmp_path / "xla")], cwd=root, env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    out.append([l for l in p.stdout.splitlines() if l.startswith("HITS")][0].split())
  assert int(out[0][1]) == 0 and int(out[1][1]) >= 1, out
  assert out[0][2] == out[1][2]
