"""Inference whose 3D-backbone cost follows the real voxel count of every stage.

One jitted forward must give each stage of the Mamba 3D backbone a static row count fixed before the
data is seen: room for what voxel diffusion might add (`data.buckets.stage_rows`, up to 2.5x the
input rung). `StagedForward` runs the same forward as separate executables instead, the VFE, each
block with its dow, and `linear_out` + BEV backbone + head, and between two stages reads the number
of voxels the dow wrote (one device -> host copy of a scalar) and cuts the voxel arrays to the
smallest rung of a geometric ladder (ratio `growth`, multiples of 256 rows) that holds them. The
dow's parents are sorted with the valid rows first (`ops.sparse.unique_coords`), so the cut drops only
padding; a dow writes up to N + 4 ceil(0.2 N) rows for its N input rows (every diffusion copy a new
parent), so no stage can lose a voxel. Each (stage, rows) executable is compiled on first use and
cached (in memory by jax.jit, across processes by the persistent compilation cache).

The outputs are the single-jit forward's (`Detector.apply(..., train=False)`) up to float summation
order: the same voxels reach every layer, only the padding differs. For "multi_branch" / "lion"
backbones in inference mode; other backbones run as one executable.
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Mapping, Optional, Tuple

import jax
import numpy as np

from mambakd_jax.data.buckets import ROW_MULTIPLE
from mambakd_jax.models.detector import build_detector
from mambakd_jax.ops.merge import diffusion_capacity
from mambakd_jax.ops.voxels import SparseVoxels

__all__ = ["StagedForward", "row_rung", "STAGE_KINDS"]

STAGE_KINDS = ("vfe", "block", "tail", "whole")  # the executables of a StagedForward


def row_rung(n: int, growth: float = 1.125, multiple: int = ROW_MULTIPLE) -> int:
  """The smallest rung >= n of the ladder multiple * ceil(growth ** k) (k = 0, 1, ...), in multiples
  of `multiple`: padding below `growth` - 1 of the real rows (plus one multiple)."""
  if growth <= 1.0:
    raise ValueError(f"growth must be > 1, got {growth}")
  units = max(1, math.ceil(int(n) / multiple))
  k = max(0, math.ceil(math.log(units) / math.log(growth) - 1e-9))
  while math.ceil(growth ** k) < units:
    k += 1
  while k > 0 and math.ceil(growth ** (k - 1)) >= units:
    k -= 1
  return multiple * math.ceil(growth ** k)


class StagedForward:
  """`StagedForward(config)(variables, batch) -> (head outputs, stats)` at inference.

  stats: {"stage_rows": rows each 3D stage ran on, "stage_voxels": its real voxels,
  "dropped_voxels": real voxels that lost a slot (0 by construction)}.
  """

  def __init__(self, config: Any, growth: float = 1.125,
               compiler_options: Optional[Mapping[str, Optional[Dict[str, Any]]]] = None):
    """`compiler_options`: XLA options per executable kind, {"vfe" | "block" | "tail" | "whole": dict
    or None} (passed to `jax.jit(..., compiler_options=...)`); a kind left out gets XLA's defaults."""
    opts = dict(compiler_options or {})
    unknown = sorted(set(opts) - set(STAGE_KINDS))
    if unknown:
      raise ValueError(f"StagedForward: unknown executable kinds {unknown}; expected some of {STAGE_KINDS}")
    self.compiler_options = {k: opts.get(k) for k in STAGE_KINDS}
    self.config = config
    self.growth = float(growth)
    self.model = build_detector(config)
    b = config.model.backbone3d
    self.staged = str(b.type) in ("multi_branch", "lion")
    self.num_blocks = int(b.num_blocks)
    self.diff_scale = float(b.diff_scale) if bool(b.diffusion) else 0.0
    m = self.model
    o = self.compiler_options
    self._vfe = jax.jit(lambda v, batch: m.apply(v, batch, False, method="voxel_features"),
                        compiler_options=o["vfe"])
    self._blocks: Dict[Tuple[int, int], Any] = {}
    self._tail = jax.jit(self._tail_fn, compiler_options=o["tail"])
    self._whole = jax.jit(lambda v, batch: m.apply(v, batch, train=False).head, compiler_options=o["whole"])

  def _block(self, i: int, out_rows: int):
    key = (i, out_rows)
    if key not in self._blocks:
      caps = tuple([out_rows] * self.num_blocks)

      def fn(v, x):
        def run(mod, x):
          y, _, st = mod.backbone3d(x, False, return_stats=True, stage_capacities=caps, stages=(i, i + 1))
          return y, st["dropped_voxels"], y.num_valid()
        return self.model.apply(v, x, method=run)

      self._blocks[key] = jax.jit(fn, compiler_options=self.compiler_options["block"])
    return self._blocks[key]

  def _tail_fn(self, v, x):
    n = self.num_blocks

    def run(mod, x):
      y, _, st = mod.backbone3d(x, False, return_stats=True, stages=(n, n + 1))
      return mod.bev_and_head(y, False)[0], st["dropped_voxels"]

    return self.model.apply(v, x, method=run)

  def __call__(self, variables: Mapping[str, Any], batch: Mapping[str, Any]) -> Tuple[Any, Dict[str, Any]]:
    if not self.staged:
      return self._whole(variables, batch), {}
    full = self._vfe(variables, batch)  # the uncut input of the current stage
    x = full
    count = int(full.num_valid())
    rows: List[int] = []
    voxels: List[int] = []
    dropped = 0
    for i in range(self.num_blocks):
      while True:
        cap = x.capacity if self.diff_scale == 0.0 else diffusion_capacity(x.capacity, self.diff_scale)
        y, d, out_count = self._block(i, ROW_MULTIPLE * math.ceil(cap / ROW_MULTIPLE))(variables, x)
        d = int(d)
        if d == 0 or x.capacity >= full.capacity:
          break
        # A merge inside the block (its levels hold a fixed fraction of the block's rows) ran out of
        # slots: the next rung up, until the uncut rows.
        x = self._cut(full, row_rung(x.capacity + 1, self.growth), count)
      rows.append(x.capacity)
      voxels.append(count)
      dropped += d
      full, count = y, int(out_count)
      x = self._cut(full, row_rung(count, self.growth), count)
    rows.append(x.capacity)
    voxels.append(count)
    head, d = self._tail(variables, x)
    return head, {"stage_rows": rows, "stage_voxels": voxels, "dropped_voxels": dropped + int(d)}

  @staticmethod
  def _cut(x: SparseVoxels, rows: int, count: int) -> SparseVoxels:
    """The first `rows` rows of x, which must hold all its `count` valid ones."""
    rows = min(int(rows), x.capacity)
    if rows >= x.capacity:
      return x
    if rows < count or not bool(np.asarray(x.mask[:count]).all()):
      raise RuntimeError(f"StagedForward: the {count} valid voxels are not the first rows of the stage "
                         f"output; cannot cut it to {rows} rows")
    return SparseVoxels(x.features[:rows], x.coords[:rows], x.mask[:rows], x.spatial_shape, x.batch_size)
