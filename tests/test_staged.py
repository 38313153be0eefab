"""deploy/staged.py: the staged forward against the single-jit forward of the same variables, and the
row ladder against its definition."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.bench.complexity import make_point_batch
from mambakd_jax.config import make_config
from mambakd_jax.deploy.staged import StagedForward, row_rung
from mambakd_jax.models.detector import build_detector, init_detector


@pytest.mark.parametrize("growth", [1.125, 1.5])
def test_row_rung_is_the_smallest_ladder_rung(growth):
  ladder = sorted({256 * math.ceil(growth ** k) for k in range(200)})
  for n in list(range(1, 3000, 7)) + [7783, 11140, 14219, 60000, 123457]:
    want = min(r for r in ladder if r >= n)
    assert row_rung(n, growth) == want
  with pytest.raises(ValueError):
    row_rung(10, 1.0)


def _cloud(config, seed):
  rng = np.random.default_rng(seed)
  r = config.data.point_cloud_range
  n = 500
  pts = np.stack([rng.uniform(r[0], r[3], n), rng.uniform(r[1], r[4], n), rng.uniform(r[2], r[5], n),
                  rng.uniform(0, 1, n), np.zeros(n)], 1).astype(np.float32)
  blob = rng.normal(size=(400, 5)).astype(np.float32) * [1.0, 1.0, 0.3, 0.0, 0.0]
  return np.concatenate([pts, blob + [2.0, -1.0, -1.0, 0.5, 0.0]])


def test_staged_forward_matches_single_jit(growth=1.125):
  """Same head outputs as `Detector.apply` (float tolerance), every stage on a rung of its own real
  voxels (no more rows than the single-jit capacities), and no voxel dropped."""
  c = make_config("tiny")
  batch = make_point_batch([_cloud(c, 0)], c)
  jb = {k: jnp.asarray(v) for k, v in batch.items()}
  variables = init_detector(c, jax.random.PRNGKey(0), batch)
  # Random BatchNorm statistics so that inference is a non-trivial affine map.
  rng = np.random.default_rng(1)
  variables["batch_stats"] = jax.tree.map(
      lambda a: np.abs(a + 0.2 * rng.normal(size=a.shape)).astype(np.float32), variables["batch_stats"])
  out = jax.jit(lambda v, b: build_detector(c).apply(v, b, train=False))(variables, jb)
  head, stats = StagedForward(c, growth)(variables, jb)
  assert stats["dropped_voxels"] == 0 and int(out.stats["dropped_voxels"]) == 0
  single = [x.capacity for x in out.block_voxels] + [out.voxels.capacity]
  real = [int(x.num_valid()) for x in out.block_voxels] + [int(out.voxels.num_valid())]
  assert stats["stage_voxels"] == real
  assert all(r <= s for r, s in zip(stats["stage_rows"][1:], single[1:]))
  assert all(v <= r for v, r in zip(real, stats["stage_rows"]))
  assert stats["stage_rows"][0] == single[0]
  for a, b in zip(jax.tree.leaves(head), jax.tree.leaves(out.head)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4 * (1 + float(jnp.max(jnp.abs(b)))))


def test_measure_complexity_times_the_staged_forward():
  from mambakd_jax.bench.complexity import measure_complexity
  c = make_config("tiny")
  r = measure_complexity(c, _cloud(c, 2), runs=1, warmup=0)
  assert r["latency_forward"] == "staged" and r["latency_ms"] > 0
  assert len(r["stage_rows"]) == int(c.model.backbone3d.num_blocks) + 1
  assert r["stage_voxels"][0] == r["num_voxels"]
  assert all(v <= rows for v, rows in zip(r["stage_voxels"], r["stage_rows"]))


def test_activation_count_does_not_depend_on_the_occupied_bev_convs():
  from mambakd_jax.bench.complexity import count_activations
  counts = []
  for occupied in (True, False):
    c = make_config("tiny")
    c.model.bev.occupied_first = occupied
    batch = {k: jnp.asarray(v) for k, v in make_point_batch([_cloud(c, 3)], c).items()}
    variables = init_detector(c, jax.random.PRNGKey(0), batch)
    counts.append(int(jax.jit(lambda v, b: count_activations(build_detector(c), v, b))(variables, batch)))
  assert counts[0] == counts[1] > 0


def test_a_stage_that_drops_reruns_on_a_larger_rung():
  """With LION's internal merge levels at 0.4 of a block's rows and the tightest ladder, block 1's
  first rungs run out of merge slots: it re-runs on larger rungs until none is lost, and the result
  is the single-jit forward's (which has room: its block 1 gets 2,048 rows)."""
  c = make_config("tiny")
  c.model.backbone3d.coarse_capacity = 0.4
  batch = {k: jnp.asarray(v) for k, v in make_point_batch([_cloud(c, 0)], c).items()}
  variables = init_detector(c, jax.random.PRNGKey(0), batch)
  out = jax.jit(lambda v, b: build_detector(c).apply(v, b, train=False))(variables, batch)
  staged = StagedForward(c, 1.01)
  head, stats = staged(variables, batch)
  assert int(out.stats["dropped_voxels"]) == 0 and stats["dropped_voxels"] == 0
  tried = sorted(rows for i, rows in staged._blocks if i == 1)
  assert len(tried) >= 2
  assert stats["stage_rows"][1] > row_rung(stats["stage_voxels"][1], 1.01)
  for a, b in zip(jax.tree.leaves(head), jax.tree.leaves(out.head)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4 * (1 + float(jnp.max(jnp.abs(b)))))


def test_compiler_options_reach_each_executable_kind():
  """Options of a kind go to that kind's jit (XLA rejects an unknown option there, and only there);
  an unknown kind is refused before anything is compiled."""
  c = make_config("tiny")
  with pytest.raises(ValueError, match="unknown executable kinds"):
    StagedForward(c, compiler_options={"blocks": {}})
  batch = {k: jnp.asarray(v) for k, v in make_point_batch([_cloud(c, 4)], c).items()}
  variables = init_detector(c, jax.random.PRNGKey(0), batch)
  bad = {"xla_no_such_option_mambakd": True}
  with pytest.raises(Exception, match="xla_no_such_option_mambakd"):
    StagedForward(c, compiler_options={"vfe": bad})._vfe(variables, batch)
  ok = StagedForward(c, compiler_options={"tail": bad})
  jax.block_until_ready(ok._vfe(variables, batch))   # the other kinds keep XLA's defaults
