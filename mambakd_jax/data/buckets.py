"""Capacity buckets: static shapes that follow the real voxel / point count.

Every jitted function sees fixed-size arrays. With one static capacity (`config.data.max_voxels`)
a batch of 4,000 real voxels per sample costs as much as one of 9,000, and one nuScenes frame of
7,783 voxels costs as much as 60,000. A bucket ladder keeps shapes static but lets them follow the
data: a batch is cut to the smallest rung that holds its largest sample (its real rows are a
prefix of every sample, see `data/voxelize.py`), so only a few shapes are ever compiled (one per
rung, lazily, each cached by jit and by the persistent compilation cache) and the padding is
bounded by the rung spacing.

`config.data.capacity_buckets` holds the rungs as fractions of `max_voxels` / `max_points`
(ascending; the last is 1.0); an empty list turns bucketing off (one static shape).
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

__all__ = ["ladder", "rung_for", "rung_index", "bucket_batch", "ladders_from_config", "stage_rows", "ROW_MULTIPLE",
           "VOXEL_HEADROOM", "DIFFUSION_GROWTH"]

ROW_MULTIPLE = 256  # rungs are multiples of this (keeps row counts friendly to groups and tiles)
# A batch is cut to the smallest rung that holds its real voxels; the 3D backbone's first block runs on
# those rows. Voxel diffusion (4 copies of the top 20 %) then grows the set at every dow, by up to
# DIFFUSION_GROWTH before z-merging, so the dow after block i writes `stage_rows` = min(DIFFUSION_GROWTH
# ** (i + 1), VOXEL_HEADROOM) x V rows per sample (capped at the top rung, as the one static capacity
# was). Measured on the real nuScenes frame (7,783 voxels), the teacher with random weights: block
# inputs 7,783 / 11,140 / 14,219 / 16,576 voxels and 18,753 after the last dow (2.41x); with every stage
# at 9,216 rows (1.18x) student-h lost 2,536 voxels in the backbone.
DIFFUSION_GROWTH = 1.8
VOXEL_HEADROOM = 2.5


def stage_rows(v: int, top: int, num_stages: int, headroom: float = VOXEL_HEADROOM,
               multiple: int = ROW_MULTIPLE) -> Tuple[int, ...]:
  """Voxel rows per sample written by each of the backbone's `num_stages` dows, for input rung `v`:
  `min(top, ceil(min(DIFFUSION_GROWTH ** (i + 1), headroom) * v / multiple) * multiple)`, never fewer
  than `v` (a batch at the top rung, or at one static capacity, keeps `v` rows in every stage)."""
  v, top = int(v), int(top)
  out = []
  for i in range(int(num_stages)):
    f = min(DIFFUSION_GROWTH ** (i + 1), float(headroom))
    out.append(max(v, min(top, math.ceil(f * v / multiple) * multiple)))
  return tuple(out)


def ladder(max_capacity: int, fractions: Sequence[float], multiple: int = ROW_MULTIPLE) -> Tuple[int, ...]:
  """Rungs `ceil(f * max_capacity / multiple) * multiple`, capped at max_capacity, deduplicated.

  The top rung is always `max_capacity` itself, so every batch the data pipeline can produce fits.
  """
  cap = int(max_capacity)
  if cap < 1:
    raise ValueError(f"max_capacity must be >= 1, got {max_capacity}")
  fr = [float(f) for f in fractions]
  if any(not (0.0 < f <= 1.0) for f in fr) or fr != sorted(fr):
    raise ValueError(f"capacity bucket fractions must be ascending values in (0, 1], got {list(fractions)}")
  rungs = {min(cap, max(multiple, math.ceil(f * cap / multiple) * multiple)) for f in fr}
  rungs.add(cap)
  return tuple(sorted(rungs))


def rung_for(n: int, rungs: Sequence[int], headroom: float = 1.0) -> int:
  """The smallest rung >= headroom * n (the top rung when that exceeds every rung)."""
  return int(rungs[rung_index(n, rungs, headroom)])


def ladders_from_config(data_cfg) -> Optional[Tuple[Tuple[int, ...], Tuple[int, ...]]]:
  """(voxel rungs, point rungs) of `config.data`, or None when bucketing is off: one (V, P) pair
  per fraction (so both tuples have the same length, ascending in both)."""
  fr = list(data_cfg.get("capacity_buckets", ()) or ())
  if not fr:
    return None
  pairs = sorted({(rung_for(math.ceil(f * int(data_cfg.max_voxels)), ladder(int(data_cfg.max_voxels), fr), 1.0),
                   rung_for(math.ceil(f * int(data_cfg.max_points)), ladder(int(data_cfg.max_points), fr), 1.0))
                  for f in fr + [1.0]})
  return tuple(v for v, _ in pairs), tuple(p for _, p in pairs)


def _used_rows(mask: np.ndarray) -> int:
  """1 + the last True row over all samples of a (B, R) mask (0 when none)."""
  any_row = np.flatnonzero(np.any(mask, axis=0))
  return int(any_row[-1]) + 1 if any_row.size else 0


def rung_index(n: int, rungs: Sequence[int], headroom: float = 1.0) -> int:
  """Index of the smallest rung >= headroom * n (the top rung when that exceeds every rung)."""
  need = math.ceil(float(headroom) * int(n))
  for i, r in enumerate(rungs):
    if need <= r:
      return i
  return len(rungs) - 1


def bucket_batch(batch: Dict[str, np.ndarray], voxel_rungs: Sequence[int],
                 point_rungs: Optional[Sequence[int]] = None) -> Dict[str, np.ndarray]:
  """A batch (data/batch.py) cut to the rung that holds its largest sample (the backbone adds the
  voxel headroom itself, see `stage_rows`): V and P shrink, every real voxel and point is kept, the
  rest is unchanged.

  V and P move together (one rung index, the larger of the two needed), so a ladder of k rungs
  gives at most k shapes. An axis already shorter than its rung is left as it is."""
  out = dict(batch)
  nv = _used_rows(np.asarray(batch["voxel_mask"]))
  i = rung_index(nv, voxel_rungs)
  if point_rungs is not None:
    if len(point_rungs) != len(voxel_rungs):
      raise ValueError(f"bucket_batch: {len(voxel_rungs)} voxel rungs but {len(point_rungs)} point rungs")
    i = max(i, rung_index(_used_rows(np.asarray(batch["point_mask"])), point_rungs))
  v = int(voxel_rungs[i])
  if v < int(np.shape(batch["voxel_coords"])[1]):
    pv = np.asarray(batch["point_voxel"])
    if pv.size and int(pv.max()) >= v:
      raise ValueError(f"bucket_batch: a point refers to voxel slot {int(pv.max())} >= rung {v}; "
                       "real voxels must be a prefix of each sample")
    out["voxel_coords"] = np.asarray(batch["voxel_coords"])[:, :v]
    out["voxel_mask"] = np.asarray(batch["voxel_mask"])[:, :v]
  if point_rungs is not None:
    p = int(point_rungs[i])
    if p < int(np.shape(batch["points"])[1]):
      for k in ("points", "point_mask", "point_voxel"):
        out[k] = np.asarray(batch[k])[:, :p]
  return out
