"""hungarian_assign vs scipy.optimize.linear_sum_assignment on the valid sub-matrix (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st

from mambakd_jax.ops.assign import hungarian_assign

BIG = 1e8  # what the reference makes of NaN / +inf (and -BIG of -inf)
SHAPES = ((6, 4), (4, 6), (5, 5))  # P > G, P < G, square; few shapes = few compiles
BATCH = 8

_solve = jax.jit(jax.vmap(hungarian_assign))
_solve_scipy = jax.jit(jax.vmap(lambda c, r, m: hungarian_assign(c, r, m, method="scipy")))


def _dense(cost):
  return np.nan_to_num(np.asarray(cost, np.float64), nan=BIG, posinf=BIG, neginf=-BIG)


def _ref_total(cost, row_mask, col_mask):
  """Optimal total cost over the valid rows / columns (scipy, float64), 0 if either side is empty."""
  rows, cols = np.nonzero(row_mask)[0], np.nonzero(col_mask)[0]
  if rows.size == 0 or cols.size == 0:
    return 0.0
  sub = _dense(cost)[np.ix_(rows, cols)]
  r, c = scipy.optimize.linear_sum_assignment(sub)
  return float(sub[r, c].sum())


def _check(assign, cost, row_mask, col_mask, atol):
  """Valid one-to-one assignment of min(#rows, #cols) valid pairs with the optimal total."""
  assign = np.asarray(assign)
  p, g = cost.shape
  assert assign.shape == (p,) and assign.dtype == np.int32
  used = assign >= 0
  assert np.all((assign >= -1) & (assign < g))
  assert not np.any(used & ~row_mask), "a masked row was assigned"
  assert np.all(col_mask[assign[used]]), "a padded column was assigned"
  assert len(set(assign[used].tolist())) == used.sum(), "a column was assigned twice"
  assert used.sum() == min(row_mask.sum(), col_mask.sum())
  total = float(_dense(cost)[np.nonzero(used)[0], assign[used]].sum())
  np.testing.assert_allclose(total, _ref_total(cost, row_mask, col_mask), rtol=0, atol=atol)


def _mask(rng, n, kind):
  if kind == "all":
    return np.ones((n,), bool)
  if kind == "none":
    return np.zeros((n,), bool)
  return rng.uniform(size=n) < rng.uniform(0.2, 1.0)


@settings(max_examples=12)
@given(shape=st.sampled_from(SHAPES), ints=st.booleans(), nonfinite=st.booleans(),
       row_kind=st.sampled_from(["all", "random", "random", "none"]),
       col_kind=st.sampled_from(["all", "random", "random", "none"]), seed=st.integers(0, 2**31 - 1))
def test_matches_scipy(shape, ints, nonfinite, row_kind, col_kind, seed):
  rng = np.random.default_rng(seed)
  p, g = shape
  if ints:  # few distinct values: many ties, and float32 sums stay exact
    cost = rng.integers(-3, 4, (BATCH, p, g)).astype(np.float32)
  else:
    cost = (rng.normal(size=(BATCH, p, g)) * 10.0 ** rng.uniform(-2, 3)).astype(np.float32)
  if nonfinite:
    hit = rng.uniform(size=cost.shape) < 0.2
    cost[hit] = rng.choice(np.array([np.nan, np.inf, -np.inf], np.float32), size=hit.sum())
  rm = np.stack([_mask(rng, p, row_kind) for _ in range(BATCH)])
  cm = np.stack([_mask(rng, g, col_kind) for _ in range(BATCH)])
  got = _solve(jnp.asarray(cost), jnp.asarray(rm), jnp.asarray(cm))
  # float32 solver vs float64 reference: allow rounding relative to the size of the finite costs.
  scale = np.abs(np.nan_to_num(cost, nan=0, posinf=0, neginf=0)).sum(axis=(1, 2)).max()
  atol = 0.0 if ints else 1e-5 * (1.0 + scale)
  for b in range(BATCH):
    _check(got[b], cost[b], rm[b], cm[b], atol)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("row_kind,col_kind", [("all", "all"), ("none", "all"), ("all", "none"),
                                               ("random", "random")])
def test_masks_and_orientations_vs_scipy_method(shape, row_kind, col_kind):
  rng = np.random.default_rng(sum(shape) + len(row_kind) * 7 + len(col_kind))
  p, g = shape
  cost = rng.uniform(size=(BATCH, p, g)).astype(np.float32)
  rm = np.stack([_mask(rng, p, row_kind) for _ in range(BATCH)])
  cm = np.stack([_mask(rng, g, col_kind) for _ in range(BATCH)])
  got = np.asarray(_solve(jnp.asarray(cost), jnp.asarray(rm), jnp.asarray(cm)))
  for b in range(BATCH):
    _check(got[b], cost[b], rm[b], cm[b], 1e-5)
  # Continuous random costs: the optimum is unique, so both methods give the same assignment.
  np.testing.assert_array_equal(got, _solve_scipy(jnp.asarray(cost), jnp.asarray(rm), jnp.asarray(cm)))


def test_non_finite_entries_that_must_be_used():
  # Row 0 is all NaN, column 1 all +inf, one -inf: whatever they get, the O(1) rest must be optimal.
  rng = np.random.default_rng(0)
  cost = rng.uniform(size=(BATCH, 5, 5)).astype(np.float32)
  cost[:, 0, :] = np.nan
  cost[:, :, 1] = np.inf
  cost[:, 3, 4] = -np.inf
  ones = np.ones((BATCH, 5), bool)
  got = np.asarray(_solve(jnp.asarray(cost), jnp.asarray(ones), jnp.asarray(ones)))
  for b in range(BATCH):
    _check(got[b], cost[b], ones[b], ones[b], 1e-5)
    assert got[b, 3] == 4


def test_defaults_no_callback_and_no_gradient():
  rng = np.random.default_rng(1)
  cost = jnp.asarray(rng.uniform(size=(BATCH, 6, 4)), jnp.float32)
  assert "callback" not in str(jax.make_jaxpr(hungarian_assign)(cost[0]))
  assert "callback" in str(jax.make_jaxpr(lambda c: hungarian_assign(c, method="scipy"))(cost[0]))

  def matched_cost(c):
    a = hungarian_assign(c)  # defaults: all rows / columns valid
    return jnp.sum(jnp.where(a >= 0, c[jnp.arange(6), jnp.maximum(a, 0)], 0.0))

  # d/dc of the matched entries only: the one-hot of the assignment, nothing through the solver.
  grad = np.asarray(jax.jit(jax.vmap(jax.grad(matched_cost)))(cost))
  ones = jnp.ones((BATCH, 6), bool), jnp.ones((BATCH, 4), bool)
  got = np.asarray(_solve(cost, *ones))
  for b in range(BATCH):
    _check(got[b], np.asarray(cost[b]), np.ones(6, bool), np.ones(4, bool), 1e-5)
    want = np.zeros((6, 4))
    want[np.nonzero(got[b] >= 0)[0], got[b][got[b] >= 0]] = 1.0
    np.testing.assert_array_equal(grad[b], want)


def test_edge_shapes_and_errors():
  np.testing.assert_array_equal(np.asarray(hungarian_assign(jnp.zeros((3, 0)))), [-1, -1, -1])
  assert hungarian_assign(jnp.zeros((0, 4))).shape == (0,)
  # A single valid all-NaN entry is still assigned.
  rm = np.zeros((BATCH, 5), bool)
  rm[:, 2] = True
  cm = np.zeros((BATCH, 5), bool)
  cm[:, 3] = True
  nan = jnp.asarray(np.full((BATCH, 5, 5), np.nan, np.float32))
  got = np.asarray(_solve(nan, jnp.asarray(rm), jnp.asarray(cm)))
  np.testing.assert_array_equal(got, np.where(rm, 3, -1))
  with pytest.raises(ValueError, match="unknown method"):
    hungarian_assign(jnp.zeros((2, 2)), method="auction")
  with pytest.raises(ValueError, match="2-D"):
    hungarian_assign(jnp.zeros((2,)))
