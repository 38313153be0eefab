"""Hungarian (minimum-cost) assignment usable inside jit / vmap.

The solver is scipy's `linear_sum_assignment`, run on the host through `jax.pure_callback`
(`vmap_method="sequential"`, so a batched call loops over samples). No gradient flows through the
assignment: the cost is passed through `stop_gradient`.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

_BIG = 1e8


def _host_lsa(cost: np.ndarray, row_mask: np.ndarray, col_mask: np.ndarray) -> np.ndarray:
  """numpy: cost (P, G) -> (P,) int32 assigned column per row, -1 if unassigned."""
  cost = np.asarray(cost, np.float64)
  row_mask = np.asarray(row_mask, bool)
  col_mask = np.asarray(col_mask, bool)
  out = np.full((cost.shape[0],), -1, np.int32)
  rows = np.nonzero(row_mask)[0]
  cols = np.nonzero(col_mask)[0]
  if rows.size == 0 or cols.size == 0:
    return out
  sub = cost[np.ix_(rows, cols)]
  # Non-finite costs (e.g. from a diverged model) become very expensive rather than crashing.
  sub = np.nan_to_num(sub, nan=_BIG, posinf=_BIG, neginf=-_BIG)
  r, c = scipy.optimize.linear_sum_assignment(sub)
  out[rows[r]] = cols[c].astype(np.int32)
  return out


def hungarian_assign(cost: jax.Array, row_mask: Optional[jax.Array] = None,
                     col_mask: Optional[jax.Array] = None) -> jax.Array:
  """Minimum-cost one-to-one assignment of rows (proposals) to columns (GT boxes).

  Args:
    cost: (P, G) float cost matrix; P != G allowed.
    row_mask: (P,) bool, rows that may be assigned (None = all).
    col_mask: (G,) bool, columns that exist (None = all); padded GT columns are never assigned.
  Returns:
    (P,) int32: the column assigned to each row, -1 for unassigned rows. Exactly
    min(#valid rows, #valid columns) rows are assigned.
  """
  if cost.ndim != 2:
    raise ValueError(f"cost must be 2-D (P, G), got shape {cost.shape}")
  p, g = cost.shape
  if row_mask is None:
    row_mask = jnp.ones((p,), bool)
  if col_mask is None:
    col_mask = jnp.ones((g,), bool)
  if row_mask.shape != (p,) or col_mask.shape != (g,):
    raise ValueError(f"row_mask/col_mask must have shapes ({p},)/({g},), got {row_mask.shape}/{col_mask.shape}")
  return jax.pure_callback(
      _host_lsa, jax.ShapeDtypeStruct((p,), jnp.int32),
      jax.lax.stop_gradient(cost), row_mask, col_mask, vmap_method="sequential")
