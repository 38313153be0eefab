"""CenterPoint-style sparse-convolution 3D encoder (the CenterPoint baseline's voxel backbone).

Layout (OpenPCDet VoxelResBackBone8x in spirit, on our padded sparse arrays):
  conv_input: SubM Conv3D(C_in -> c0) + BN + ReLU;
  level i: [strided sparse conv (kernel = stride, zyx) c_{i-1} -> c_i + BN + ReLU, skipped when
            the stride is (1, 1, 1)] then `conv_blocks[i]` SparseBasicBlocks (SubM Conv3D + BN +
            ReLU + SubM Conv3D + BN, + identity, ReLU);
  conv_out: strided sparse conv (kernel = stride) -> conv_out_channels + BN + ReLU.
The strided conv with kernel = stride maps every child to exactly one parent
(`coords // stride`) with a weight matrix chosen by its offset inside the parent cell, i.e.
spconv's SparseConv3d(k=s, stride=s). BatchNorm statistics use valid rows only.
"""

from __future__ import annotations

import math
from typing import Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mambakd_jax.ops.merge import downsample_voxels, sum_pool
from mambakd_jax.ops.sparse import neighbor_table, subm_conv3d
from mambakd_jax.ops.voxels import SparseVoxels

_KINIT = nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal", in_axis=(0, 1, 2, 3), out_axis=4)


def _bn(x: jax.Array, mask: jax.Array, train: bool, name: str) -> jax.Array:
  y = nn.BatchNorm(use_running_average=not train, momentum=0.99, epsilon=1e-3, name=name)(x, mask=mask[:, None])
  return jnp.where(mask[:, None], y, 0)


class SubMConvBNReLU(nn.Module):
  """SubM Conv3D(3^3) -> BN -> (ReLU). __call__(voxels, train, neighbors) -> (N, features)."""

  features: int
  relu: bool = True

  @nn.compact
  def __call__(self, v: SparseVoxels, train: bool, neighbors: jax.Array) -> jax.Array:
    k = self.param("kernel", _KINIT, (3, 3, 3, v.num_channels, self.features))
    y = subm_conv3d(v.features, v.coords, v.mask, k, v.spatial_shape, v.batch_size, neighbors=neighbors)
    y = _bn(y, v.mask, train, "bn")
    return jax.nn.relu(y) if self.relu else y


class SparseBasicBlock(nn.Module):
  """Residual block of two SubM convs. __call__(voxels (N, C), train, neighbors) -> voxels."""

  features: int

  @nn.compact
  def __call__(self, v: SparseVoxels, train: bool, neighbors: jax.Array) -> SparseVoxels:
    if v.num_channels != self.features:
      raise ValueError(f"SparseBasicBlock({self.features}) got {v.num_channels} channels")
    h = SubMConvBNReLU(self.features, name="conv1")(v, train, neighbors)
    h = SubMConvBNReLU(self.features, relu=False, name="conv2")(v.with_features(h), train, neighbors)
    return v.with_features(jax.nn.relu(h + v.features))


class StridedSparseConv(nn.Module):
  """Sparse conv with kernel = stride (zyx) + BN + ReLU.

  __call__(voxels (N, Cin), train) -> (parents (N, features) on the downsampled grid,
  dropped () int32). Capacity stays N (never drops: parents <= children).
  """

  features: int
  stride_zyx: Sequence[int]

  @nn.compact
  def __call__(self, v: SparseVoxels, train: bool) -> Tuple[SparseVoxels, jax.Array]:
    sz, sy, sx = (int(s) for s in self.stride_zyx)
    kk = sz * sy * sx
    w = self.param("kernel", nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal",
                                                              in_axis=(0, 1), out_axis=2),
                   (kk, v.num_channels, self.features))
    ds = downsample_voxels(v.coords, v.mask, v.spatial_shape, (sz, sy, sx), v.capacity, v.batch_size)
    c = v.coords.astype(jnp.int32)
    off = ((c[:, 1] % sz) * sy + (c[:, 2] % sy)) * sx + (c[:, 3] % sx)
    allk = jnp.einsum("nc,kcd->nkd", v.features, w.astype(v.features.dtype))
    y = jnp.take_along_axis(allk, off[:, None, None], axis=1)[:, 0]
    pooled = sum_pool(y, ds.child_to_parent, v.mask, v.capacity)
    pooled = jax.nn.relu(_bn(pooled, ds.parent_mask, train, "bn"))
    out = SparseVoxels(jnp.where(ds.parent_mask[:, None], pooled, 0), ds.parent_coords, ds.parent_mask,
                       ds.new_shape, v.batch_size)
    dropped = jnp.sum((v.mask & (ds.child_to_parent < 0)).astype(jnp.int32))
    return out, dropped


class SparseConvEncoder(nn.Module):
  """CenterPoint-style encoder. cfg: config.model.backbone3d (type "sparse_conv").

  __call__(voxels (N, C_in), train, return_stats=False) -> (final SparseVoxels (N,
  conv_out_channels), tuple of level outputs) [+ {"dropped_voxels": ()} when return_stats].
  """

  cfg: object

  @nn.compact
  def __call__(self, voxels: SparseVoxels, train: bool, return_stats: bool = False):
    b = self.cfg
    chans = [int(c) for c in b.conv_channels]
    blocks = [int(n) for n in b.conv_blocks]
    strides = [tuple(int(s) for s in st) for st in b.conv_strides]
    if not (len(chans) == len(blocks) == len(strides)) or not chans:
      raise ValueError(f"conv_channels / conv_blocks / conv_strides must have the same non-zero length, got "
                       f"{len(chans)} / {len(blocks)} / {len(strides)}")
    for st in strides + [tuple(b.conv_out_stride)]:
      if len(st) != 3 or min(st) < 1:
        raise ValueError(f"sparse-conv strides must be 3 positive ints (z, y, x), got {st}")
    v = voxels
    nbr = neighbor_table(v.coords, v.mask, v.spatial_shape, v.batch_size)
    v = v.with_features(SubMConvBNReLU(chans[0], name="conv_input")(v, train, nbr))
    dropped = jnp.zeros((), jnp.int32)
    outs = []
    for i, (c, nb, st) in enumerate(zip(chans, blocks, strides)):
      if st != (1, 1, 1) or v.num_channels != c:
        if st == (1, 1, 1):
          v = v.with_features(SubMConvBNReLU(c, name=f"level{i}_proj")(v, train, nbr))
        else:
          v, d = StridedSparseConv(c, st, name=f"level{i}_down")(v, train)
          dropped = dropped + d
          nbr = neighbor_table(v.coords, v.mask, v.spatial_shape, v.batch_size)
      for j in range(nb):
        v = SparseBasicBlock(c, name=f"level{i}_block{j}")(v, train, nbr)
      outs.append(v)
    v, d = StridedSparseConv(int(b.conv_out_channels), tuple(b.conv_out_stride), name="conv_out")(v, train)
    dropped = dropped + d
    if return_stats:
      return v, tuple(outs), {"dropped_voxels": dropped}
    return v, tuple(outs)


def encoder_output_shape(spatial_shape: Sequence[int], cfg) -> Tuple[int, int, int]:
  """Grid (Z, Y, X) after all strides of the encoder configured by `cfg`."""
  s = list(spatial_shape)
  for st in list(cfg.conv_strides) + [cfg.conv_out_stride]:
    s = [math.ceil(a / int(t)) for a, t in zip(s, st)]
  return tuple(s)  # type: ignore[return-value]
