"""train/step.py `make_split_step`: forward+loss and backward+update as two executables give the step of
`make_step`, and the pipeline's precompiled update is the one its calls run."""

import threading

import jax
import numpy as np
import pytest

from test_distill_step import make_batch, standin_fns
from mambakd_jax.config import make_config
from mambakd_jax.train import loop, precompile
from mambakd_jax.train.step import make_split_step, make_step

_EVENT = "/jax/core/compile/backend_compile_duration"


@pytest.fixture
def compiles():
  counts = []
  lock = threading.Lock()

  def listener(event, duration, **kwargs):
    if event == _EVENT:
      with lock:
        counts.append(threading.current_thread().name)

  jax.monitoring.register_event_duration_secs_listener(listener)
  yield counts
  jax.monitoring.unregister_event_duration_listener(listener)


def _state(fns):
  cfg = make_config("tiny")
  variables = jax.jit(fns.init)(jax.random.PRNGKey(0), make_batch(0, b=2))
  return loop.create_state(cfg.train, variables, 10, jax.random.PRNGKey(1))


def _assert_same(a, b, rtol=2e-5, atol=1e-6):
  la, ta = jax.tree.flatten(a)
  lb, tb = jax.tree.flatten(b)
  assert ta == tb
  for x, y in zip(la, lb):
    np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=rtol, atol=atol)


def test_split_step_equals_the_one_executable_step():
  fns = standin_fns(8)
  lr_fn = lambda s: 0.01
  one = jax.jit(make_step(fns, lr_fn))
  split = make_split_step(fns, lr_fn)
  fwd, upd = jax.jit(split.forward), jax.jit(split.update)
  s1 = s2 = _state(fns)
  for i in range(3):   # three steps: the optimizer state, batch stats and rng carry over the same way
    batch = make_batch(10 + i, b=2)
    s1, m1 = one(s1, batch)
    s2, m2 = upd(s2, fwd(s2, batch))
    assert set(m1) == set(m2)
    _assert_same(m1, m2)
  _assert_same(s1, s2)
  assert int(s2.step) == 3
  # The parameters moved: a step that did nothing would also be "equal".
  p0 = _state(fns).params
  assert any(not np.allclose(np.asarray(a), np.asarray(b)) for a, b in
             zip(jax.tree.leaves(p0), jax.tree.leaves(s2.params)))


def test_precompiled_update_matches_the_residuals_of_the_compiled_forward(compiles):
  """The update compiled ahead for the residual structure of the compiled forward (its out_info) is
  the executable the step's calls run: they compile nothing more."""
  fns = standin_fns(8)
  split = make_split_step(fns)
  fwd = precompile.Prepared(jax.jit(split.forward), "forward")
  upd = precompile.Prepared(jax.jit(split.update), "update")
  state, batch = _state(fns), make_batch(3, b=2)
  pre = precompile.Precompiler()
  f = pre.prepare(fwd, state, batch)
  pre.prepare(upd, state, lambda: f.result().out_info)
  pre.wait()
  before = len(compiles)
  assert before >= 2
  new, metrics = upd(state, fwd(state, batch))
  new, metrics = upd(new, fwd(new, batch))
  assert len(compiles) == before
  ref, ref_m = jax.jit(make_step(fns))(state, batch)
  ref, ref_m = jax.jit(make_step(fns))(ref, batch)
  _assert_same(ref.params, new.params)
  pre.close()
