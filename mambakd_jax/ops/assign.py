"""Minimum-cost one-to-one assignment (Hungarian matching) usable inside jit / vmap.

Methods of `hungarian_assign`:
  "jax"    (default) an exact solver in pure `jax.lax`: successive shortest augmenting paths with
           dual potentials (the Jonker-Volgenant / Hungarian primal-dual scheme), no host callback,
           so the executable can go to jax's persistent compilation cache and shards like any op.
  "scipy"  scipy's `linear_sum_assignment` on the host through `jax.pure_callback`
           (`vmap_method="sequential"`, a batched call loops over samples).

The "jax" solver works on the static (L, R) orientation with L <= R ("left" = the statically
smaller side, transposing when P > G) and augments min(#valid rows, #valid cols) times. Every
augmentation is one multi-source Dijkstra from all free valid left vertices at once (a super-source),
so whichever side has fewer *valid* entries, each step adds one matched pair and the matching stays
minimum-cost for its size (the successive-shortest-path invariant). Loop counts are dynamic
(`lax.while_loop`) but bounded by the static shape, so corrupt inputs can never hang it.

Costs go through `stop_gradient`: no gradient flows through the assignment.

Numerics of "jax": float32 throughout, ties broken deterministically (lowest index). Non-finite
entries are kept apart from finite ones as a lexicographic pair (tier, value): NaN / +inf are
tier +1 (more expensive than any finite cost), -inf is tier -1 (cheaper than any finite cost),
finite costs are tier 0. The optimum therefore first minimises (#NaN/+inf - #(-inf)) among the
assigned entries, then the sum of the finite ones, exactly as scipy does on `_host_lsa`'s float64
matrix where they are replaced by +-1e8 (as long as finite costs are far below 1e8), but without
the float32 rounding that a 1e8 entry would inflict on the O(1) costs around it. Finite costs
beyond +-1e30 are clipped (to keep the potentials finite).
"""

from __future__ import annotations

from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

METHODS = ("jax", "scipy")

_BIG = 1e8  # scipy path: what non-finite costs become
_CLIP = 1e30  # jax path: finite costs are clipped to +-_CLIP
_INF_TIER = 1 << 28  # jax path: tier of an unreached tentative distance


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


# ----------------------------------------------------------------------------- jax solver
def _lex_lt(ah: jax.Array, al: jax.Array, bh: jax.Array, bl: jax.Array) -> jax.Array:
  """(ah, al) < (bh, bl) lexicographically, elementwise."""
  return (ah < bh) | ((ah == bh) & (al < bl))


def _split_cost(cost: jax.Array) -> Tuple[jax.Array, jax.Array]:
  """cost (...) float -> (tier int32, value float32): finite c -> (0, c), NaN/+inf -> (1, 0), -inf -> (-1, 0)."""
  c = cost.astype(jnp.float32)
  finite = jnp.isfinite(c)
  tier = jnp.where(finite, 0, jnp.where(c == -jnp.inf, -1, 1)).astype(jnp.int32)
  value = jnp.where(finite, jnp.clip(c, -_CLIP, _CLIP), 0.0)
  return tier, value


