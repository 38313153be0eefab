"""Window order and grouping vs hand-made examples and a naive loop over LION's padding rule."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mambakd_jax.ops import window

# Voxels (x, y) in a 1 x 4 x 4 grid (Z, Y, X), windows 2 x 2 x 1 (Wx, Wy, Wz).
XY = {"a": (0, 0), "b": (1, 0), "c": (0, 1), "d": (2, 0), "e": (0, 2), "f": (3, 3)}
ROWS = ["pad", "f", "b", "e", "a", "pad", "d", "c"]


def _coords(batch_of=None):
  batch_of = batch_of or {}
  c = [[batch_of.get(r, 0), 0, XY[r][1], XY[r][0]] if r != "pad" else [0, 0, 0, 0] for r in ROWS]
  return np.array(c, np.int32), np.array([r != "pad" for r in ROWS])


@pytest.mark.parametrize("direction,shift,expected", [
    ("x", False, "acbedf"),  # (wx, wy, lx, ly)
    ("y", False, "abcdef"),  # (wy, wx, ly, lx)
    ("x", True, "acebdf"),   # x+1, y+1 first
])
def test_hand_made_order(direction, shift, expected):
  coords, mask = _coords()
  perm = np.asarray(window.window_sort_order(coords, mask, (1, 4, 4), (2, 2, 1), direction, shift))
  got = "".join(ROWS[i] for i in perm[:6])
  assert got == expected
  assert all(ROWS[i] == "pad" for i in perm[6:])


def test_batch_is_the_major_key():
  coords, mask = _coords({"a": 1, "f": 0, "c": 1})
  perm = np.asarray(window.window_sort_order(coords, mask, (1, 4, 4), (2, 2, 1), "x", False))
  assert "".join(ROWS[i] for i in perm[:6]) == "bedfac"


def lexi_reference(coords, mask, shape, win, direction, shift):
  z_, y_, x_ = shape
  wx, wy, wz = win
  s = (wx // 2, wy // 2, wz // 2) if shift else (0, 0, 0)
  keys = []
  for i, (c, m) in enumerate(zip(coords, mask)):
    if not m:
      continue
    b, z, y, x = c
    x, y, z = x + s[0], y + s[1], z + s[2]
    if direction == "x":
      k = (b, x // wx, y // wy, z // wz, x % wx, y % wy, z % wz)
    else:
      k = (b, y // wy, x // wx, z // wz, y % wy, x % wx, z % wz)
    keys.append((k, i))
  return [i for _, i in sorted(keys)]


@pytest.mark.parametrize("direction,shift", [("x", False), ("x", True), ("y", False), ("y", True)])
def test_random_order_is_lexicographic(direction, shift):
  rng = np.random.default_rng(0)
  shape = (5, 9, 11)
  cells = rng.choice(2 * 5 * 9 * 11, 120, replace=False)
  b, rest = np.divmod(cells, 5 * 9 * 11)
  z, rest = np.divmod(rest, 9 * 11)
  y, x = np.divmod(rest, 11)
  coords = np.stack([b, z, y, x], 1).astype(np.int32)
  mask = rng.random(120) < 0.9
  perm = np.asarray(window.window_sort_order(coords, mask, shape, (4, 3, 2), direction, shift))
  ref = lexi_reference(coords, mask, shape, (4, 3, 2), direction, shift)
  assert list(perm[: len(ref)]) == ref
  assert not mask[perm[len(ref):]].any()


def naive_layout(perm, coords, mask, batch, g):
  """LION's rule written as loops: returns flat2win (voxel rows), is_real, and win2flat."""
  order = [i for i in perm if mask[i]]
  flat2win, real, win2flat = [], [], {}
  for b in range(batch):
    mine = [i for i in order if coords[i][0] == b]
    n = len(mine)
    if n == 0:
      continue
    ng = math.ceil(n / g)
    base = len(flat2win)
    slots = []
    for j in range(ng * g):
      if j < n:
        slots.append(mine[j])
        win2flat[mine[j]] = base + j
      elif ng >= 2:
        slots.append(slots[j - g])
      else:
        slots.append(mine[(j - n) % n])
    flat2win += slots
    real += [j < n for j in range(ng * g)]
  return flat2win, real, win2flat


_sort = jax.jit(window.window_sort_order, static_argnums=(2, 3, 4, 5))
_groups = jax.jit(window.make_groups, static_argnums=(3, 4, 5))


