"""The full detector: VFE -> 3D backbone -> height compression -> BEV backbone -> head.

`Detector(config)` takes the *full* config (it needs `config.data` for the geometry and classes
and `config.model` for the architecture). Variables: {'params', 'batch_stats'}; rng 'dropout'
drives DropPath in training. Training:

  out, new_state = model.apply(variables, batch, train=True, mutable=['batch_stats'],
                               rngs={'dropout': key})
  loss, metrics = detector_loss(config, out, batch)

Backbone types (config.model.backbone3d.type): "multi_branch" (the paper's teacher / students),
"lion" (LION baseline: bare LION blocks), "sparse_conv" (CenterPoint-style encoder).
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mambakd_jax.data.buckets import stage_rows
from mambakd_jax.models.backbone2d import BaseBEVResBackbone
from mambakd_jax.models.backbone3d import MambaBackbone3D
from mambakd_jax.models.heads import build_head
from mambakd_jax.models.heads.common import Detections
from mambakd_jax.models.initialize import fast_init
from mambakd_jax.models.outputs import DetectorOutput
from mambakd_jax.models.sparse_conv_encoder import SparseConvEncoder
from mambakd_jax.models.vfe import DynamicVoxelVFE
from mambakd_jax.ops.batch_spec import BATCH_KEYS
from mambakd_jax.ops.bev import height_compress
from mambakd_jax.ops.voxels import SparseVoxels

__all__ = ["Detector", "build_detector", "init_detector", "detector_loss", "detector_decode",
           "build_backbone3d", "check_detector_batch"]


def build_backbone3d(config: Any) -> nn.Module:
  """The 3D backbone module for `config.model.backbone3d.type`."""
  b = config.model.backbone3d
  if b.type in ("multi_branch", "lion"):
    return MambaBackbone3D(b)
  if b.type == "sparse_conv":
    return SparseConvEncoder(b)
  raise ValueError(f"unknown config.model.backbone3d.type {b.type!r}; choose 'multi_branch', 'lion' "
                   f"or 'sparse_conv'")


def check_detector_batch(batch: Mapping[str, Any]) -> None:
  """Shape checks of the keys the forward pass reads (works on tracers)."""
  for k in BATCH_KEYS[:5]:
    if k not in batch:
      raise ValueError(f"batch is missing key {k!r}; expected keys {BATCH_KEYS}")
  pts = batch["points"]
  if pts.ndim != 3:
    raise ValueError(f"batch['points'] must be (B, P, F), got shape {tuple(pts.shape)}")
  b, p, _ = pts.shape
  v = batch["voxel_coords"].shape[1]
  expect = {"point_mask": (b, p), "point_voxel": (b, p), "voxel_coords": (b, v, 3), "voxel_mask": (b, v)}
  for k, shape in expect.items():
    if tuple(batch[k].shape) != shape:
      raise ValueError(f"batch[{k!r}] has shape {tuple(batch[k].shape)}, expected {shape}")


class Detector(nn.Module):
  """`__call__(batch, train) -> DetectorOutput` (see module docstring)."""

  config: Any

  def setup(self):
    c = self.config
    if int(c.data.num_point_features) < 3:
      raise ValueError(f"config.data.num_point_features must be >= 3, got {c.data.num_point_features}")
    self.vfe = DynamicVoxelVFE(num_filters=tuple(int(f) for f in c.model.vfe.num_filters),
                               point_cloud_range=tuple(float(v) for v in c.data.point_cloud_range),
                               voxel_size=tuple(float(v) for v in c.data.voxel_size))
    self.backbone3d = build_backbone3d(c)
    bev = c.model.bev
    self.backbone2d = BaseBEVResBackbone(
        layer_nums=tuple(int(v) for v in bev.layer_nums), layer_strides=tuple(int(v) for v in bev.layer_strides),
        num_filters=tuple(int(v) for v in bev.num_filters),
        upsample_strides=tuple(float(v) for v in bev.upsample_strides),
        num_upsample_filters=tuple(int(v) for v in bev.num_upsample_filters),
        occupied_first=bool(bev.get("occupied_first", True)))
    self.head = build_head(c)

  def voxel_features(self, batch: Mapping[str, jax.Array], train: bool) -> SparseVoxels:
    """The VFE's voxels (B * V rows) of a batch."""
    check_detector_batch(batch)
    return self.vfe(jnp.asarray(batch["points"], jnp.float32), jnp.asarray(batch["point_mask"], bool),
                    jnp.asarray(batch["point_voxel"], jnp.int32), jnp.asarray(batch["voxel_coords"], jnp.int32),
                    jnp.asarray(batch["voxel_mask"], bool), train)

  def bev_and_head(self, final: SparseVoxels, train: bool) -> Tuple[Any, jax.Array, jax.Array]:
    """(head outputs, BEV map, BEV input) of the 3D backbone's final voxels."""
    bev_in = height_compress(final)
    bev = self.backbone2d(bev_in, train)
    return self.head(bev, train), bev, bev_in

  def __call__(self, batch: Mapping[str, jax.Array], train: bool) -> DetectorOutput:
    voxels = self.voxel_features(batch, train)
    if isinstance(self.backbone3d, MambaBackbone3D):
      # The first block runs on the batch's own rung; later stages keep room for voxel diffusion.
      b, v = batch["voxel_coords"].shape[:2]
      rows = stage_rows(v, max(v, int(self.config.data.max_voxels)), int(self.config.model.backbone3d.num_blocks))
      final, blocks, stats = self.backbone3d(voxels, train, return_stats=True,
                                             stage_capacities=tuple(b * r for r in rows))
    else:
      final, blocks, stats = self.backbone3d(voxels, train, return_stats=True)
    head_out, bev, bev_in = self.bev_and_head(final, train)
    stats = dict(stats)
    stats["num_voxels"] = voxels.num_valid()
    return DetectorOutput(head=head_out, voxels=final, block_voxels=blocks, bev=bev, bev_in=bev_in, stats=stats)


def build_detector(config: Any) -> Detector:
  """The detector module for a full config."""
  return Detector(config)


def init_detector(config: Any, rng: jax.Array, batch: Mapping[str, Any]) -> Dict[str, Any]:
  """Variables {'params', 'batch_stats'} from one (example) batch; jitted init of only what the
  variables depend on (`models.initialize.fast_init`: the forward pass is not compiled)."""
  model = build_detector(config)
  keys = {k: jnp.asarray(batch[k]) for k in BATCH_KEYS if k in batch}
  p_rng, d_rng = jax.random.split(rng)
  variables = fast_init(lambda r1, r2, b: model.init({"params": r1, "dropout": r2}, b, train=False))(
      p_rng, d_rng, keys)
  return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


def detector_loss(config: Any, outputs: DetectorOutput, batch: Mapping[str, Any]) -> Tuple[jax.Array, Dict[str, jax.Array]]:
  """The head's detection loss (jittable); metrics also carry the backbone diagnostics."""
  head = build_head(config)
  loss, metrics = head.loss(outputs.head, batch)
  metrics = dict(metrics)
  if outputs.stats is not None:
    for k, v in outputs.stats.items():
      metrics[k] = v
  return loss, metrics


def detector_decode(config: Any, outputs: DetectorOutput) -> Detections:
  """Decoded detections (fixed size, masked) from a forward pass."""
  return build_head(config).decode(outputs.head)