def _ssp_match(ch: jax.Array, cl: jax.Array, lv: jax.Array, rv: jax.Array) -> jax.Array:
  """Successive shortest augmenting paths on one (L, R) problem.

  Args:
    ch, cl: (L, R) int32 tier and float32 value of the cost (see `_split_cost`).
    lv, rv: (L,), (R,) bool valid left / right vertices.
  Returns:
    (R,) int32 left vertex matched to each right vertex, -1 if none.

  Dual potentials u (L,), v (R,) (each a (tier, value) pair) keep the reduced cost
  r = c - u - v >= 0 on every valid pair and = 0 on matched pairs; free left vertices keep u = 0
  and free right vertices share one v, so a path's reduced length ranks augmenting paths from any
  free left vertex to any free right vertex by their true cost.
  """
  n_left, n_right = ch.shape
  big = jnp.int32(_INF_TIER)
  pair = lv[:, None] & rv[None, :]
  n_aug = jnp.minimum(jnp.sum(lv), jnp.sum(rv)).astype(jnp.int32)

  # u = 0, v = lexicographic minimum over the valid entries: all reduced costs start >= 0.
  h0 = jnp.min(jnp.where(pair, ch, big))
  l0 = jnp.min(jnp.where(pair & (ch == h0), cl, jnp.inf))
  h0 = jnp.where(h0 == big, 0, h0)
  l0 = jnp.where(jnp.isfinite(l0), l0, 0.0)
  state0 = (jnp.int32(0), jnp.full((n_left,), -1, jnp.int32), jnp.full((n_right,), -1, jnp.int32),
            jnp.zeros((n_left,), jnp.int32), jnp.zeros((n_left,), jnp.float32),
            jnp.full((n_right,), h0, jnp.int32), jnp.full((n_right,), l0, jnp.float32))

  def augment(state):
    k, match_l, match_r, uh, ul, vh, vl = state
    free_r = match_r < 0
    # Distances to the right vertices straight from the free left vertices (distance 0).
    src = (lv & (match_l < 0))[:, None] & rv[None, :]
    rh = jnp.where(src, ch - uh[:, None] - vh[None, :], big)
    rl = cl - ul[:, None] - vl[None, :]
    dh = jnp.min(rh, axis=0)
    rl = jnp.where(rh == dh[None, :], rl, jnp.inf)
    pred = jnp.argmin(rl, axis=0).astype(jnp.int32)
    dl = jnp.min(rl, axis=0)
    dl = jnp.where(jnp.isfinite(dl), dl, 0.0)

    # Dijkstra over the right vertices; a popped matched vertex relaxes through its partner's row.
    def dij_cond(s):
      found, steps = s[0], s[1]
      return (~found) & (steps < n_right)

    def dij_body(s):
      _, steps, dh, dl, pred, visited, _, _, _ = s
      cand = rv & ~visited
      hh = jnp.where(cand, dh, big)
      mh = jnp.min(hh)
      ll = jnp.where(cand & (hh == mh), dl, jnp.inf)
      ml = jnp.min(ll)
      best = (ll == ml) & (hh == mh) & cand
      # Among equally near vertices prefer a free one: the search ends there.
      b = jnp.argmax(best.astype(jnp.int32) * (1 + free_r.astype(jnp.int32))).astype(jnp.int32)
      found = free_r[b]
      a = jnp.maximum(match_r[b], 0)
      nh = mh + ch[a] - uh[a] - vh
      nl = ml + cl[a] - ul[a] - vl
      visited = visited.at[b].set(True)
      upd = (~found) & rv & (~visited) & _lex_lt(nh, nl, dh, dl)
      return (found, steps + 1, jnp.where(upd, nh, dh), jnp.where(upd, nl, dl),
              jnp.where(upd, match_r[b], pred), visited, b, mh, ml)

    s = (jnp.bool_(False), jnp.int32(0), dh, dl, pred, jnp.zeros((n_right,), bool), jnp.int32(0),
         jnp.int32(0), jnp.float32(0.0))
    _, _, dh, dl, pred, _, sink, sh, sl = jax.lax.while_loop(dij_cond, dij_body, s)

    # Potentials: v += min(d, D), u(matched a) -= min(d(partner), D), free left u stay 0.
    lt = _lex_lt(dh, dl, sh, sl)
    mh = jnp.where(lt, dh, sh)
    mlow = jnp.where(lt, dl, sl)
    matched_l = match_l >= 0
    partner = jnp.maximum(match_l, 0)
    uh = uh - jnp.where(matched_l, mh[partner], 0)
    ul = ul - jnp.where(matched_l, mlow[partner], 0.0)
    vh = vh + mh
    vl = vl + mlow

    # Flip the path back from the sink to its free left start.
    def flip_cond(f):
      return (f[0] >= 0) & (f[3] <= n_left)

    def flip_body(f):
      b, match_l, match_r, steps = f
      a = pred[b]
      nb = match_l[a]
      return nb, match_l.at[a].set(b), match_r.at[b].set(a), steps + 1

    _, match_l, match_r, _ = jax.lax.while_loop(
        flip_cond, flip_body, (sink, match_l, match_r, jnp.int32(0)))
    return k + 1, match_l, match_r, uh, ul, vh, vl

  state = jax.lax.while_loop(lambda s: s[0] < n_aug, augment, state0)
  return state[2]


def _jax_assign(cost: jax.Array, row_mask: jax.Array, col_mask: jax.Array) -> jax.Array:
  """cost (P, G), masks (P,), (G,) -> (P,) int32 column per row, -1 unassigned."""
  p, g = cost.shape
  ch, cl = _split_cost(cost)
  if p > g:  # left = columns, right = rows: match_r is already "column per row"
    return _ssp_match(ch.T, cl.T, col_mask, row_mask)
  match_r = _ssp_match(ch, cl, row_mask, col_mask)  # (G,) row per column
  col_of_row = jnp.full((p + 1,), -1, jnp.int32)
  col_of_row = col_of_row.at[jnp.where(match_r >= 0, match_r, p)].set(jnp.arange(g, dtype=jnp.int32))
  return col_of_row[:p]


# ----------------------------------------------------------------------------- public API
def hungarian_assign(cost: jax.Array, row_mask: Optional[jax.Array] = None,
                     col_mask: Optional[jax.Array] = None, method: str = "jax") -> jax.Array:
  """Minimum-cost one-to-one assignment of rows (proposals) to columns (GT boxes).

  Args:
    cost: (P, G) float cost matrix; P != G allowed. Non-finite entries are very expensive
      (NaN, +inf) or very cheap (-inf), see the module docstring.
    row_mask: (P,) bool, rows that may be assigned (None = all).
    col_mask: (G,) bool, columns that exist (None = all); padded GT columns are never assigned.
    method: "jax" (pure lax, default) or "scipy" (host callback).
  Returns:
    (P,) int32: the column assigned to each row, -1 for unassigned rows. Exactly
    min(#valid rows, #valid columns) rows are assigned.
  """
  if method not in METHODS:
    raise ValueError(f"hungarian_assign: unknown method {method!r}; choose one of {METHODS}")
  if cost.ndim != 2:
    raise ValueError(f"cost must be 2-D (P, G), got shape {cost.shape}")
  p, g = cost.shape
  row_mask = jnp.ones((p,), bool) if row_mask is None else jnp.asarray(row_mask, bool)
  col_mask = jnp.ones((g,), bool) if col_mask is None else jnp.asarray(col_mask, bool)
  if row_mask.shape != (p,) or col_mask.shape != (g,):
    raise ValueError(f"row_mask/col_mask must have shapes ({p},)/({g},), got {row_mask.shape}/{col_mask.shape}")
  cost = jax.lax.stop_gradient(cost)
  if p == 0 or g == 0:
    return jnp.full((p,), -1, jnp.int32)
  if method == "scipy":
    return jax.pure_callback(
        _host_lsa, jax.ShapeDtypeStruct((p,), jnp.int32), cost, row_mask, col_mask,
        vmap_method="sequential")
  return _jax_assign(cost, row_mask, col_mask)