@pytest.mark.parametrize("counts", [(3, 9), (0, 8), (4, 1), (13, 0), (5, 7)])
def test_groups_match_naive(counts):
  rng = np.random.default_rng(sum(counts))
  g, batch = 4, 2
  rows = []
  for b, n in enumerate(counts):
    cells = rng.choice(6 * 6 * 3, n, replace=False)
    for cell in cells:
      z, r = divmod(int(cell), 36)
      rows.append([b, z, r // 6, r % 6])
  npad = 16 - len(rows)  # fixed N = 16 rows: one compile for every case
  coords = np.array(rows + [[0, 0, 0, 0]] * npad, np.int32).reshape(-1, 4)
  mask = np.array([True] * len(rows) + [False] * npad)
  p = rng.permutation(len(coords))
  coords, mask = coords[p], mask[p]
  perm = _sort(coords, mask, (3, 6, 6), (3, 3, 3), "x", True)
  lay = _groups(coords, mask, perm, batch, g, None)
  f2w, real, w2f = naive_layout(np.asarray(perm), coords, mask, batch, g)
  used = len(f2w)
  assert int(lay.num_used_groups) * g == used
  np.testing.assert_array_equal(np.asarray(lay.flat2win)[:used], f2w)
  np.testing.assert_array_equal(np.asarray(lay.win_valid).reshape(-1)[:used], real)
  assert np.asarray(lay.win_mask).reshape(-1)[:used].all()
  assert not np.asarray(lay.win_mask).reshape(-1)[used:].any()
  w = np.asarray(lay.win2flat)
  for i in range(len(coords)):
    assert w[i] == w2f.get(i, -1)

  feats = rng.normal(size=(len(coords), 3)).astype(np.float32)
  feats[~mask] = 0
  grouped = jax.jit(window.gather_groups)(jnp.asarray(feats), lay)
  assert grouped.shape == (window.default_num_groups(len(coords), g, batch), g, 3)
  back = jax.jit(window.scatter_groups)(grouped, lay, jnp.zeros_like(feats))
  np.testing.assert_array_equal(np.asarray(back), feats)


def test_lion_layer_apply_writes_real_slots_only():
  coords, mask = _coords({"a": 1})
  feats = np.arange(len(ROWS) * 2, dtype=np.float32).reshape(-1, 2) * mask[:, None]

  def fn(x, m):
    # Position-dependent: add the slot index within the group, so duplicates would differ.
    pos = jnp.arange(x.shape[1], dtype=x.dtype)[None, :, None]
    return jnp.where(m[..., None], x * 10 + pos, -1.0)

  apply = jax.jit(lambda f, c, m: window.lion_layer_apply(f, c, m, (1, 4, 4), 2, (2, 2, 1), 4, "x", False, fn))
  out = np.asarray(apply(jnp.asarray(feats), coords, mask))
  perm = _sort(coords, mask, (1, 4, 4), (2, 2, 1), "x", False)
  lay = _groups(coords, mask, perm, 2, 4, None)
  slot = np.asarray(lay.win2flat)
  want = np.where(mask[:, None], feats * 10 + (slot % 4)[:, None], 0)
  np.testing.assert_array_equal(out, want)


def test_bad_direction_raises():
  coords, mask = _coords()
  with pytest.raises(ValueError):
    window.window_sort_order(coords, mask, (1, 4, 4), (2, 2, 1), "z", False)


@pytest.mark.parametrize("direction,shift", [("x", False), ("x", True), ("y", False), ("y", True)])
def test_packed_key_sort_equals_lexicographic_reference(direction, shift):
  """With batch_size the order is one packed int32 key; it must equal LION's lexicographic order
  (and the multi-key path), padded rows last in row order."""
  rng = np.random.default_rng(7)
  shape, batch = (5, 9, 11), 3
  cells = rng.choice(batch * 5 * 9 * 11, 200, replace=False)
  b, rest = np.divmod(cells, 5 * 9 * 11)
  z, rest = np.divmod(rest, 9 * 11)
  y, x = np.divmod(rest, 11)
  coords = np.stack([b, z, y, x], 1).astype(np.int32)
  mask = rng.random(200) < 0.85
  coords[~mask] = coords[0]                          # padded rows may repeat real coordinates
  ref = lexi_reference(coords, mask, shape, (4, 3, 2), direction, shift)
  packed = np.asarray(window.window_sort_order(coords, mask, shape, (4, 3, 2), direction, shift, batch))
  multi = np.asarray(window.window_sort_order(coords, mask, shape, (4, 3, 2), direction, shift))
  assert list(packed[: len(ref)]) == ref
  np.testing.assert_array_equal(packed, multi)
  np.testing.assert_array_equal(packed[len(ref):], np.flatnonzero(~mask))


def test_packed_key_falls_back_when_it_would_overflow():
  shape = (2048, 2048, 2048)                         # B * Nwin * Wvol >= 2**31: multi-key path
  coords = np.array([[1, 5, 7, 9], [0, 2047, 0, 3], [1, 5, 7, 8], [0, 0, 0, 0]], np.int32)
  mask = np.array([True, True, True, False])
  ref = lexi_reference(coords, mask, shape, (8, 8, 8), "x", False)
  perm = np.asarray(window.window_sort_order(coords, mask, shape, (8, 8, 8), "x", False, 2))
  assert list(perm[:3]) == ref and perm[3] == 3


def test_default_num_groups_is_the_tight_bound():
  """floor((N - B) / G) + B groups hold every split of N rows over B samples, and a split reaches
  it, so no smaller static count would do."""
  rng = np.random.default_rng(0)
  for _ in range(2000):
    b, g = int(rng.integers(1, 5)), int(rng.integers(1, 9))
    n = int(rng.integers(1, 40))
    counts = rng.multinomial(int(rng.integers(0, n + 1)), np.ones(b) / b)
    need = int(sum(-(-int(c) // g) for c in counts))
    assert need <= window.default_num_groups(n, g, b) <= -(-n // g) + b, (n, g, b, counts)
    worst = [1] * (b - 1) + [n - b + 1] if n >= b else [1] * n
    assert sum(-(-c // g) for c in worst) == window.default_num_groups(n, g, b), (n, g, b)
  # The worst case: B - 1 samples with one row each, the rest in the last sample.
  n, g, b = 10, 4, 3
  worst = [1, 1, n - 2]
  assert sum(-(-c // g) for c in worst) == window.default_num_groups(n, g, b) == 4
