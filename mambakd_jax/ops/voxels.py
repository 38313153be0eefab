"""The sparse-voxel representation used by every model: fixed-size padded arrays + a mask."""

from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class SparseVoxels:
  """A batch of sparse voxels held in fixed-size padded arrays.

  Attributes:
    features: (N, C) float. Padded rows are zero.
    coords: (N, 4) int32 as (batch, z, y, x). Padded rows are 0 (never read: see `mask`).
    mask: (N,) bool, True for real voxels.
    spatial_shape: static (Z, Y, X) grid size.
    batch_size: static number of samples.
  """

  features: jax.Array
  coords: jax.Array
  mask: jax.Array
  spatial_shape: Tuple[int, int, int] = struct.field(pytree_node=False)
  batch_size: int = struct.field(pytree_node=False)

  @property
  def capacity(self) -> int:
    return self.features.shape[0]

  @property
  def num_channels(self) -> int:
    return self.features.shape[-1]

  def with_features(self, features: jax.Array) -> "SparseVoxels":
    """Same voxels, new features (padded rows forced to zero)."""
    return self.replace(features=jnp.where(self.mask[:, None], features, 0).astype(features.dtype))

  def num_valid(self) -> jax.Array:
    return jnp.sum(self.mask.astype(jnp.int32))
