"""Minimum-cost one-to-one assignment (Hungarian matching) usable inside jit / vmap.

Methods of `hungarian_assign`:
  "jax"    (default) an exact solver in pure `jax.lax`: successive shortest augmenting paths with
           dual potentials (the Jonker-Volgenant / Hungarian primal-dual scheme), no host callback,
           so the executable can go to jax's persistent compilation cache and shards like any op.
  "scipy"  scipy's `linear_sum_assignment` on the host through `jax.pure_callback`
           (`vmap_method="sequential"`, a batched call loops over samples).

The "jax" solver works on the static (L, R) orientation with L <= R ("left" = the statically
smaller side, transposing when P > G) and augments min(#valid rows, #valid cols) times. Every
augmentation is one multi-source Dijkstra from all free valid left vertices at once (a
super-source), so whichever side has fewer *valid* entries, each step adds one matched pair and the
matching stays minimum-cost for its size (the successive-shortest-path invariant). Loop counts are
dynamic (`lax.while_loop`: at most min(L, R) augmentations, R + 1 Dijkstra steps and L path flips
each), so no input can hang it. Under vmap a loop runs until the slowest sample is done.
Free left vertices keep dual 0, so an augmentation starts from one int32 min over the cost's
order key (O(L R), no float work) and each Dijkstra step costs O(R). On a 2-core CPU
(benchmarks/assign.py) a vmapped batch of 2 at P=200, G=128 with 40 valid columns runs in
about 1.5 ms (about 1 ms with scipy), 8-11 ms with all 128 valid; compiling it costs ~2 s CPU.

Costs go through `stop_gradient`: no gradient flows through the assignment.

Numerics of "jax": float32 throughout, ties broken deterministically (lowest index). Non-finite
entries are kept apart from finite ones as a lexicographic pair (tier, value): NaN / +inf are
tier +1 (more expensive than any finite cost), -inf is tier -1 (cheaper than any finite cost),
finite costs are tier 0. The optimum therefore first minimises (#NaN/+inf - #(-inf)) among the
assigned entries, then the sum of the finite ones: the same optimum as scipy's on `_host_lsa`'s
float64 matrix, where they are replaced by +-1e8, whenever the finite costs sum to well below 1e8,
but without the float32 rounding that a 1e8 entry would inflict on the O(1) costs around it.
Finite costs beyond +-1e30 are clipped (to keep the potentials finite). Finite costs of very
different magnitudes (1e6 next to 1e-3) are resolved only to float32 precision.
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
  """cost (...) -> (tier int32, value float32): finite c -> (0, c), NaN/+inf -> (1, 0), -inf -> (-1, 0)."""
  c = cost.astype(jnp.float32)
  finite = jnp.isfinite(c)
  tier = jnp.where(finite, 0, jnp.where(c == -jnp.inf, -1, 1)).astype(jnp.int32)
  value = jnp.where(finite, jnp.clip(c, -_CLIP, _CLIP), 0.0)
  return tier, value


def _order_key(tier: jax.Array, value: jax.Array) -> jax.Array:
  """int32 key with the lexicographic order of (tier, value) for `_split_cost`'s output."""
  value = jnp.where(value == 0, 0.0, value)  # -0.0 -> +0.0
  bits = jax.lax.bitcast_convert_type(value, jnp.int32)
  key = jnp.where(bits < 0, bits ^ jnp.int32(0x7FFFFFFF), bits)  # monotone in the float
  imax = jnp.iinfo(jnp.int32).max
  return jnp.where(tier > 0, imax - 1, jnp.where(tier < 0, -imax, key))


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
  imax = jnp.iinfo(jnp.int32).max
  n_aug = jnp.minimum(jnp.sum(lv), jnp.sum(rv)).astype(jnp.int32)
  lefts = jnp.arange(n_left, dtype=jnp.int32)
  rights = jnp.arange(n_right, dtype=jnp.int32)
  # One int32 per entry, ordered like the cost; invalid left vertices never win a minimum.
  key = jnp.where(lv[:, None], _order_key(ch, cl), imax)

  # u = 0, v = the minimum over the valid entries: all reduced costs start >= 0.
  kmin = jnp.min(jnp.where(rv[None, :], key, imax))
  first = jnp.argmax((key == kmin) & rv[None, :])  # flat index of one minimal entry
  h0 = jnp.where(kmin == imax, 0, ch.reshape(-1)[first])
  l0 = jnp.where(kmin == imax, 0.0, cl.reshape(-1)[first])
  state0 = (jnp.int32(0), jnp.full((n_left,), -1, jnp.int32), jnp.full((n_right,), -1, jnp.int32),
            jnp.zeros((n_left,), jnp.int32), jnp.zeros((n_left,), jnp.float32),
            jnp.full((n_right,), h0, jnp.int32), jnp.full((n_right,), l0, jnp.float32))

  def augment(state):
    k, match_l, match_r, uh, ul, vh, vl = state
    free_r = (match_r < 0) & rv
    # Free left vertices have u = 0: the distance of right vertex b straight from the sources is
    # its cheapest entry over the free left vertices, minus v(b).
    kf = jnp.where((match_l < 0)[:, None], key, imax)
    kmin = jnp.min(kf, axis=0)
    pred = jnp.min(jnp.where(kf == kmin[None, :], lefts[:, None], n_left - 1), axis=0)
    dh = jnp.where(rv, ch[pred, rights] - vh, big)
    dl = cl[pred, rights] - vl

    # Dijkstra over the right vertices; a popped matched vertex relaxes through its partner's row.
    def dij_cond(s):
      return ~s[0]

    def dij_body(s):
      _, dh, dl, pred, visited, _, _, _ = s
      cand = rv & ~visited
      hh = jnp.where(cand, dh, big)
      mh = jnp.min(hh)
      ll = jnp.where(hh == mh, dl, jnp.inf)
      ml = jnp.min(ll)
      # Among equally near vertices prefer a free one: the search ends there.
      best = (hh == mh) & (ll == ml)
      b = jnp.argmax(jnp.where(best, 1 + free_r.astype(jnp.int32), 0)).astype(jnp.int32)
      found = free_r[b] | (mh >= big)  # (mh >= big: nothing left to pop, only on corrupt input)
      a = jnp.maximum(match_r[b], 0)
      visited = visited | (rights == b)
      nh = mh + ch[a] - uh[a] - vh
      nl = ml + cl[a] - ul[a] - vl
      upd = (~found) & cand & (rights != b) & _lex_lt(nh, nl, dh, dl)
      return (found, jnp.where(upd, nh, dh), jnp.where(upd, nl, dl), jnp.where(upd, a, pred),
              visited, b, mh, ml)

    s = (jnp.bool_(False), dh, dl, pred, jnp.zeros((n_right,), bool), jnp.int32(0), jnp.int32(0),
         jnp.float32(0.0))
    _, dh, dl, pred, _, sink, sh, sl = jax.lax.while_loop(dij_cond, dij_body, s)
    sink = jnp.where(free_r[sink], sink, -1)  # no path (only on corrupt input): skip the flip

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

    # Flip the path back from the sink to its free left start (at most L pairs).
    def flip_cond(f):
      return (f[0] >= 0) & (f[3] < n_left)

    def flip_body(f):
      b, match_l, match_r, steps = f
      a = pred[b]
      nb = match_l[a]
      return (nb, jnp.where(lefts == a, b, match_l), jnp.where(rights == b, a, match_r), steps + 1)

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
  rows = jnp.where(match_r >= 0, match_r, p)  # unmatched columns write to the dropped slot p
  col_of_row = col_of_row.at[rows].set(jnp.arange(g, dtype=jnp.int32))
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
    raise ValueError(f"row_mask/col_mask must have shapes ({p},)/({g},), "
                     f"got {row_mask.shape}/{col_mask.shape}")
  cost = jax.lax.stop_gradient(cost)
  if p == 0 or g == 0:
    return jnp.full((p,), -1, jnp.int32)
  if method == "scipy":
    return jax.pure_callback(
        _host_lsa, jax.ShapeDtypeStruct((p,), jnp.int32), cost, row_mask, col_mask,
        vmap_method="sequential")
  return _jax_assign(cost, row_mask, col_mask)
