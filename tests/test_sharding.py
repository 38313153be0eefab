"""Data-parallel step on 4 forced CPU devices equals the 1-device step (both run in subprocesses)."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

WORKER = textwrap.dedent("""
    import sys
    import jax, numpy as np
    from test_distill_step import make_batch, standin_fns
    from mambakd_jax.config import make_config
    from mambakd_jax.train import loop, sharding
    assert jax.device_count() == int(sys.argv[2]), jax.devices()
    cfg = make_config("tiny")
    fns = standin_fns(8)
    batches = [make_batch(10 + i, b=4) for i in range(3)]
    variables = jax.jit(fns.init)(jax.random.PRNGKey(0), batches[0])
    state = loop.create_state(cfg.train, variables, 10, jax.random.PRNGKey(1))
    mesh = sharding.make_mesh(("data",))
    step = sharding.jit_data_parallel(loop.make_train_step(fns), mesh)
    state = sharding.replicate(state, mesh)
    for b in batches:
      batch = sharding.shard_batch(b, mesh)
      assert len(batch["voxel_coords"].sharding.device_set) == jax.device_count()
      state, metrics = step(state, batch)
    leaves = jax.tree_util.tree_leaves_with_path({"p": state.params, "bs": state.batch_stats})
    np.savez(sys.argv[1], loss=np.asarray(metrics["loss"]),
             **{jax.tree_util.keystr(k): np.asarray(v) for k, v in leaves})
    try:
      sharding.shard_batch(make_batch(0, b=3), mesh)
      print("NO_ERROR")
    except ValueError as e:
      print("DIVISIBLE_ERROR" if jax.device_count() > 1 else "NO_ERROR")
""")


def _run(tmp_path, ndev):
  env = dict(os.environ)
  env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={ndev}"
  env["JAX_PLATFORMS"] = "cpu"
  env["PYTHONPATH"] = os.pathsep.join([ROOT, os.path.join(ROOT, "tests"), env.get("PYTHONPATH", "")])
  script = tmp_path / "worker.py"
  script.write_text(WORKER)
  out = tmp_path / f"out{ndev}.npz"
  r = subprocess.run([sys.executable, str(script), str(out), str(ndev)], env=env, capture_output=True,
                     text=True, timeout=240)
  assert r.returncode == 0, r.stderr[-3000:]
  return dict(np.load(out)), r.stdout


def test_four_devices_match_one(tmp_path):
  one, out1 = _run(tmp_path, 1)
  four, out4 = _run(tmp_path, 4)
  assert "DIVISIBLE_ERROR" in out4
  assert one.keys() == four.keys()
  for k in one:
    np.testing.assert_allclose(four[k], one[k], rtol=2e-5, atol=2e-6, err_msg=k)


def test_bad_mesh_axes():
  from mambakd_jax.train import sharding
  with pytest.raises(ValueError, match="1-D"):
    sharding.make_mesh(("data", "model"))
