"""The named structure every detector returns (read by losses, decoding and distillation)."""

from __future__ import annotations

from typing import Dict, Optional, Tuple

import jax
from flax import struct

from mambakd_jax.ops.voxels import SparseVoxels


@struct.dataclass
class HeadOutput:
  """Raw head predictions.

  heatmap: (B, H, W, K) logits of the dense class heatmap (BEV, [y, x] layout).
  query_logits: (B, Q, K) class logits per proposal (TransFusion) or per GT-centre / top-K cell
    (CenterHead), Q static.
  query_boxes: (B, Q, 10) box codes (cx, cy, height, log dx, log dy, log dz, sin, cos, vx, vy)
    in the head's documented encoding; `decode_boxes` of the head maps them to metric boxes.
  query_iou: (B, Q) predicted IoU logit in [-1, 1] units (TransFusion), zeros for CenterHead.
  query_index: (B, Q) int32 flat BEV cell index y * W + x of each proposal.
  query_label: (B, Q) int32 class of the proposal's heatmap peak.
  query_score: (B, Q) heatmap score of each proposal's peak.
  dense_boxes: optional (B, H, W, 10) dense per-cell regression maps (CenterHead: its raw code
    (x offset, y offset, z, log dx, log dy, log dz, cos, sin, vx, vy)); None for TransFusion.
  """

  heatmap: jax.Array
  query_logits: jax.Array
  query_boxes: jax.Array
  query_iou: jax.Array
  query_index: jax.Array
  query_label: jax.Array
  query_score: jax.Array
  dense_boxes: Optional[jax.Array] = None


@struct.dataclass
class DetectorOutput:
  """Everything a detector forward pass exposes.

  head: HeadOutput.
  voxels: SparseVoxels, the 3D backbone's final voxel features (before BEV compression).
  block_voxels: tuple of SparseVoxels, the output of every backbone block (MBB / LION block),
    for feature distillation at a chosen depth.
  bev: (B, H, W, C) the BEV backbone output fed to the head.
  """

  head: HeadOutput
  voxels: SparseVoxels
  block_voxels: Tuple[SparseVoxels, ...]
  bev: jax.Array
  bev_in: Optional[jax.Array] = None
  stats: Optional[Dict[str, jax.Array]] = None  # diagnostics, e.g. "dropped_voxels" () int32


def select_level(out: DetectorOutput, source: str) -> SparseVoxels:
  """The distilled voxel set: "final" = out.voxels, "block<i>" = out.block_voxels[i]."""
  if source == "final":
    return out.voxels
  if source.startswith("block"):
    try:
      i = int(source[5:])
    except ValueError:
      i = -1
    if 0 <= i < len(out.block_voxels):
      return out.block_voxels[i]
    raise ValueError(f"feature_source {source!r}: the backbone exposes blocks 0..{len(out.block_voxels) - 1}")
  raise ValueError(f"feature_source must be 'final' or 'block<i>', got {source!r}")
