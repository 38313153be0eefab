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
    from mambakd_jax.train.step import make_step
    assert jax.device_count() == int(sys.argv[2]), jax.devices()
    cfg = make_config("tiny")
    fns = standin_fns(8)
    batches = [make_batch(10 + i, b=4) for i in range(3)]
    variables = jax.jit(fns.init)(jax.random.PRNGKey(0), batches[0])
    state = loop.create_state(cfg.train, variables, 10, jax.random.PRNGKey(1))
    mesh = sharding.make_mesh(("data",))
    step = sharding.jit_data_parallel(make_step(fns), mesh)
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


def test_process_rows_and_agree_in_one_process():
  from mambakd_jax.train import sharding
  mesh = sharding.make_mesh(("data",))
  assert sharding.process_rows(mesh, 4) == (0, 4)
  assert sharding.agree_max(3) == 3


def test_shares_cut_to_the_agreed_rung_rebuild_the_global_batch(tmp_path):
  """Per-process shares of the real data pipeline with capacity buckets (processes simulated by
  `rows`): each share cut to the largest rung any share needs, stacked in row order, equals the
  one-process batch (`StepSampler.batch`) key for key, at every step."""
  from mambakd_jax.config import make_config
  from mambakd_jax.data.pipeline import make_dataset
  from mambakd_jax.train.loop import StepSampler
  cfg = make_config("tiny")
  cfg.data.capacity_buckets = [0.25, 0.5, 0.75, 1.0]
  cfg.data.max_voxels = 2048    # rungs 512 ... 2,048: tiny samples (~900-1,500 voxels) need different ones
  cfg.data.max_points = 40000   # below it the clouds are not subsampled, so the point rung varies too
  ds = make_dataset(cfg, "train", True, workdir=str(tmp_path), progress=False)
  assert ds._ladders is not None
  sampler = StepSampler(ds, 2, seed=3)
  mixed = False
  for step in range(4):
    _, full = sampler.batch(step)
    parts = []
    for rows in ((0, 1), (1, 2)):
      sampler.rows = rows
      parts.append(sampler.share(step)[1])
    sampler.rows = (0, 2)
    rungs = [p.rung for p in parts]
    mixed |= len(set(rungs)) > 1
    batches = [sampler.finish(p, lambda r: max(rungs)) for p in parts]
    assert set(full) == set(batches[0])
    for k in full:
      np.testing.assert_array_equal(np.concatenate([b[k] for b in batches]), full[k], err_msg=f"{step} {k}")
  assert mixed   # some step had shares that alone would have been cut to different rungs
  sampler.close()
