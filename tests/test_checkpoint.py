"""Checkpointer: round trip, keep-K, and newest-to-oldest fallback on corrupted checkpoints."""

import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.train.checkpoint import Checkpointer
from mambakd_jax.train.optim import adam_onecycle
from mambakd_jax.train.state import TrainState

# orbax's failed restores leave asyncio 'Event loop is closed' noise behind (harmless: asyncio cleanup after the exception).
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


def _state(seed=0):
  rng = np.random.default_rng(seed)
  params = {"dense": {"kernel": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32),
                      "bias": jnp.zeros(4)}}
  return TrainState.create(params, adam_onecycle(20), jax.random.PRNGKey(seed),
                           batch_stats={"bn": {"mean": jnp.zeros(4)}})


def _advance(s):
  g = jax.tree.map(lambda x: jnp.full_like(x, 0.3), s.params)
  rng, _ = jax.random.split(s.rng)
  return s.apply_gradients_if_finite(g, jnp.float32(1.0), s.batch_stats, rng)


def _save_run(directory, n=6, every=2, keep=3):
  s = _state()
  states = {}
  with Checkpointer(directory, every_steps=every, keep=keep) as ck:
    for i in range(n):
      s = _advance(s)
      step = int(s.step)
      ck.maybe_save(step, s, {"epoch": 0, "data_iter": {"pos": step}}, force=(step == n))
      states[step] = s
  return states


def _assert_tree_equal(a, b):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_roundtrip_and_keep(tmp_path):
  states = _save_run(tmp_path / "ck", n=7, every=2, keep=3)
  ck = Checkpointer(tmp_path / "ck", every_steps=2, keep=3)
  assert ck.all_steps() == [4, 6, 7]                       # every 2 + forced final, last 3 kept
  step, st, meta = ck.restore(_state(seed=5))
  assert step == 7 and meta["data_iter"] == {"pos": 7} and meta["step"] == 7
  assert isinstance(st, TrainState)
  _assert_tree_equal(st, states[7])                        # params, opt state, step, rng, counters
  ck.close()


def test_no_checkpoint_returns_none(tmp_path):
  with Checkpointer(tmp_path / "empty") as ck:
    assert ck.restore(_state()) is None


@pytest.mark.parametrize("damage", ["manifest", "truncate", "meta"])
def test_corrupt_latest_falls_back(tmp_path, damage):
  states = _save_run(tmp_path / "ck", n=6, every=2, keep=3)
  newest = tmp_path / "ck" / "6"
  if damage == "manifest":
    os.remove(newest / "state" / "manifest.ocdbt")
  elif damage == "truncate":
    for root, _, files in os.walk(newest / "state" / "d"):
      for f in files:
        p = os.path.join(root, f)
        size = os.path.getsize(p)
        with open(p, "r+b") as fh:
          fh.truncate(size // 2)
  else:
    shutil.rmtree(newest / "meta")
  ck = Checkpointer(tmp_path / "ck", every_steps=2, keep=3)
  with pytest.warns(RuntimeWarning, match="falling back"):
    step, st, _ = ck.restore(_state())
  assert step == 4
  _assert_tree_equal(st.params, states[4].params)
  ck.close()


def test_all_corrupt_raises(tmp_path):
  _save_run(tmp_path / "ck", n=4, every=2, keep=3)
  for s in ("2", "4"):
    shutil.rmtree(tmp_path / "ck" / s / "meta")
  ck = Checkpointer(tmp_path / "ck")
  with pytest.warns(RuntimeWarning), pytest.raises(RuntimeError, match="no checkpoint"):
    ck.restore(_state())
  ck.close()


def test_nonfinite_update_is_skipped():
  s = _state()
  g = jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), s.params)
  s2 = s.apply_gradients_if_finite(g, jnp.float32(1.0), s.batch_stats, s.rng)
  _assert_tree_equal(s2.params, s.params)
  _assert_tree_equal(s2.opt_state, s.opt_state)
  assert int(s2.step) == 1 and int(s2.nonfinite_in_row) == 1 and int(s2.nonfinite_total) == 1
  s3 = s2.apply_gradients_if_finite(jax.tree.map(jnp.zeros_like, s.params), jnp.float32(jnp.inf),
                                    s.batch_stats, s.rng)
  assert int(s3.nonfinite_in_row) == 2
  s4 = _advance(s3)
  assert int(s4.nonfinite_in_row) == 0 and int(s4.nonfinite_total) == 2


def test_bad_arguments(tmp_path):
  with pytest.raises(ValueError, match="every_steps"):
    Checkpointer(tmp_path / "x", every_steps=0)
